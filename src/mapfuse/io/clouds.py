"""Point cloud readers and writers: PLY, PCD, LAS/LAZ, XYZ/CSV/TXT, NPY, KITTI .bin.

Readers are strict: a truncated or malformed file raises FileFormatError naming the file.
Non-finite points are dropped with a warning that says how many.
Writers keep float64 precision (PLY double, LAS with a centred offset, text with repr digits).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from mapfuse.core.choices import CLOUD_FORMATS
from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import FileFormatError, InputError
from mapfuse.io.atomic import atomic_path
from mapfuse.io.paths import require_file

log = logging.getLogger(__name__)



def cloud_format(path: str | Path, fmt: str | None = None) -> str:
    fmt = (fmt or Path(path).suffix.lstrip(".")).lower()
    if fmt not in CLOUD_FORMATS:
        raise FileFormatError(f"{path}: unknown point cloud format {fmt!r}; known: {', '.join(CLOUD_FORMATS)}")
    return fmt


def read_cloud(path: str | Path, fmt: str | None = None) -> PointCloud:
    """Read a point cloud; the format comes from the extension unless ``fmt`` is given."""
    path = Path(path)
    from mapfuse.io.bags import is_bag

    if fmt is None and path.is_dir() and is_bag(path):
        fmt = "bag"  # a ROS 2 bag is a folder
    fmt = cloud_format(path, fmt)
    if fmt != "bag":
        require_file(path)
    elif not path.exists():
        raise FileFormatError(f"{path}: no such file")
    reader = {
        "ply": _read_ply, "pcd": _read_pcd, "las": _read_las, "laz": _read_las,
        "xyz": _read_text, "csv": _read_text, "txt": _read_text, "npy": _read_npy, "bin": _read_kitti_bin,
        "e57": _read_e57, "bag": _read_bag,
    }[fmt]
    try:
        cloud = reader(path)
    except FileFormatError:
        raise
    except InputError as exc:  # the data model refused what the file holds (shapes, lengths)
        raise FileFormatError(f"{path}: {exc}") from None
    except PermissionError:
        raise FileFormatError(f"{path}: permission denied") from None
    except MemoryError:
        raise FileFormatError(f"{path}: too large to read into memory") from None
    except Exception as exc:  # third-party parsers raise many types for corrupt files
        raise FileFormatError(f"{path}: cannot read as {fmt} ({type(exc).__name__}: {str(exc)[:200]})") from None
    cloud, dropped = cloud.drop_nonfinite()
    if dropped:
        log.warning("%s: dropped %d points with NaN/inf coordinates", path, dropped)
    if len(cloud) == 0:
        raise FileFormatError(f"{path}: contains no valid points")
    return cloud


def write_cloud(path: str | Path, cloud: PointCloud, fmt: str | None = None, binary: bool = True, *,
                viewpoint=None, pcd_mode: str | None = None, geo=None) -> None:
    """Write atomically; attributes the format can hold are kept.

    ``viewpoint`` (4x4 T_cloud_sensor) becomes a PCD's VIEWPOINT; ``pcd_mode`` picks ascii / binary /
    binary_compressed; ``geo`` (mapfuse.io.las.LasGeoInfo) gives LAS/LAZ the reference's CRS and grid."""
    path = Path(path)
    fmt = cloud_format(path, fmt)
    with atomic_path(path) as tmp:
        if fmt == "ply":
            _write_ply(tmp, cloud, binary)
        elif fmt == "pcd":
            _write_pcd(tmp, cloud, binary, viewpoint, pcd_mode)
        elif fmt in ("las", "laz"):
            _write_las(tmp, cloud, geo)
        else:
            if fmt == "bag":
                raise FileFormatError(f"{path}: mapfuse reads bags but does not write them")
            {"xyz": _write_text, "csv": _write_text, "txt": _write_text, "npy": _write_npy,
             "bin": _write_kitti_bin, "e57": _write_e57}[fmt](tmp, cloud)


# ---------------------------------------------------------------- PLY
_PLY_INTENSITY = ("intensity", "scalar_intensity", "scalar_Intensity", "reflectance")
_PLY_LABEL = ("label", "class", "classification", "robot", "scalar_label")


def _colors_to_float(c: np.ndarray) -> np.ndarray:
    c = np.asarray(c)
    if np.issubdtype(c.dtype, np.integer):
        return c.astype(float) / (65535.0 if c.max(initial=0) > 255 else 255.0)
    return c.astype(float)


