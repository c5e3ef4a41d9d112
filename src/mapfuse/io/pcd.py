"""PCD (PCL) reader and writer: DATA ascii, binary and binary_compressed (LZF), VIEWPOINT kept.

The reader checks WIDTH x HEIGHT = POINTS, the field layout and the body size against the header before
it allocates; an ascii line with the wrong number of values is refused with its line number.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import FileFormatError

PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
             ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}
_MAX_HEADER_BYTES = 1 << 16
_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*([eE][+-]?\d+)?|\.\d+([eE][+-]?\d+)?|nan|NaN|inf|-inf)$")


class PcdHeader:
    def __init__(self, path: Path, raw: bytes):
        self.path = path
        self.fields: dict[str, list[str]] = {}
        offset = 0
        lineno = 0
        while True:
            end = raw.find(b"\n", offset, _MAX_HEADER_BYTES)
            if end < 0:
                raise FileFormatError(f"{path}: PCD header has no DATA line")
            lineno += 1
            try:
                line = raw[offset:end].decode("ascii").strip()
            except UnicodeDecodeError:
                raise FileFormatError(f"{path}:{lineno}: PCD header line is not ASCII") from None
            offset = end + 1
            if not line or line.startswith("#"):
                continue
            key, *values = line.split()
            self.fields[key.upper()] = values
            if key.upper() == "DATA":
                break
        self.body_offset = offset
        self.header_lines = lineno
        h = self.fields
        try:
            self.names = h["FIELDS"]
            self.sizes = [int(s) for s in h["SIZE"]]
            self.types = h["TYPE"]
            self.counts = [int(c) for c in h.get("COUNT", ["1"] * len(self.names))]
            self.n = int(h["POINTS"][0])
            self.width = int(h.get("WIDTH", [str(self.n)])[0])
            self.height = int(h.get("HEIGHT", ["1"])[0])
            self.mode = h["DATA"][0].lower()
            self.viewpoint = np.array([float(v) for v in h.get("VIEWPOINT", ["0", "0", "0", "1", "0", "0", "0"])])
        except (KeyError, ValueError, IndexError) as exc:
            raise FileFormatError(f"{path}: PCD header incomplete or not numeric ({exc})") from None
        if not (len(self.names) == len(self.sizes) == len(self.types) == len(self.counts)):
            raise FileFormatError(f"{path}: PCD FIELDS/SIZE/TYPE/COUNT lengths differ")
        if len(set(self.names)) != len(self.names):
            raise FileFormatError(f"{path}: PCD FIELDS repeats a name")
        if self.n < 0 or self.width < 0 or self.height < 0 or self.width * self.height != self.n:
            raise FileFormatError(f"{path}: PCD WIDTH x HEIGHT ({self.width} x {self.height}) != POINTS {self.n}")
        if any(c < 1 for c in self.counts):
            raise FileFormatError(f"{path}: PCD COUNT values must be at least 1")
        if self.viewpoint.shape != (7,) or not np.all(np.isfinite(self.viewpoint)):
            raise FileFormatError(f"{path}: PCD VIEWPOINT needs 7 finite numbers (tx ty tz qw qx qy qz)")
        dtype_fields = []
        for name, size, typ, count in zip(self.names, self.sizes, self.types, self.counts):
            if (typ, size) not in PCD_TYPES:
                raise FileFormatError(f"{path}: unsupported PCD field type {typ}{size} for {name!r}")
            base = "<" + PCD_TYPES[(typ, size)]
            dtype_fields.append((name, base) if count == 1 else (name, base, (count,)))
        self.dtype = np.dtype(dtype_fields)
        for axis in "xyz":
            if axis not in self.names:
                raise FileFormatError(f"{path}: PCD lacks field {axis!r}")


def read_pcd(path: Path) -> PointCloud:
    raw = path.read_bytes()
    h = PcdHeader(path, raw)
    body = memoryview(raw)[h.body_offset:]
    if h.mode == "ascii":
        arr = _ascii_body(h, bytes(body))
    elif h.mode == "binary":
        need = h.n * h.dtype.itemsize
        if len(body) != need:
            word = "truncated" if len(body) < need else "longer than declared"
            raise FileFormatError(f"{path}: PCD binary body {word} ({len(body)} bytes, header says {need})")
        arr = np.frombuffer(body, dtype=h.dtype, count=h.n)
    elif h.mode == "binary_compressed":
        arr = _compressed_body(h, body)
    else:
        raise FileFormatError(f"{path}: PCD DATA {h.mode} is not supported (ascii, binary, binary_compressed)")
    kwargs = {}
    names = h.names
    if "intensity" in names:
        kwargs["intensity"] = arr["intensity"].astype(np.float64)
    if all(c in names for c in ("normal_x", "normal_y", "normal_z")):
        kwargs["normals"] = np.column_stack([arr["normal_x"], arr["normal_y"], arr["normal_z"]]).astype(np.float64)
    if "rgb" in names and arr["rgb"].dtype.itemsize == 4 and arr["rgb"].ndim == 1:
        packed = np.ascontiguousarray(arr["rgb"]).view(np.uint32)
        kwargs["colors"] = np.column_stack([(packed >> 16) & 255, (packed >> 8) & 255, packed & 255]) / 255.0
    if "label" in names and arr["label"].ndim == 1:
        kwargs["labels"] = arr["label"].astype(np.int64)
    for key in ("timestamp", "time", "t"):  # per-point stamps (Ouster 't', Velodyne 'time'): deskewing uses them
        if key in names and arr[key].ndim == 1:
            kwargs["timestamps"] = arr[key].astype(np.float64)
            break
    for axis in "xyz":
        if arr[axis].ndim != 1:
            raise FileFormatError(f"{path}: PCD field {axis!r} must have COUNT 1")
    pts = np.column_stack([arr["x"], arr["y"], arr["z"]]).astype(np.float64)
    return PointCloud(pts, **kwargs)


def read_pcd_viewpoint(path: str | Path) -> np.ndarray:
    """The header's VIEWPOINT as a 4x4 T_cloud_sensor (PCL: translation, then quaternion w x y z)."""
    from mapfuse.core import transforms as tf

    path = Path(path)
    with open(path, "rb") as fh:
        vp = PcdHeader(path, fh.read(_MAX_HEADER_BYTES)).viewpoint
    return tf.make_transform(tf.quat_to_matrix(vp[3:], "wxyz"), vp[:3])


