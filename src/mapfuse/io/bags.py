"""ROS 1 bags and ROS 2 bags (SQLite or MCAP storage, a folder with metadata.yaml) read with ``rosbags``
(pure Python): sensor_msgs/PointCloud2 topics as clouds, sensor_msgs/LaserScan topics as 2D scans,
nav_msgs/Odometry, geometry_msgs/PoseStamped and PoseWithCovarianceStamped topics as trajectories (stamps from
the message headers).

A PointCloud2 is checked before it is viewed as an array: its data length against height x row_step, its
row_step against width x point_step, and every field against the point step. Every compressed chunk
(ROS 1 bz2 / lz4, MCAP lz4 / zstd) is checked against its declared uncompressed size before rosbags reads
it (``ReaderLimits.max_bag_expansion``) and decompressed with a decoder that stops at that size.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import FileFormatError, InputError
from mapfuse.core.trajectory import Trajectory
from mapfuse.io.bounded import COMPRESSIONS, ChunkSizeError, decompress_exact
from mapfuse.io.limits import DEFAULT_LIMITS, ReaderLimits

CLOUD_TYPES = ("sensor_msgs/msg/PointCloud2",)
SCAN_TYPES = ("sensor_msgs/msg/LaserScan",)
POSE_TYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped")
# sensor_msgs/PointField datatypes
_FIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def is_bag(path: str | Path) -> bool:
    p = Path(path)
    return p.suffix.lower() == ".bag" or (p.is_dir() and (p / "metadata.yaml").is_file())


def _ros1_fields(raw: bytes) -> dict[str, bytes]:
    """The name=value fields of a ROS 1 record header."""
    import struct

    fields, pos = {}, 0
    while pos + 4 <= len(raw):
        (n,) = struct.unpack_from("<I", raw, pos)
        name, eq, value = raw[pos + 4:pos + 4 + n].partition(b"=")
        if not eq or pos + 4 + n > len(raw):
            break
        fields[name.decode("latin-1")] = value
        pos += 4 + n
    return fields


def _check_declared(path: Path, where: str, compression: str, declared: int, stored: int,
                    limits: ReaderLimits) -> None:
    if compression not in COMPRESSIONS:
        raise FileFormatError(f"{path}: {where} uses compression {compression!r} (bz2, lz4, zstd or none)")
    if compression in ("none", ""):
        if declared != stored:
            raise FileFormatError(f"{path}: uncompressed {where} declares {declared} bytes but holds {stored}")
    elif declared > limits.max_bag_expansion * stored + limits.bag_chunk_slack_bytes:
        raise FileFormatError(f"{path}: {where} declares {declared} bytes from {stored} compressed ones (more "
                              f"than x{limits.max_bag_expansion:g}: the header lies)")


def check_record_lengths(path: Path, limits: ReaderLimits = DEFAULT_LIMITS) -> dict[int, tuple[str, int]]:
    """Walk the top-level records of a ROS 1 bag or an MCAP file: every length must fit in the file, and
    every chunk's declared uncompressed size must be plausible for its compressed bytes.

    rosbags reads a record by its length field; a corrupt length (up to 2^32 or 2^64) would make it allocate
    that much before noticing the file is shorter. Returns the ROS 1 chunks by record position:
    (compression, declared uncompressed size), so decompression can be bounded by it."""
    import struct

    size = path.stat().st_size
    chunks: dict[int, tuple[str, int]] = {}
    with open(path, "rb") as fh:
        magic = fh.read(13)
        if magic.startswith(b"#ROSBAG V2.0\n"):
            pos = 13
            while pos < size:
                fh.seek(pos)
                raw = fh.read(4)
                if len(raw) < 4:
                    raise FileFormatError(f"{path}: bag record at byte {pos} is truncated")
                (hlen,) = struct.unpack("<I", raw)
                if pos + 8 + hlen > size:
                    raise FileFormatError(f"{path}: bag record header at byte {pos} ({hlen} bytes) runs past the end")
                if hlen > limits.max_bag_record_header_bytes:
                    raise FileFormatError(f"{path}: bag record header at byte {pos} claims {hlen} bytes (corrupt)")
                header = fh.read(hlen)
                (dlen,) = struct.unpack("<I", fh.read(4))
                if pos + 8 + hlen + dlen > size:
                    raise FileFormatError(f"{path}: bag record data ({dlen} bytes) runs past the end of the file")
                fields = _ros1_fields(header)
                if fields.get("op") == b"\x05":  # a chunk: compression and uncompressed size in its header
                    if len(fields.get("size", b"")) != 4:
                        raise FileFormatError(f"{path}: bag chunk at byte {pos} has no 4-byte size field")
                    compression = fields.get("compression", b"").decode("latin-1")
                    (declared,) = struct.unpack("<I", fields["size"])
                    _check_declared(path, f"bag chunk at byte {pos}", compression, declared, dlen, limits)
                    chunks[pos] = (compression, declared)
                pos += 8 + hlen + dlen
        elif magic.startswith(b"\x89MCAP0\r\n"):
            pos = 8
            while pos < size - 8:
                fh.seek(pos)
                raw = fh.read(9)
                if len(raw) < 9:
                    raise FileFormatError(f"{path}: MCAP record at byte {pos} is truncated")
                opcode, length = struct.unpack("<BQ", raw)
                if pos + 9 + length > size:
                    raise FileFormatError(f"{path}: MCAP record (opcode {opcode}, {length} bytes) runs past the end")
                if opcode == 0x06:  # chunk: start, end time, uncompressed size, crc, compression, compressed size
                    _check_mcap_chunk(path, pos, fh.read(min(length, 1 << 16)), length, limits)
                pos += 9 + length
                if opcode == 0x02:  # footer: the closing magic follows
                    break
        elif path.suffix.lower() == ".bag":
            raise FileFormatError(f"{path}: not a ROS 1 bag (no '#ROSBAG V2.0' magic)")
    return chunks


def _check_mcap_chunk(path: Path, pos: int, head: bytes, length: int, limits: ReaderLimits) -> None:
    import struct

    where = f"MCAP chunk at byte {pos}"
    if len(head) < 32:
        raise FileFormatError(f"{path}: {where} is shorter than its fixed fields")
    declared, = struct.unpack_from("<Q", head, 16)
    (n,) = struct.unpack_from("<I", head, 28)
    if 32 + n + 8 > len(head):
        raise FileFormatError(f"{path}: {where} has a compression name of {n} bytes")
    compression = head[32:32 + n].decode("latin-1")
    (stored,) = struct.unpack_from("<Q", head, 32 + n)
    if 40 + n + stored > length:
        raise FileFormatError(f"{path}: {where} holds {stored} compressed bytes in a {length}-byte record")
    _check_declared(path, where, compression, declared, stored, limits)


def _mcap_codec(compression: str):
    def codec(data, size: int) -> bytes:
        # rosbags hands the size from the summary's chunk index, which check_record_lengths did not see
        if size > DEFAULT_LIMITS.max_bag_expansion * len(data) + DEFAULT_LIMITS.bag_chunk_slack_bytes:
            raise ChunkSizeError(f"MCAP chunk index declares {size} bytes for a {compression} chunk of "
                                 f"{len(data)} (more than x{DEFAULT_LIMITS.max_bag_expansion:g}: it lies)")
        return decompress_exact(data, compression, size, "MCAP chunk")
    codec.bounded = True
    return codec


def _bound_mcap_decompression() -> None:
    """rosbags' MCAP storage decompresses a chunk whole and compares sizes afterwards; its codec table is
    keyed by name and already handed the declared size, so a bounded codec drops in for every name."""
    from rosbags.rosbag2 import storage_mcap

    table = storage_mcap.DECOMPRESSORS
    for name in ("lz4", "zstd"):
        if not getattr(table.get(name), "bounded", False):
            table[name] = _mcap_codec(name)


def _bound_ros1_decompression(reader, path: Path, chunks: dict[int, tuple[str, int]]) -> None:
    """rosbags' ROS 1 reader keeps one decompressor per chunk and ignores the chunk's declared size: give
    each chunk one that stops at that size."""
    for sub in getattr(reader, "readers", []):
        table = getattr(sub, "chunks", None)
        if not isinstance(table, dict):
            continue
        for pos, chunk in list(table.items()):
            if pos not in chunks:
                raise FileFormatError(f"{path}: the bag index names a chunk at byte {pos} that is not a chunk record")
            compression, declared = chunks[pos]
            table[pos] = chunk._replace(decompressor=lambda data, c=compression, n=declared, p=pos:
                                        decompress_exact(data, c, n, f"bag chunk at byte {p}"))


@contextmanager
def _open(path: Path, limits: ReaderLimits = DEFAULT_LIMITS):
    from rosbags.highlevel import AnyReader

    if not path.exists():
        raise FileFormatError(f"{path}: no such bag")
    chunks: dict[int, tuple[str, int]] = {}
    if path.is_dir():
        if not (path / "metadata.yaml").is_file():
            raise FileFormatError(f"{path}: a ROS 2 bag folder needs its metadata.yaml")
        for f in sorted(path.glob("*.mcap")):
            check_record_lengths(f, limits)
        _bound_mcap_decompression()
    else:
        chunks = check_record_lengths(path, limits)
    with AnyReader([path]) as reader:
        _bound_ros1_decompression(reader, path, chunks)
        try:
            yield reader
        except ChunkSizeError as exc:
            raise FileFormatError(f"{path}: {exc}") from None


def _pick(reader, path: Path, topic: str | None, types: tuple[str, ...]):
    conns = [c for c in reader.connections if c.msgtype in types]
    if topic is not None:
        conns = [c for c in conns if c.topic == topic]
    topics = sorted({c.topic for c in conns})
    if not conns:
        have = ", ".join(sorted(f"{c.topic} ({c.msgtype})" for c in reader.connections)) or "no topics"
        want = f"topic {topic!r} of type " if topic else "a topic of type "
        raise FileFormatError(f"{path}: no {want}{' / '.join(types)}; the bag has {have}")
    if len(topics) > 1:
        raise InputError(f"{path}: several matching topics ({', '.join(topics)}); name one with a topic argument")
    return conns


def _stamp(header) -> float:
    return float(header.stamp.sec) + 1e-9 * float(header.stamp.nanosec)


def pointcloud2_to_cloud(msg, source: str = "PointCloud2") -> PointCloud:
    """x, y, z (and intensity) of a PointCloud2, non-finite points dropped by the caller."""
    names = [f.name for f in msg.fields]
    for axis in "xyz":
        if axis not in names:
            raise FileFormatError(f"{source}: PointCloud2 lacks field {axis!r}")
    step, n = int(msg.point_step), int(msg.width) * int(msg.height)
    data = np.asarray(msg.data, dtype=np.uint8)
    if step <= 0 or int(msg.row_step) < int(msg.width) * step or len(data) != int(msg.row_step) * int(msg.height):
        raise FileFormatError(f"{source}: PointCloud2 data of {len(data)} bytes does not match {msg.height} rows x "
                              f"{msg.row_step} bytes ({msg.width} points of {step} bytes)")
    endian = ">" if msg.is_bigendian else "<"
    wanted = [f for f in msg.fields if f.name in ("x", "y", "z", "intensity")]
    formats, offsets = [], []
    for f in wanted:
        if f.datatype not in _FIELD_TYPES or int(f.count) != 1:
            raise FileFormatError(f"{source}: PointCloud2 field {f.name!r} has datatype {f.datatype} x {f.count}")
        formats.append(endian + _FIELD_TYPES[f.datatype])
        offsets.append(int(f.offset))
        if f.offset + np.dtype(formats[-1]).itemsize > step:
            raise FileFormatError(f"{source}: PointCloud2 field {f.name!r} lies outside the {step}-byte point")
    dtype = np.dtype({"names": [f.name for f in wanted], "formats": formats, "offsets": offsets, "itemsize": step})
    rows = data.reshape(int(msg.height), int(msg.row_step))[:, :int(msg.width) * step]
    arr = np.ascontiguousarray(rows).view(dtype).reshape(n)
    pts = np.column_stack([arr["x"], arr["y"], arr["z"]]).astype(np.float64)
    inten = arr["intensity"].astype(np.float64) if "intensity" in arr.dtype.names else None
    return PointCloud(pts, intensity=inten)


def read_bag_clouds(path: str | Path, topic: str | None = None) -> list[tuple[float, PointCloud]]:
    """Every PointCloud2 message of one topic as (header stamp [s], cloud in the message's frame)."""
    path = Path(path)
    out = []
    try:
        with _open(path) as reader:
            conns = _pick(reader, path, topic, CLOUD_TYPES)
            for conn, _, raw in reader.messages(connections=conns):
                msg = reader.deserialize(raw, conn.msgtype)
                cloud, _ = pointcloud2_to_cloud(msg, f"{path}:{conn.topic}").drop_nonfinite()
                if len(cloud):
                    out.append((_stamp(msg.header), cloud))
    except (FileFormatError, InputError):
        raise
    except Exception as exc:  # rosbags raises its own and struct/sqlite/zstd errors on corrupt bags
        raise FileFormatError(f"{path}: cannot read the bag ({type(exc).__name__}: {str(exc)[:160]})") from None
    if not out:
        raise FileFormatError(f"{path}: the PointCloud2 topic holds no valid points")
    return out


@dataclass
class LaserScans:
    """A LaserScan topic: per scan its header stamp, first bearing, bearing step and ranges (N, beams; shorter
    scans padded with 0; a reading outside [range_min, range_max] or not finite is 0: no return)."""

    topic: str
    stamps: np.ndarray
    angle_min: np.ndarray
    angle_increment: np.ndarray
    ranges: np.ndarray


def read_bag_laser(path: str | Path, scan_topic: str | None = None,
                   pose_topic: str | None = None) -> tuple[LaserScans, Trajectory | None]:
    """The LaserScan topic and, when the bag has one, its odometry / pose topic, in one pass over the bag."""
    path = Path(path)
    scans: list[tuple[float, float, float, np.ndarray]] = []
    stamps, rows = [], []
    try:
        with _open(path) as reader:
            scan_conns = _pick(reader, path, scan_topic, SCAN_TYPES)
            has_poses = pose_topic is not None or any(c.msgtype in POSE_TYPES for c in reader.connections)
            pose_conns = _pick(reader, path, pose_topic, POSE_TYPES) if has_poses else []
            for conn, _, raw in reader.messages(connections=scan_conns + pose_conns):
                msg = reader.deserialize(raw, conn.msgtype)
                if conn.msgtype in SCAN_TYPES:
                    scans.append(_scan_row(path, conn.topic, len(scans), msg))
                else:
                    stamps.append(_stamp(msg.header))
                    rows.append(_pose_row(msg, conn.msgtype))
    except (FileFormatError, InputError):
        raise
    except Exception as exc:
        raise FileFormatError(f"{path}: cannot read the bag ({type(exc).__name__}: {str(exc)[:160]})") from None
    if len(scans) < 2:
        raise FileFormatError(f"{path}: the LaserScan topic holds {len(scans)} scan(s); mapping needs at least 2")
    ranges = np.zeros((len(scans), max(len(r[3]) for r in scans)))
    for i, (*_, r) in enumerate(scans):
        ranges[i, :len(r)] = r
    laser = LaserScans(scan_conns[0].topic, *(np.array([r[k] for r in scans]) for k in range(3)), ranges)
    return laser, (_trajectory(path, stamps, rows) if pose_conns else None)


def _scan_row(path: Path, topic: str, index: int, msg) -> tuple[float, float, float, np.ndarray]:
    r = np.asarray(msg.ranges, dtype=np.float64)
    lo, hi = float(msg.range_min), float(msg.range_max)
    if not (np.isfinite(msg.angle_min) and np.isfinite(msg.angle_increment) and msg.angle_increment > 0):
        raise FileFormatError(f"{path}:{topic}: scan {index} has angle_min {msg.angle_min} and angle_increment "
                              f"{msg.angle_increment} (a positive step is needed)")
    r = np.where(np.isfinite(r) & (r >= lo) & (r <= hi) & (r > 0), r, 0.0)
    return _stamp(msg.header), float(msg.angle_min), float(msg.angle_increment), r


def read_bag_cloud(path: str | Path, topic: str | None = None) -> PointCloud:
    """All scans of a PointCloud2 topic stacked (already in one frame, e.g. a map topic), stamps per point."""
    scans = read_bag_clouds(path, topic)
    clouds = [PointCloud(c.points, intensity=c.intensity, timestamps=np.full(len(c), t)) if c.intensity is not None
              else PointCloud(c.points, timestamps=np.full(len(c), t)) for t, c in scans]
    return PointCloud.concatenate(clouds)


def read_bag_trajectory(path: str | Path, topic: str | None = None) -> Trajectory:
    """Odometry / PoseStamped / PoseWithCovarianceStamped poses of one topic (quaternions checked to 1 %)."""
    path = Path(path)
    stamps, rows = [], []
    try:
        with _open(path) as reader:
            conns = _pick(reader, path, topic, POSE_TYPES)
            for conn, _, raw in reader.messages(connections=conns):
                msg = reader.deserialize(raw, conn.msgtype)
                stamps.append(_stamp(msg.header))
                rows.append(_pose_row(msg, conn.msgtype))
    except (FileFormatError, InputError):
        raise
    except Exception as exc:
        raise FileFormatError(f"{path}: cannot read the bag ({type(exc).__name__}: {str(exc)[:160]})") from None
    return _trajectory(path, stamps, rows)


def _pose_row(msg, msgtype: str) -> list[float]:
    pose = msg.pose.pose if msgtype != "geometry_msgs/msg/PoseStamped" else msg.pose
    p, q = pose.position, pose.orientation
    return [p.x, p.y, p.z, q.x, q.y, q.z, q.w]


def _trajectory(path: Path, stamps: list, rows: list) -> Trajectory:
    from mapfuse.io.trajectories import quaternion_tolerance

    if not rows:
        raise FileFormatError(f"{path}: the pose topic holds no messages")
    table = np.asarray(rows, dtype=np.float64)
    if not np.all(np.isfinite(table)):
        raise FileFormatError(f"{path}: pose {int(np.argmax(~np.all(np.isfinite(table), axis=1)))} is not finite")
    err = np.abs(np.linalg.norm(table[:, 3:], axis=1) - 1.0)
    tol = quaternion_tolerance()
    if np.any(err > tol):
        raise FileFormatError(f"{path}: pose {int(np.argmax(err > tol))} has a quaternion of norm off 1 by more than "
                              f"{tol:g} (set MAPFUSE_QUATERNION_TOLERANCE=inf to normalise anyway)")
    order = np.argsort(np.asarray(stamps), kind="stable")
    return Trajectory.from_positions_quats(np.asarray(stamps)[order], table[order, :3], table[order, 3:], order="xyzw")