_PLY_SIZES = {"char": 1, "int8": 1, "uchar": 1, "uint8": 1, "short": 2, "int16": 2, "ushort": 2, "uint16": 2,
              "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}


def _ply_layout(path: Path, raw: bytes) -> tuple[str, int, list[tuple[str, int, int, list]]]:
    """(format, body offset, [(element, count, fixed row bytes, [(list count bytes, item bytes)])])."""
    end = raw.find(b"end_header", 0, 1 << 20)
    if not raw.startswith(b"ply") or end < 0:
        raise FileFormatError(f"{path}: not a PLY file (no 'ply' magic or end_header)")
    nl = raw.find(b"\n", end)
    if nl < 0:
        raise FileFormatError(f"{path}: PLY header does not end with a newline")
    try:
        lines = raw[:end].decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise FileFormatError(f"{path}: PLY header is not ASCII") from None
    fmt, elements = None, []
    for lineno, line in enumerate(lines, 1):
        words = line.split()
        if not words or words[0] in ("ply", "comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                count = int(words[2])
                if count < 0:
                    raise ValueError("negative count")
                elements.append((words[1], count, 0, []))
            elif words[0] == "property":
                name, count, fixed, lists = elements[-1]
                if words[1] == "list":
                    lists.append((_PLY_SIZES[words[2]], _PLY_SIZES[words[3]]))
                else:
                    fixed += _PLY_SIZES[words[1]]
                elements[-1] = (name, count, fixed, lists)
            else:
                raise ValueError(f"unknown keyword {words[0]!r}")
        except (IndexError, KeyError, ValueError) as exc:
            raise FileFormatError(f"{path}:{lineno}: bad PLY header line {line[:60]!r} ({exc})") from None
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise FileFormatError(f"{path}: PLY format {fmt!r} is not ascii or binary")
    return fmt, nl + 1, elements


def _check_ply_body(path: Path) -> tuple[str, int, list, int]:
    """Refuse a body that cannot hold what the header declares, before plyfile allocates for it."""
    size = path.stat().st_size
    with open(path, "rb") as fh:
        fmt, offset, elements = _ply_layout(path, fh.read(1 << 20))
        body = size - offset
        if fmt == "ascii":
            import re

            fh.seek(offset)
            lines = len(re.findall(rb"\S[^\n]*", fh.read()))
            need = sum(count for _, count, _, _ in elements)
            if lines != need:
                raise FileFormatError(f"{path}: PLY ascii body has {lines} lines, the header declares {need} rows")
            return fmt, offset, elements, body
    least = sum(count * (fixed + sum(c for c, _ in lists)) for _, count, fixed, lists in elements)
    if least > body:
        raise FileFormatError(f"{path}: PLY body truncated: the header needs at least {least} bytes, "
                              f"the file holds {body}")
    if all(not lists for *_, lists in elements) and least != body:
        raise FileFormatError(f"{path}: PLY body is {body - least} bytes longer than the header declares "
                              "(a wrong count or a missing property line)")
    return fmt, offset, elements, body


def _read_ply(path: Path) -> PointCloud:
    import warnings

    from plyfile import PlyData

    fmt, offset, elements, body = _check_ply_body(path)
    with warnings.catch_warnings():
        # range_grid elements of Cyberware scans hold empty rows; plyfile warns about each
        warnings.simplefilter("ignore", UserWarning)
        ply = PlyData.read(str(path))
    if fmt != "ascii" and any(lists for *_, lists in elements):
        used = 0
        for name, count, fixed, lists in elements:
            used += count * fixed
            data = ply[name].data
            for prop, (csize, isize) in zip([p for p in ply[name].properties if hasattr(p, "len_dtype")], lists):
                lengths = np.fromiter((len(x) for x in data[prop.name]), np.int64, count)
                used += count * csize + int(lengths.sum()) * isize
        if used != body:
            raise FileFormatError(f"{path}: PLY body is {body} bytes, the header's elements use {used}")
    if "vertex" not in ply:
        raise FileFormatError(f"{path}: PLY has no vertex element")
    v = ply["vertex"].data
    names = v.dtype.names
    for axis in "xyz":
        if axis not in names:
            raise FileFormatError(f"{path}: PLY vertex lacks property {axis!r}")
    kwargs = {}
    pts = np.column_stack([v["x"], v["y"], v["z"]]).astype(np.float64)
    if all(c in names for c in ("red", "green", "blue")):
        kwargs["colors"] = _colors_to_float(np.column_stack([v["red"], v["green"], v["blue"]]))
    if all(c in names for c in ("nx", "ny", "nz")):
        kwargs["normals"] = np.column_stack([v["nx"], v["ny"], v["nz"]]).astype(np.float64)
    for key in _PLY_INTENSITY:
        if key in names:
            kwargs["intensity"] = np.asarray(v[key], dtype=np.float64)
            break
    for key in _PLY_LABEL:
        if key in names:
            kwargs["labels"] = np.asarray(v[key], dtype=np.int64)
            break
    # per-point stamps (Ouster 't', Velodyne 'time'): deskewing uses them; 't' beside 's' is a texture coordinate
    for key in ("timestamp", "time") + (() if "s" in names else ("t",)):
        if key in names:
            kwargs["timestamps"] = np.asarray(v[key], dtype=np.float64)
            break
    return PointCloud(pts, **kwargs)


def _write_ply(path: Path, cloud: PointCloud, binary: bool) -> None:
    from plyfile import PlyData, PlyElement

    cols = [("x", "f8"), ("y", "f8"), ("z", "f8")]
    data = [cloud.points[:, 0], cloud.points[:, 1], cloud.points[:, 2]]
    if cloud.normals is not None:
        cols += [("nx", "f8"), ("ny", "f8"), ("nz", "f8")]
        data += list(cloud.normals.T)
    if cloud.colors is not None:
        cols += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        data += list(np.clip(np.round(cloud.colors * 255.0), 0, 255).astype(np.uint8).T)
    if cloud.intensity is not None:
        cols.append(("intensity", "f8"))
        data.append(cloud.intensity)
    if cloud.labels is not None:
        cols.append(("label", "i4"))
        data.append(cloud.labels)
    if cloud.timestamps is not None:
        cols.append(("timestamp", "f8"))
        data.append(cloud.timestamps)
    arr = np.empty(len(cloud), dtype=cols)
    for (name, _), values in zip(cols, data):
        arr[name] = values
    PlyData([PlyElement.describe(arr, "vertex")], text=not binary).write(str(path))


# ---------------------------------------------------------------- PCD / LAS (own modules)
def _read_pcd(path: Path) -> PointCloud:
    from mapfuse.io.pcd import read_pcd

    return read_pcd(path)


def _write_pcd(path: Path, cloud: PointCloud, binary: bool, viewpoint=None, pcd_mode: str | None = None) -> None:
    from mapfuse.io.pcd import write_pcd

    write_pcd(path, cloud, pcd_mode or ("binary" if binary else "ascii"), viewpoint)


def _read_las(path: Path) -> PointCloud:
    from mapfuse.io.las import read_las

    return read_las(path)


def _write_las(path: Path, cloud: PointCloud, geo=None) -> None:
    from mapfuse.io.las import write_las

    write_las(path, cloud, geo)


def _read_e57(path: Path) -> PointCloud:
    from mapfuse.io.e57 import read_e57

    return read_e57(path)


def _write_e57(path: Path, cloud: PointCloud) -> None:
    from mapfuse.io.e57 import write_e57

    write_e57(path, cloud)


def _read_bag(path: Path) -> PointCloud:
    """A bag's single PointCloud2 topic, every message stacked (use mapfuse.io.bags for scan by scan)."""
    from mapfuse.io.bags import read_bag_cloud

    return read_bag_cloud(path)


# ---------------------------------------------------------------- text
_COMMENTS = ("#", "//")


def _is_number(token: str) -> bool:
    if "_" in token:  # float() reads 1_000 as 1000: no point cloud writer means that
        return False
    try:
        float(token)
    except ValueError:
        return False
    return True


def _read_text(path: Path) -> PointCloud:
    """Columns: x y z | x y z i | x y z r g b | x y z i r g b (comma or whitespace separated).

    Rules: a UTF-8 byte-order mark is skipped; lines starting with # or // and blank lines are comments;
    the first other line is a header only when none of its fields is a number ("x,y,z", "X Y Z I");
    any other line that does not parse is refused with its line number."""
    import io
    import warnings

    from mapfuse.io.safe_yaml import read_text_file

    lines = read_text_file(path, "point cloud file").splitlines()
    first = next((i for i, ln in enumerate(lines) if ln.strip() and not ln.strip().startswith(_COMMENTS)), None)
    if first is None:
        raise FileFormatError(f"{path}: no points")
    delimiter = "," if path.suffix.lower() == ".csv" or "," in lines[first] else None
    fields = [f.strip() for f in lines[first].split(delimiter)]
    if not any(_is_number(f) for f in fields):
        lines[first] = "# " + lines[first]  # the header: keep line numbers for the messages below
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data": handled below
            table = np.loadtxt(io.StringIO("\n".join(lines)), comments=_COMMENTS, delimiter=delimiter, ndmin=2,
                               dtype=np.float64)
    except ValueError as exc:
        _raise_bad_line(path, lines, delimiter, exc)
    if table.size == 0:
        raise FileFormatError(f"{path}: no points")
    width = table.shape[1]
    if width not in (3, 4, 6, 7):
        raise FileFormatError(f"{path}:{first + 1}: {width} columns; expected 3 (xyz), 4 (xyzi), 6 (xyzrgb) or 7")
    kwargs = {}
    if width in (4, 7):
        kwargs["intensity"] = table[:, 3]
    if width in (6, 7):
        rgb = table[:, width - 3:]
        kwargs["colors"] = rgb / 255.0 if rgb.max() > 1.0 else rgb
    return PointCloud(table[:, :3], **kwargs)


def _raise_bad_line(path: Path, lines: list[str], delimiter: str | None, exc: Exception):
    """Only on the error path: find the first line numpy refused and say which and why."""
    width = None
    for lineno, line in enumerate(lines, 1):
        for c in _COMMENTS:
            line = line.split(c, 1)[0]
        if not line.strip():
            continue
        parts = [p.strip() for p in line.split(delimiter)]
        bad = next((p for p in parts if not _is_number(p)), None)
        if bad is not None:
            raise FileFormatError(f"{path}:{lineno}: non-numeric value {bad[:30]!r} in {line.strip()[:60]!r}")
        if width is None:
            width = len(parts)
        elif len(parts) != width:
            raise FileFormatError(f"{path}:{lineno}: {len(parts)} columns, previous lines have {width}")
    raise FileFormatError(f"{path}: cannot parse as a point table ({str(exc)[:120]})")


def _write_text(path: Path, cloud: PointCloud) -> None:
    cols = [cloud.points]
    if cloud.intensity is not None:
        cols.append(cloud.intensity[:, None])
    if cloud.colors is not None:
        cols.append(cloud.colors * 255.0)
    delimiter = "," if path.suffix.lower().endswith("csv") else " "
    np.savetxt(path, np.hstack(cols), fmt="%.17g", delimiter=delimiter)


# ---------------------------------------------------------------- NPY / KITTI bin
def _read_npy(path: Path) -> PointCloud:
    """The header's shape and dtype must describe exactly the bytes that follow (no more, no fewer)."""
    size = path.stat().st_size
    with open(path, "rb") as fh:
        try:
            version = np.lib.format.read_magic(fh)
            if version not in ((1, 0), (2, 0), (3, 0)):
                raise ValueError(f"unknown NPY version {version}")
            # the header length is read here first: numpy would allocate whatever a corrupt field says
            width = 2 if version == (1, 0) else 4
            raw_len = fh.read(width)
            header_len = int.from_bytes(raw_len, "little") if len(raw_len) == width else -1
            if not 0 <= header_len <= min(10000, size - 6 - 2 - width):
                raise ValueError(f"header length {header_len} does not fit the file")
            fh.seek(8)
            read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
                np.lib.format.read_array_header_2_0
            shape, fortran, dtype = read_header(fh, max_header_size=10000)
        except (ValueError, SyntaxError, TypeError) as exc:
            raise FileFormatError(f"{path}: not a valid NPY header ({str(exc)[:120]})") from None
        if dtype.hasobject:
            raise FileFormatError(f"{path}: NPY holds Python objects; only numeric arrays are read")
        if len(shape) != 2 or shape[1] < 3:
            raise FileFormatError(f"{path}: NPY array has shape {shape}; expected N x 3 or more columns")
        if dtype.kind not in "fiu":
            raise FileFormatError(f"{path}: NPY dtype {dtype} is not numeric")
        need = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        body = size - fh.tell()
        if body != need:
            word = "truncated" if body < need else "longer than its header says"
            raise FileFormatError(f"{path}: NPY body {word} ({body} bytes, shape {shape} needs {need})")
        arr = np.fromfile(fh, dtype=dtype, count=int(np.prod(shape)))
    arr = arr.reshape(shape[::-1]).T if fortran else arr.reshape(shape)
    return PointCloud(arr[:, :3].astype(np.float64), intensity=arr[:, 3] if arr.shape[1] >= 4 else None)


def _write_npy(path: Path, cloud: PointCloud) -> None:
    arr = cloud.points if cloud.intensity is None else np.column_stack([cloud.points, cloud.intensity])
    with open(path, "wb") as fh:
        np.save(fh, arr)


def _read_kitti_bin(path: Path) -> PointCloud:
    size = path.stat().st_size
    if size == 0 or size % 16:
        raise FileFormatError(f"{path}: KITTI .bin must hold N x 4 float32 values (a multiple of 16 bytes), "
                              f"found {size} bytes")
    arr = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    return PointCloud(arr[:, :3].astype(np.float64), intensity=arr[:, 3].astype(np.float64))


def _write_kitti_bin(path: Path, cloud: PointCloud) -> None:
    # the format is float32 by definition; that precision loss is the format's, not ours
    inten = cloud.intensity if cloud.intensity is not None else np.zeros(len(cloud))
    np.column_stack([cloud.points, inten]).astype("<f4").tofile(path)