def _ascii_body(h: PcdHeader, body: bytes) -> np.ndarray:
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError as exc:
        raise FileFormatError(f"{h.path}: PCD ascii body has a non-ASCII byte at {h.body_offset + exc.start}") from None
    width = sum(h.counts)
    lines = text.split("\n")
    n_rows = 0
    for k, ln in enumerate(lines):
        values = ln.split()
        if values:
            n_rows += 1
            if len(values) != width:
                raise FileFormatError(f"{h.path}:{h.header_lines + 1 + k}: {len(values)} values, expected {width}")
    if n_rows != h.n:
        raise FileFormatError(f"{h.path}: PCD ascii body has {n_rows} lines, POINTS says {h.n}")
    if "_" in text:  # Python's float() reads 1_000 as 1000; no PCD writer produces that
        raise FileFormatError(f"{h.path}: PCD ascii body holds an underscore in a number")
    tokens = text.split()
    try:
        flat = np.array(tokens, dtype=np.float64).reshape(h.n, width)
    except ValueError:
        bad = next((t for t in tokens if not _NUMBER.match(t)), "?")
        raise FileFormatError(f"{h.path}: PCD ascii body holds a non-number {bad[:30]!r}") from None
    arr = np.empty(h.n, dtype=h.dtype)
    col = 0
    for name, count in zip(h.names, h.counts):
        arr[name] = flat[:, col] if count == 1 else flat[:, col:col + count]
        col += count
    return arr


# LZF's densest code is a 3-byte back-reference of 264 bytes: no stream unpacks to more than 88x its size,
# so a header needing more is refused before the output buffer is allocated
_LZF_MAX_EXPANSION = 88


