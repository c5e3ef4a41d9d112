"""E57 survey files and ROS 1 / ROS 2 (SQLite, MCAP) bags as inputs. The data folder holds no bag or E57
file, so these are written here with the formats' own writers (rosbags, pye57) from real recordings: the two
LiDAR scans of lidar_pair_koide_gicp and the fr1_xyz trajectory; then read back through read_cloud /
read_trajectory and compared with the originals, and mutated copies must fail with typed errors."""

import numpy as np
import pytest
from bag_writer import write_bag

from mapfuse.core.errors import FileFormatError, InputError, MapfuseError
from mapfuse.io import read_cloud, read_trajectory, write_cloud
from mapfuse.io.bags import read_bag_clouds


@pytest.fixture(scope="module")
def recordings(data_dir):
    d = data_dir / "lidar_pair_koide_gicp/fast_gicp"
    scans = [(100.0 + i, read_cloud(d / n).select(np.arange(0, 69000, 10))) for i, n in
             enumerate(["251370668.pcd", "251371071.pcd"])]
    traj = read_trajectory(data_dir / "evo_trajectories/freiburg1_xyz-rgbdslam_drift_short.txt")
    return scans, traj


@pytest.mark.parametrize("kind", ["ros1", "sqlite3", "mcap"])
def test_bags_read_clouds_and_trajectories(tmp_path, recordings, kind):
    scans, traj = recordings
    path = tmp_path / ("rec.bag" if kind == "ros1" else "rec")
    write_bag(path, kind, scans, traj)
    got = read_bag_clouds(path)
    assert [t for t, _ in got] == [t for t, _ in scans]
    for (_, a), (_, b) in zip(got, scans):
        assert np.allclose(a.points, b.points.astype(np.float32)) and np.allclose(a.intensity, b.intensity)
    stacked = read_cloud(path)
    assert len(stacked) == sum(len(c) for _, c in scans)
    back = read_trajectory(path)
    assert np.allclose(back.timestamps, traj.timestamps, atol=1e-6) and np.allclose(back.poses, traj.poses, atol=1e-9)


def test_bag_errors_are_typed(tmp_path, recordings):
    scans, traj = recordings
    path = tmp_path / "rec.bag"
    write_bag(path, "ros1", scans, traj)
    with pytest.raises(FileFormatError, match="no topic '/nope'"):
        read_bag_clouds(path, "/nope")
    raw = path.read_bytes()
    rng = np.random.default_rng(5)
    for cut in rng.integers(100, len(raw), 6):
        (tmp_path / "cut.bag").write_bytes(raw[:cut])
        try:
            read_cloud(tmp_path / "cut.bag")
        except MapfuseError:
            pass
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError):
        read_cloud(tmp_path / "empty")


def test_e57_round_trip_and_corruption(tmp_path, recordings):
    _, cloud = recordings[0][0]
    p = tmp_path / "scan.e57"
    write_cloud(p, cloud)
    back = read_cloud(p)
    assert np.array_equal(back.points, cloud.points) and np.allclose(back.intensity, cloud.intensity)
    raw = bytearray(p.read_bytes())
    raw[len(raw) // 2] ^= 0xFF  # libE57Format's page CRC catches this
    (tmp_path / "bad.e57").write_bytes(bytes(raw))
    with pytest.raises(FileFormatError):
        read_cloud(tmp_path / "bad.e57")
    (tmp_path / "short.e57").write_bytes(bytes(raw[:1000]))
    with pytest.raises(FileFormatError):
        read_cloud(tmp_path / "short.e57")


def _patch_ros1_chunk_size(raw: bytes, declared: int) -> bytes:
    """The first chunk record's header field size=<uint32>, rewritten in place (same length, same layout)."""
    import struct

    at = raw.index(b"compression=")  # only chunk headers carry it; size= is the field beside it
    at = raw.index(b"size=", at - 16) + 5
    return raw[:at] + struct.pack("<I", declared) + raw[at + 4:]


@pytest.mark.parametrize("compression", ["bz2", "lz4"])
def test_ros1_chunk_that_lies_about_its_size(tmp_path, recordings, compression):
    """A real-format compressed bag (rosbags' writer, real scans) whose chunk header understates, overstates
    or wildly overstates its uncompressed size: refused with the chunk named, before or while decompressing."""
    import struct

    scans, traj = recordings
    path = tmp_path / "rec.bag"
    write_bag(path, "ros1", scans, traj, compression)
    raw = path.read_bytes()
    at = raw.index(b"size=", raw.index(b"compression=") - 16) + 5
    (true_size,) = struct.unpack_from("<I", raw, at)
    assert len(read_bag_clouds(path)) == 2
    cases = {true_size // 10: "more than the", true_size + 1000: "unpacks to", 2**32 - 1: "the header lies"}
    for declared, says in cases.items():
        bad = tmp_path / f"lie{declared}.bag"
        bad.write_bytes(_patch_ros1_chunk_size(raw, declared))
        with pytest.raises(FileFormatError, match=f"bag chunk at byte .*{says}"):
            read_bag_clouds(bad)


def test_mcap_chunk_that_lies_about_its_size(tmp_path, recordings):
    """MCAP (zstd chunks): the declared size sits in the chunk record and in the summary's chunk index; both
    understated: the decoder stops at the declared size instead of unpacking the whole chunk."""
    import struct

    scans, traj = recordings
    path = tmp_path / "rec"
    write_bag(path, "mcap", scans, traj, "storage")
    mcap = next(path.glob("*.mcap"))
    raw = mcap.read_bytes()
    assert b"zstd" in raw
    pos = raw.index(b"\x06", 8)  # the first record after the header is the schema/channel set or a chunk
    while raw[pos] != 0x06:
        pos += 9 + struct.unpack_from("<Q", raw, pos + 1)[0]
    (true_size,) = struct.unpack_from("<Q", raw, pos + 9 + 16)
    mcap.write_bytes(raw.replace(struct.pack("<Q", true_size), struct.pack("<Q", true_size // 10)))
    with pytest.raises(FileFormatError, match="MCAP chunk unpacks to more than"):
        read_bag_clouds(path)
    mcap.write_bytes(raw.replace(struct.pack("<Q", true_size), struct.pack("<Q", 2**40)))
    with pytest.raises(FileFormatError, match="the header lies"):
        read_bag_clouds(path)


def test_bag_chunk_bomb_is_cut_off_at_its_declared_size(tmp_path, recordings):
    """Synthetic payload (no real data is a bomb): a bz2 chunk holding 16 MB of zeros, its header claiming
    1 MB. Reading it must fail without ever holding the 16 MB: traced peak stays far below it."""
    import tracemalloc

    from mapfuse.core.cloud import PointCloud

    _, traj = recordings
    zeros = PointCloud(np.zeros((1 << 20, 3)), intensity=np.zeros(1 << 20))
    path = tmp_path / "bomb.bag"
    write_bag(path, "ros1", [(100.0, zeros)], traj, "bz2")
    assert path.stat().st_size < 200_000
    bad = tmp_path / "bomb_lie.bag"
    bad.write_bytes(_patch_ros1_chunk_size(path.read_bytes(), 1 << 20))
    tracemalloc.start()
    try:
        with pytest.raises(FileFormatError, match="more than the 1048576 bytes"):
            read_bag_clouds(bad)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 6 << 20
