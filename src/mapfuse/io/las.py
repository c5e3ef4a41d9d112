"""LAS/LAZ reader and writer with the header checked before laspy allocates, and the CRS kept.

Checks (from the raw public header block, before laspy parses anything): signature, a VLR count that fits
between header and points, finite non-zero scales, a point body that matches the header's count (LAS:
exactly; LAZ: within ``max_laz_expansion`` of its compressed size, and a chunk table that lies inside the
file). laspy decodes LAZ chunk by chunk: the number of points it returns is compared with the header too.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import FileFormatError
from mapfuse.io.limits import DEFAULT_LIMITS, ReaderLimits
from mapfuse.io.paths import require_file

_VLR_HEADER_BYTES = 54
_MIN_HEADER_BYTES = 227
_CRS_VLRS = ("WktCoordinateSystemVlr", "GeoKeyDirectoryVlr", "GeoAsciiParamsVlr", "GeoDoubleParamsVlr")


@dataclass
class LasLayout:
    version: tuple[int, int]
    header_size: int
    point_offset: int
    n_vlrs: int
    point_format: int
    record_length: int
    count: int
    scales: np.ndarray
    offsets: np.ndarray
    compressed: bool
    evlr_start: int = 0


@dataclass
class LasGeoInfo:
    """What a geo output needs from a LAS reference: its CRS (pyproj, or None) and its integer grid."""

    crs: object | None
    scales: np.ndarray
    offsets: np.ndarray
    crs_vlrs: list = field(default_factory=list)


def check_las_layout(path: Path, limits: ReaderLimits = DEFAULT_LIMITS) -> LasLayout:
    path = require_file(path, "LAS/LAZ file")
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(375)
        if len(head) < _MIN_HEADER_BYTES or head[:4] != b"LASF":
            raise FileFormatError(f"{path}: not a LAS/LAZ file (no LASF header)")
        major, minor = head[24], head[25]
        header_size, point_offset, n_vlrs = struct.unpack_from("<HII", head, 94)
        pf_byte, record_length, legacy_count = struct.unpack_from("<BHI", head, 104)
        scales = np.array(struct.unpack_from("<3d", head, 131))
        offsets = np.array(struct.unpack_from("<3d", head, 155))
        count, evlr_start = legacy_count, 0
        if (major, minor) >= (1, 4) and len(head) >= 375 and header_size >= 375:
            evlr_start, _n_evlr, count64 = struct.unpack_from("<QIQ", head, 235)
            count = count64 or legacy_count
        lay = LasLayout((major, minor), header_size, point_offset, n_vlrs, pf_byte & 0x3F, record_length, count,
                        scales, offsets, bool(pf_byte & 0xC0), evlr_start)
        if major != 1 or minor > 4:
            raise FileFormatError(f"{path}: LAS version {major}.{minor} is not 1.0-1.4")
        if not _MIN_HEADER_BYTES <= header_size <= point_offset <= size:
            raise FileFormatError(f"{path}: LAS header size {header_size} / point offset {point_offset} do not fit "
                                  f"a {size}-byte file")
        if n_vlrs * _VLR_HEADER_BYTES > point_offset - header_size:
            raise FileFormatError(f"{path}: LAS header claims {n_vlrs} VLRs, but only {point_offset - header_size} "
                                  "bytes lie between header and points")
        if not (np.all(np.isfinite(scales)) and np.all(scales > 0)):
            raise FileFormatError(f"{path}: LAS scales {scales.tolist()} must be finite and positive")
        if not np.all(np.isfinite(offsets)):
            raise FileFormatError(f"{path}: LAS offsets {offsets.tolist()} are not finite")
        if record_length == 0 and count > 0:
            raise FileFormatError(f"{path}: LAS point record length is 0")
        body = size - point_offset
        if not lay.compressed:
            need = count * record_length
            end = evlr_start if evlr_start else size
            if need > body:
                raise FileFormatError(f"{path}: LAS body truncated: {count} points need {need} bytes, "
                                      f"the file holds {body}")
            if point_offset + need != end:
                raise FileFormatError(f"{path}: LAS body is longer than its {count} points "
                                      f"({end - point_offset - need} extra bytes)")
        else:
            if count * record_length > limits.max_laz_expansion * max(body, 1):
                raise FileFormatError(f"{path}: LAZ header claims {count} points, more than its {body} compressed "
                                      f"bytes can hold (x{limits.max_laz_expansion:g} at most)")
            if count > 0 and _check_chunk_table(path, fh, point_offset, size, count):
                _check_laz_count(path, fh, lay)
    return lay


def _check_chunk_table(path: Path, fh, point_offset: int, size: int, count: int) -> None:
    """LASzip stores the chunk table's offset in the first 8 bytes of the point data; a shifted or corrupt
    offset makes the decoder read a garbage chunk count and allocate for it."""
    fh.seek(point_offset)
    raw = fh.read(8)
    if len(raw) < 8:
        raise FileFormatError(f"{path}: LAZ body truncated (no chunk table offset)")
    (table,) = struct.unpack("<q", raw)
    if table == -1:  # written by a streaming encoder without a table: laszip scans the chunks
        return False
    if not point_offset + 8 <= table <= size - 8:
        raise FileFormatError(f"{path}: LAZ chunk table offset {table} lies outside the {size}-byte file")
    fh.seek(table)
    version, n_chunks = struct.unpack("<II", fh.read(8))
    if version != 0 or not 1 <= n_chunks <= count:
        raise FileFormatError(f"{path}: LAZ chunk table is corrupt (version {version}, {n_chunks} chunks "
                              f"for {count} points)")
    return True


def _laszip_vlr(fh, lay: LasLayout) -> bytes | None:
    fh.seek(lay.header_size)
    for _ in range(lay.n_vlrs):
        head = fh.read(_VLR_HEADER_BYTES)
        if len(head) < _VLR_HEADER_BYTES:
            return None
        user_id, record_id, length = struct.unpack_from("<16sHH", head, 2)
        if user_id.rstrip(b"\0") == b"laszip encoded" and record_id == 22204:
            return fh.read(length)
        fh.seek(length, 1)
    return None


def _check_laz_count(path: Path, fh, lay: LasLayout) -> None:
    """A header count lower than the compressed points: laspy decodes only the header's count and drops the
    rest without a word. The chunk table bounds the count to its last chunk (fixed-size chunks) or gives it
    (variable-size chunks); then the last chunk is decoded once with one point more than the header leaves
    it: a chunk that really ends there runs out of bytes (measured on the three PDAL LAS files written as
    LAZ, point formats 1, 3 and 7), one that holds more decodes it, and the file is refused."""
    import lazrs

    vlr_data = _laszip_vlr(fh, lay)
    if vlr_data is None:
        return  # laspy names a missing LASzip record itself
    try:
        vlr = lazrs.LazVlr(vlr_data)
        chunk_size = vlr.chunk_size()
        fh.seek(lay.point_offset)
        table = lazrs.read_chunk_table(fh, vlr)
    except Exception as exc:  # lazrs raises its own types for a corrupt record or table
        raise FileFormatError(f"{path}: LAZ chunk table unreadable ({type(exc).__name__}: {exc})") from None
    counts = [int(c) for c, _ in table]
    sizes = [int(b) for _, b in table]
    variable = chunk_size == 0xFFFFFFFF
    last = counts[-1] if variable else lay.count - (len(table) - 1) * chunk_size
    if variable and sum(counts) != lay.count or not variable and not 1 <= last <= chunk_size:
        held = f"{sum(counts)}" if variable else f"{(len(table) - 1) * chunk_size + 1}..{len(table) * chunk_size}"
        raise FileFormatError(f"{path}: LAZ header says {lay.count} points, its {len(table)} chunks hold {held}")
    fh.seek(lay.point_offset + 8 + sum(sizes[:-1]))
    chunk = fh.read(sizes[-1])

    def decodes(n: int) -> bool:
        out = np.zeros(n * lay.record_length, np.uint8)
        try:
            lazrs.decompress_points_with_chunk_table(chunk, vlr_data, out, [(n, len(chunk))])
        except Exception:  # lazrs: "failed to fill whole buffer" when the chunk's bytes run out
            return False
        return True

    if not decodes(last):  # laspy would decode the chunk table's bytes as points
        raise FileFormatError(f"{path}: LAZ header says {lay.count} points, its compressed data ends before "
                              "(truncated, or the header count is too high)")
    if decodes(last + 1):
        raise FileFormatError(f"{path}: LAZ header says {lay.count} points, but its compressed data holds more "
                              "(the header count is too low; laspy would drop the rest without a word)")


def read_las(path: Path, limits: ReaderLimits = DEFAULT_LIMITS) -> PointCloud:
    import laspy

    lay = check_las_layout(path, limits)
    las = laspy.read(str(path))
    if len(las.points) != lay.count:
        raise FileFormatError(f"{path}: LAS header says {lay.count} points, the body decoded to {len(las.points)}")
    return record_cloud(las, set(las.point_format.dimension_names))


def record_cloud(rec, dims: set[str]) -> PointCloud:
    """laspy points (a whole file or one chunk of it) as a PointCloud: xyz, intensity, classification as
    labels, colour (8/16-bit guessed per call), GPS time as timestamps."""
    from mapfuse.io.clouds import _colors_to_float

    pts = np.column_stack([np.asarray(rec.x), np.asarray(rec.y), np.asarray(rec.z)]).astype(np.float64)
    kwargs = {}
    if "intensity" in dims:
        kwargs["intensity"] = np.asarray(rec.intensity, dtype=np.float64)
    if "classification" in dims:
        kwargs["labels"] = np.asarray(rec.classification, dtype=np.int64)
    if {"red", "green", "blue"} <= dims:
        kwargs["colors"] = _colors_to_float(np.column_stack([rec.red, rec.green, rec.blue]).astype(np.uint16))
    if "gps_time" in dims:
        kwargs["timestamps"] = np.asarray(rec.gps_time, dtype=np.float64)
    return PointCloud(pts, **kwargs)


def read_las_geo(path: str | Path, limits: ReaderLimits = DEFAULT_LIMITS) -> LasGeoInfo:
    """CRS (WKT or GeoTIFF keys, parsed by laspy/pyproj) and the integer grid of a LAS/LAZ file."""
    import laspy

    path = Path(path)
    check_las_layout(path, limits)
    try:
        with laspy.open(str(path)) as reader:
            header = reader.header
    except Exception as exc:  # laspy raises many types for corrupt headers
        raise FileFormatError(f"{path}: cannot read the LAS header ({type(exc).__name__}: {exc})") from None
    try:
        crs = header.parse_crs()
    except Exception as exc:
        raise FileFormatError(f"{path}: the LAS CRS cannot be parsed ({type(exc).__name__}: {exc})") from None
    vlrs = [v for v in header.vlrs if type(v).__name__ in _CRS_VLRS]
    return LasGeoInfo(crs, np.asarray(header.scales, float), np.asarray(header.offsets, float), vlrs)


def write_las(path: Path, cloud: PointCloud, geo: LasGeoInfo | None = None) -> None:
    """With ``geo``: the reference's scales, offsets (when the points fit its 32-bit grid) and CRS VLRs."""
    import laspy

    has_color = cloud.colors is not None
    wkt = geo is not None and not geo.crs_vlrs and geo.crs is not None
    if wkt:  # a CRS without the reference's records: LAS 1.4 stores any CRS as WKT (GeoTIFF keys need EPSG)
        header = laspy.LasHeader(point_format=7 if has_color else 6, version="1.4")
    else:
        header = laspy.LasHeader(point_format=3 if has_color else 1, version="1.2")
    lo, hi = cloud.points.min(axis=0), cloud.points.max(axis=0)
    # 0.1 mm quantisation around the centre keeps 32-bit integers in range for any projected CRS
    offsets = np.floor((lo + hi) / 2.0)
    span = float(np.max(hi - lo)) if len(cloud) else 0.0
    scales = np.full(3, max(1e-4, span / 4.0e9))
    if geo is not None:
        scales = geo.scales
        fits = np.all(np.abs((np.vstack([lo, hi]) - geo.offsets) / scales) < 2 ** 31 - 1)
        offsets = geo.offsets if fits else offsets
    header.offsets = offsets
    header.scales = scales
    if geo is not None:
        if geo.crs_vlrs:
            header.vlrs.extend(geo.crs_vlrs)
        elif geo.crs is not None:
            header.add_crs(geo.crs, keep_compatibility=False)
    las = laspy.LasData(header)
    las.x, las.y, las.z = cloud.points[:, 0], cloud.points[:, 1], cloud.points[:, 2]
    if cloud.intensity is not None:
        las.intensity = np.clip(np.round(cloud.intensity), 0, 65535).astype(np.uint16)
    if cloud.labels is not None:
        las.classification = np.clip(cloud.labels, 0, 31 if header.point_format.id < 6 else 255).astype(np.uint8)
    if has_color:
        c = np.clip(np.round(cloud.colors * 65535.0), 0, 65535).astype(np.uint16)
        las.red, las.green, las.blue = c[:, 0], c[:, 1], c[:, 2]
    if cloud.timestamps is not None:
        las.gps_time = cloud.timestamps
    las.write(str(path))