def _compressed_body(h: PcdHeader, body: memoryview) -> np.ndarray:
    if len(body) < 8:
        raise FileFormatError(f"{h.path}: PCD binary_compressed body truncated (no size words)")
    csize, usize = np.frombuffer(body[:8], "<u4")
    need = h.n * h.dtype.itemsize
    if int(usize) != need:
        raise FileFormatError(f"{h.path}: PCD binary_compressed holds {usize} bytes, header says {need}")
    if len(body) - 8 != int(csize):
        word = "truncated" if len(body) - 8 < csize else "longer than declared"
        raise FileFormatError(f"{h.path}: PCD binary_compressed body {word} ({len(body) - 8} of {csize} bytes)")
    if need > _LZF_MAX_EXPANSION * int(csize):
        raise FileFormatError(f"{h.path}: PCD binary_compressed header claims {need} bytes, more than its {csize} "
                              f"LZF bytes can unpack to (x{_LZF_MAX_EXPANSION} at most)")
    from mapfuse.io.lzf import lzf_decompress  # numba: only loaded for compressed files

    flat = lzf_decompress(np.frombuffer(body, np.uint8, count=int(csize), offset=8), need, str(h.path))
    # the decompressed body is field-major (all x, then all y, ...): regroup into records
    arr = np.empty(h.n, dtype=h.dtype)
    pos = 0
    for name in h.names:
        sub = h.dtype.fields[name][0]
        nbytes = h.n * sub.itemsize
        arr[name] = flat[pos:pos + nbytes].view(sub.base).reshape((h.n,) + sub.shape)
        pos += nbytes
    return arr


def write_pcd(path: Path, cloud: PointCloud, mode: str = "binary", viewpoint: np.ndarray | None = None) -> None:
    """``mode``: ascii, binary or binary_compressed; ``viewpoint`` a 4x4 T_cloud_sensor (the sensor origin)."""
    from mapfuse.core import transforms as tf

    fields = [("x", "F", 8), ("y", "F", 8), ("z", "F", 8)]
    cols = list(cloud.points.T)
    if cloud.normals is not None:
        fields += [("normal_x", "F", 8), ("normal_y", "F", 8), ("normal_z", "F", 8)]
        cols += list(cloud.normals.T)
    if cloud.intensity is not None:
        fields.append(("intensity", "F", 8))
        cols.append(cloud.intensity)
    if cloud.labels is not None:
        fields.append(("label", "I", 4))
        cols.append(cloud.labels)
    vp = np.array([0, 0, 0, 1, 0, 0, 0], float)
    if viewpoint is not None:
        s, R, t = tf.sim3_decompose(np.asarray(viewpoint, float))
        vp = np.concatenate([t, tf.matrix_to_quat(R, "wxyz")])
    n = len(cloud)
    header = (
        "# .PCD v0.7 - written by mapfuse\nVERSION 0.7\n"
        f"FIELDS {' '.join(f[0] for f in fields)}\nSIZE {' '.join(str(f[2]) for f in fields)}\n"
        f"TYPE {' '.join(f[1] for f in fields)}\nCOUNT {' '.join('1' for _ in fields)}\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT {' '.join(repr(float(v)) for v in vp)}\nPOINTS {n}\nDATA {mode}\n"
    )
    dtypes = [np.dtype("<" + PCD_TYPES[(f[1], f[2])]) for f in fields]
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        if mode == "binary":
            arr = np.empty(n, dtype=[(f[0], d) for f, d in zip(fields, dtypes)])
            for f, c in zip(fields, cols):
                arr[f[0]] = c
            fh.write(arr.tobytes())
        elif mode == "binary_compressed":
            from mapfuse.io.lzf import lzf_compress

            flat = b"".join(np.ascontiguousarray(c, dtype=d).tobytes() for c, d in zip(cols, dtypes))
            packed = lzf_compress(flat)
            fh.write(np.array([len(packed), len(flat)], "<u4").tobytes())
            fh.write(packed)
        elif mode == "ascii":
            np.savetxt(fh, np.column_stack(cols).astype(np.float64), fmt="%.17g")
        else:
            raise FileFormatError(f"{path}: unknown PCD DATA mode {mode!r}")
