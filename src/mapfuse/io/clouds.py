"""Point cloud readers and writers: PLY, PCD, LAS/LAZ, XYZ/CSV/TXT, NPY, KITTI .bin.

Readers are strict: a truncated or malformed file raises FileFormatError naming the file.
Non-finite points are dropped with a warning that says how many.
Writers keep float64 precision (PLY double, LAS with a centred offset, text with repr digits).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from mapfuse.cloud import PointCloud
from mapfuse.errors import FileFormatError
from mapfuse.io.atomic import atomic_path

log = logging.getLogger(__name__)

CLOUD_FORMATS = ("ply", "pcd", "las", "laz", "xyz", "csv", "txt", "npy", "bin")


def cloud_format(path: str | Path, fmt: str | None = None) -> str:
    fmt = (fmt or Path(path).suffix.lstrip(".")).lower()
    if fmt not in CLOUD_FORMATS:
        raise FileFormatError(f"{path}: unknown point cloud format {fmt!r}; known: {', '.join(CLOUD_FORMATS)}")
    return fmt


def read_cloud(path: str | Path, fmt: str | None = None) -> PointCloud:
    """Read a point cloud; the format comes from the extension unless ``fmt`` is given."""
    path = Path(path)
    fmt = cloud_format(path, fmt)
    if not path.is_file():
        raise FileFormatError(f"{path}: no such file")
    reader = {
        "ply": _read_ply, "pcd": _read_pcd, "las": _read_las, "laz": _read_las,
        "xyz": _read_text, "csv": _read_text, "txt": _read_text, "npy": _read_npy, "bin": _read_kitti_bin,
    }[fmt]
    try:
        cloud = reader(path)
    except FileFormatError:
        raise
    except Exception as exc:  # third-party parsers raise many types for corrupt files
        raise FileFormatError(f"{path}: cannot read as {fmt} ({type(exc).__name__}: {exc})") from None
    cloud, dropped = cloud.drop_nonfinite()
    if dropped:
        log.warning("%s: dropped %d points with NaN/inf coordinates", path, dropped)
    if len(cloud) == 0:
        raise FileFormatError(f"{path}: contains no valid points")
    return cloud


def write_cloud(path: str | Path, cloud: PointCloud, fmt: str | None = None, binary: bool = True) -> None:
    """Write atomically; attributes the format can hold are kept."""
    path = Path(path)
    fmt = cloud_format(path, fmt)
    writer = {
        "ply": _write_ply, "pcd": _write_pcd, "las": _write_las, "laz": _write_las,
        "xyz": _write_text, "csv": _write_text, "txt": _write_text, "npy": _write_npy, "bin": _write_kitti_bin,
    }[fmt]
    with atomic_path(path) as tmp:
        writer(tmp, cloud, binary) if fmt in ("ply", "pcd") else writer(tmp, cloud)


# ---------------------------------------------------------------- PLY
_PLY_INTENSITY = ("intensity", "scalar_intensity", "scalar_Intensity", "reflectance")
_PLY_LABEL = ("label", "class", "classification", "robot", "scalar_label")


def _colors_to_float(c: np.ndarray) -> np.ndarray:
    c = np.asarray(c)
    if np.issubdtype(c.dtype, np.integer):
        return c.astype(float) / (65535.0 if c.max(initial=0) > 255 else 255.0)
    return c.astype(float)


def _read_ply(path: Path) -> PointCloud:
    from plyfile import PlyData

    import warnings

    with warnings.catch_warnings():
        # range_grid elements of Cyberware scans hold empty rows; plyfile warns about each
        warnings.simplefilter("ignore", UserWarning)
        ply = PlyData.read(str(path))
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
    if "timestamp" in names:
        kwargs["timestamps"] = np.asarray(v["timestamp"], dtype=np.float64)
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


# ---------------------------------------------------------------- PCD
_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}


def _read_pcd(path: Path) -> PointCloud:
    raw = path.read_bytes()
    header: dict[str, list[str]] = {}
    offset = 0
    while True:
        end = raw.find(b"\n", offset)
        if end < 0:
            raise FileFormatError(f"{path}: PCD header has no DATA line")
        line = raw[offset:end].decode("ascii", errors="replace").strip()
        offset = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            break
    try:
        names = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(names))]
        n = int(header["POINTS"][0])
    except (KeyError, ValueError, IndexError) as exc:
        raise FileFormatError(f"{path}: PCD header incomplete ({exc})") from None
    if not (len(names) == len(sizes) == len(types) == len(counts)):
        raise FileFormatError(f"{path}: PCD FIELDS/SIZE/TYPE/COUNT lengths differ")
    dtype_fields = []
    for name, size, typ, count in zip(names, sizes, types, counts):
        if (typ, size) not in _PCD_TYPES:
            raise FileFormatError(f"{path}: unsupported PCD field type {typ}{size} for {name!r}")
        base = "<" + _PCD_TYPES[(typ, size)]
        dtype_fields.append((name, base) if count == 1 else (name, base, (count,)))
    dtype = np.dtype(dtype_fields)
    mode = header["DATA"][0].lower()
    if mode == "ascii":
        text = raw[offset:].decode("ascii", errors="replace").split()
        width = sum(counts)
        if len(text) != n * width:
            raise FileFormatError(f"{path}: PCD ascii body has {len(text)} values, expected {n} x {width}")
        flat = np.array(text, dtype=np.float64).reshape(n, width)
        arr = np.empty(n, dtype=dtype)
        col = 0
        for (name, *_), count in zip(dtype_fields, counts):
            arr[name] = flat[:, col] if count == 1 else flat[:, col:col + count]
            col += count
    elif mode == "binary":
        need = n * dtype.itemsize
        if len(raw) - offset < need:
            raise FileFormatError(f"{path}: PCD binary body truncated ({len(raw) - offset} of {need} bytes)")
        arr = np.frombuffer(raw, dtype=dtype, count=n, offset=offset)
    else:
        raise FileFormatError(f"{path}: PCD DATA {mode} is not supported (use ascii or binary)")
    for axis in "xyz":
        if axis not in names:
            raise FileFormatError(f"{path}: PCD lacks field {axis!r}")
    kwargs = {}
    if "intensity" in names:
        kwargs["intensity"] = arr["intensity"].astype(np.float64)
    if all(c in names for c in ("normal_x", "normal_y", "normal_z")):
        kwargs["normals"] = np.column_stack([arr["normal_x"], arr["normal_y"], arr["normal_z"]]).astype(np.float64)
    if "rgb" in names:
        packed = np.ascontiguousarray(arr["rgb"]).view(np.uint32) if arr["rgb"].dtype.itemsize == 4 else None
        if packed is not None:
            kwargs["colors"] = np.column_stack([(packed >> 16) & 255, (packed >> 8) & 255, packed & 255]) / 255.0
    if "label" in names:
        kwargs["labels"] = arr["label"].astype(np.int64)
    pts = np.column_stack([arr["x"], arr["y"], arr["z"]]).astype(np.float64)
    return PointCloud(pts, **kwargs)


def _write_pcd(path: Path, cloud: PointCloud, binary: bool) -> None:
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
    n = len(cloud)
    header = (
        "# .PCD v0.7 - written by mapfuse\nVERSION 0.7\n"
        f"FIELDS {' '.join(f[0] for f in fields)}\nSIZE {' '.join(str(f[2]) for f in fields)}\n"
        f"TYPE {' '.join(f[1] for f in fields)}\nCOUNT {' '.join('1' for _ in fields)}\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {'binary' if binary else 'ascii'}\n"
    )
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        if binary:
            dtype = np.dtype([(f[0], "<" + _PCD_TYPES[(f[1], f[2])]) for f in fields])
            arr = np.empty(n, dtype=dtype)
            for f, c in zip(fields, cols):
                arr[f[0]] = c
            fh.write(arr.tobytes())
        else:
            table = np.column_stack(cols).astype(np.float64)
            np.savetxt(fh, table, fmt="%.17g")


# ---------------------------------------------------------------- LAS / LAZ
def _read_las(path: Path) -> PointCloud:
    import laspy

    las = laspy.read(str(path))
    pts = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)]).astype(np.float64)
    kwargs = {}
    dims = set(las.point_format.dimension_names)
    if "intensity" in dims:
        kwargs["intensity"] = np.asarray(las.intensity, dtype=np.float64)
    if "classification" in dims:
        kwargs["labels"] = np.asarray(las.classification, dtype=np.int64)
    if {"red", "green", "blue"} <= dims:
        kwargs["colors"] = _colors_to_float(np.column_stack([las.red, las.green, las.blue]).astype(np.uint16))
    if "gps_time" in dims:
        kwargs["timestamps"] = np.asarray(las.gps_time, dtype=np.float64)
    return PointCloud(pts, **kwargs)


def _write_las(path: Path, cloud: PointCloud) -> None:
    import laspy

    has_color = cloud.colors is not None
    header = laspy.LasHeader(point_format=3 if has_color else 1, version="1.2")
    lo, hi = cloud.points.min(axis=0), cloud.points.max(axis=0)
    # 0.1 mm quantisation around the centre keeps 32-bit integers in range for any projected CRS
    header.offsets = np.floor((lo + hi) / 2.0)
    span = float(np.max(hi - lo)) if len(cloud) else 0.0
    header.scales = np.full(3, max(1e-4, span / 4.0e9))
    las = laspy.LasData(header)
    las.x, las.y, las.z = cloud.points[:, 0], cloud.points[:, 1], cloud.points[:, 2]
    if cloud.intensity is not None:
        las.intensity = np.clip(np.round(cloud.intensity), 0, 65535).astype(np.uint16)
    if cloud.labels is not None:
        las.classification = np.clip(cloud.labels, 0, 31).astype(np.uint8)
    if has_color:
        c = np.clip(np.round(cloud.colors * 65535.0), 0, 65535).astype(np.uint16)
        las.red, las.green, las.blue = c[:, 0], c[:, 1], c[:, 2]
    if cloud.timestamps is not None:
        las.gps_time = cloud.timestamps
    las.write(str(path))


# ---------------------------------------------------------------- text
def _read_text(path: Path) -> PointCloud:
    """Columns: x y z | x y z i | x y z r g b | x y z i r g b (comma or whitespace separated)."""
    text = path.read_text()
    rows = []
    delimiter = "," if path.suffix.lower() == ".csv" or ("," in text.split("\n", 2)[0]) else None
    width = None
    for lineno, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#") or s.startswith("//"):
            continue
        parts = s.split(delimiter) if delimiter else s.split()
        try:
            values = [float(p) for p in parts]
        except ValueError:
            if not rows and lineno <= 1:  # a header line such as "x,y,z"
                continue
            raise FileFormatError(f"{path}:{lineno}: non-numeric value in {s[:60]!r}") from None
        if width is None:
            width = len(values)
            if width not in (3, 4, 6, 7):
                raise FileFormatError(f"{path}:{lineno}: {width} columns; expected 3 (xyz), 4 (xyzi), 6 (xyzrgb) or 7")
        elif len(values) != width:
            raise FileFormatError(f"{path}:{lineno}: {len(values)} columns, previous lines have {width}")
        rows.append(values)
    if not rows:
        raise FileFormatError(f"{path}: no points")
    table = np.array(rows, dtype=np.float64)
    kwargs = {}
    if width in (4, 7):
        kwargs["intensity"] = table[:, 3]
    if width in (6, 7):
        rgb = table[:, width - 3:]
        kwargs["colors"] = rgb / 255.0 if rgb.max() > 1.0 else rgb
    return PointCloud(table[:, :3], **kwargs)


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
    arr = np.load(path, allow_pickle=False)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise FileFormatError(f"{path}: NPY array has shape {arr.shape}; expected N x 3 or more columns")
    return PointCloud(arr[:, :3].astype(np.float64), intensity=arr[:, 3] if arr.shape[1] >= 4 else None)


def _write_npy(path: Path, cloud: PointCloud) -> None:
    arr = cloud.points if cloud.intensity is None else np.column_stack([cloud.points, cloud.intensity])
    with open(path, "wb") as fh:
        np.save(fh, arr)


def _read_kitti_bin(path: Path) -> PointCloud:
    raw = np.fromfile(path, dtype="<f4")
    if raw.size == 0 or raw.size % 4:
        raise FileFormatError(f"{path}: KITTI .bin must hold N x 4 float32 values, found {raw.size} floats")
    arr = raw.reshape(-1, 4)
    return PointCloud(arr[:, :3].astype(np.float64), intensity=arr[:, 3].astype(np.float64))


def _write_kitti_bin(path: Path, cloud: PointCloud) -> None:
    # the format is float32 by definition; that precision loss is the format's, not ours
    inten = cloud.intensity if cloud.intensity is not None else np.zeros(len(cloud))
    np.column_stack([cloud.points, inten]).astype("<f4").tofile(path)
