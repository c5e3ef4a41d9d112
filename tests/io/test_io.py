"""Readers and writers: real files from ../shared/data, round trips, and bad input."""

import logging

import numpy as np
import pytest

from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import FileFormatError, InputError
from mapfuse.io import read_cloud, read_trajectory, write_cloud, write_trajectory
from mapfuse.io.transforms import read_transform, write_transform


def test_bunny_ply(data_dir):
    c = read_cloud(data_dir / "stanford_bunny_scans/data/bun000.ply")
    assert len(c) == 40256
    assert 0.1 < c.extent() < 0.3  # metres


def test_lidar_ply_equals_pcd(data_dir):
    d = data_dir / "lidar_pair_koide_gicp"
    for ply, pcd in (("small_gicp/source.ply", "fast_gicp/251371071.pcd"), ("small_gicp/target.ply", "fast_gicp/251370668.pcd")):
        a, b = read_cloud(d / ply), read_cloud(d / pcd)
        assert len(a) == len(b) > 60000
        assert np.array_equal(a.points, b.points)
        assert np.array_equal(a.intensity, b.intensity)


def test_las_files_keep_large_coordinates(data_dir):
    d = data_dir / "lidar_urban_las_pdal"
    c = read_cloud(d / "sample_c.las")
    assert len(c) == 14408
    assert c.points[:, 0].min() > 1e5  # projected coordinates, kept in float64
    assert (c.labels == 6).sum() == 12525  # building class, as the data README states
    assert c.colors is not None
    assert len(read_cloud(d / "4_6_crop.las")) == 23875
    assert len(read_cloud(d / "mvk-thin.las")) == 6280


@pytest.mark.parametrize("ext", ["ply", "pcd", "las", "laz", "xyz", "csv", "txt", "npy"])
def test_round_trip_large_coordinates(tmp_path, data_dir, ext):
    src = read_cloud(data_dir / "lidar_urban_las_pdal/sample_c.las")
    cloud = PointCloud(src.points, intensity=src.intensity if ext not in ("las", "laz") else src.intensity)
    path = tmp_path / f"c.{ext}"
    write_cloud(path, cloud)
    back = read_cloud(path)
    # LAS stores integers (here 0.1 mm quanta); the other writers keep full float64
    tol = 1e-4 if ext in ("las", "laz") else 0.0
    assert np.max(np.abs(back.points - cloud.points)) <= tol
    if ext != "npy" or cloud.intensity is not None:
        assert back.intensity is not None


def test_round_trip_ply_ascii_with_attributes(tmp_path):
    # synthetic: exercises every PLY attribute at once, which no single real file has
    rng = np.random.default_rng(0)
    n = 50
    c = PointCloud(rng.normal(size=(n, 3)) * 1e6, colors=rng.random((n, 3)), normals=rng.normal(size=(n, 3)),
                   intensity=rng.random(n), labels=rng.integers(0, 5, n), timestamps=rng.random(n))
    for binary in (True, False):
        p = tmp_path / f"a{binary}.ply"
        write_cloud(p, c, binary=binary)
        b = read_cloud(p)
        assert np.array_equal(b.points, c.points) and np.array_equal(b.labels, c.labels)
        assert np.allclose(b.colors, np.round(c.colors * 255) / 255)
        assert np.array_equal(b.normals, c.normals) and np.array_equal(b.timestamps, c.timestamps)


def test_kitti_bin_round_trip(tmp_path, data_dir):
    c = read_cloud(data_dir / "lidar_pair_koide_gicp/small_gicp/source.ply")  # float32 source data
    write_cloud(tmp_path / "s.bin", c)
    b = read_cloud(tmp_path / "s.bin")
    assert np.array_equal(b.points, c.points)


def test_pcd_ascii_round_trip(tmp_path, data_dir):
    c = read_cloud(data_dir / "lidar_pair_koide_gicp/fast_gicp/251370668.pcd")
    write_cloud(tmp_path / "a.pcd", c, binary=False)
    assert np.array_equal(read_cloud(tmp_path / "a.pcd").points, c.points)


def test_bad_cloud_files(tmp_path, data_dir):
    with pytest.raises(FileFormatError, match="unknown point cloud format"):
        read_cloud(tmp_path / "x.abc")
    with pytest.raises(FileFormatError, match="no such file"):
        read_cloud(tmp_path / "missing.ply")
    raw = (data_dir / "lidar_pair_koide_gicp/fast_gicp/251370668.pcd").read_bytes()
    (tmp_path / "trunc.pcd").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(FileFormatError, match="truncated"):
        read_cloud(tmp_path / "trunc.pcd")
    raw = (data_dir / "lidar_pair_koide_gicp/small_gicp/source.ply").read_bytes()
    (tmp_path / "trunc.ply").write_bytes(raw[: len(raw) // 3])
    with pytest.raises(FileFormatError):
        read_cloud(tmp_path / "trunc.ply")
    (tmp_path / "cols.xyz").write_text("1 2 3\n4 5 6\n7 8\n")
    with pytest.raises(FileFormatError, match=":3: 2 columns"):
        read_cloud(tmp_path / "cols.xyz")
    (tmp_path / "five.xyz").write_text("1 2 3 4 5\n")
    with pytest.raises(FileFormatError, match="5 columns"):
        read_cloud(tmp_path / "five.xyz")
    (tmp_path / "empty.xyz").write_text("")
    with pytest.raises(FileFormatError, match="no points"):
        read_cloud(tmp_path / "empty.xyz")


def test_nan_points_dropped_with_count(tmp_path, caplog):
    (tmp_path / "n.xyz").write_text("1 2 3\nnan 0 0\n4 5 inf\n7 8 9\n0 0 1\n")
    with caplog.at_level(logging.WARNING):
        c = read_cloud(tmp_path / "n.xyz")
    assert len(c) == 3
    assert "dropped 2 points" in caplog.text


def test_pointcloud_length_checks():
    with pytest.raises(InputError, match="colors has shape"):
        PointCloud(np.zeros((5, 3)), colors=np.zeros((4, 3)))
    with pytest.raises(InputError, match="N x 3"):
        PointCloud(np.zeros((5, 2)))


def test_failed_write_leaves_no_file(tmp_path):
    c = PointCloud(np.zeros((3, 3)))
    with pytest.raises(Exception):
        write_cloud(tmp_path / "bad.ply", PointCloud.__new__(PointCloud))  # broken object: writer raises
    assert not list(tmp_path.iterdir())
    write_cloud(tmp_path / "ok.ply", c)
    assert [p.name for p in tmp_path.iterdir()] == ["ok.ply"]


# ---------------------------------------------------------------- trajectories
def test_real_trajectories(data_dir):
    d = data_dir / "evo_trajectories"
    assert len(read_trajectory(d / "fr2_desk_ORB.txt")) == 2893
    kitti = read_trajectory(d / "KITTI_00_ORB.txt")
    assert len(kitti) == 4541 and np.allclose(kitti.rotations[0], np.eye(3), atol=1e-6)
    euroc = read_trajectory(d / "V102_groundtruth.csv")
    # first row: p = (0.515356, 1.996773, 0.971104), q (w first) = (0.161996, 0.789985, -0.205376, 0.554528)
    assert np.allclose(euroc.positions[0], [0.515356, 1.996773, 0.971104])
    assert np.allclose(np.abs(euroc.quaternions("wxyz")[0]), np.abs([0.161996, 0.789985, -0.205376, 0.554528]), atol=1e-6)
    assert euroc.timestamps[0] == pytest.approx(1403715524.907143168)


@pytest.mark.parametrize("fmt", ["tum", "kitti", "euroc"])
def test_trajectory_round_trip(tmp_path, data_dir, fmt):
    t = read_trajectory(data_dir / "evo_trajectories/V101_openvins.txt")
    ext = {"tum": "tum", "kitti": "kitti", "euroc": "csv"}[fmt]
    write_trajectory(tmp_path / f"t.{ext}", t)
    b = read_trajectory(tmp_path / f"t.{ext}")
    assert np.allclose(b.poses, t.poses, atol=1e-12)
    if fmt == "tum":
        assert np.array_equal(b.timestamps, t.timestamps)


def test_bad_trajectory_files(tmp_path):
    (tmp_path / "empty.tum").write_text("# nothing\n")
    with pytest.raises(FileFormatError, match="no poses"):
        read_trajectory(tmp_path / "empty.tum")
    (tmp_path / "cols.tum").write_text("0 1 2 3 0 0 0 1\n1 1 2 3 0 0 1\n")
    with pytest.raises(FileFormatError, match="cols.tum:2: 7 columns"):
        read_trajectory(tmp_path / "cols.tum")
    (tmp_path / "back.tum").write_text("1 0 0 0 0 0 0 1\n0.5 0 0 0 0 0 0 1\n")
    with pytest.raises(FileFormatError, match="not non-decreasing"):
        read_trajectory(tmp_path / "back.tum")
    (tmp_path / "odd.txt").write_text("1 2 3 4 5\n")
    with pytest.raises(FileFormatError, match="5 columns"):
        read_trajectory(tmp_path / "odd.txt")
    (tmp_path / "zero.tum").write_text("0 1 2 3 0 0 0 0\n")
    with pytest.raises(InputError, match="zero norm"):
        read_trajectory(tmp_path / "zero.tum")


def test_transform_file(tmp_path):
    T = np.array([[0.0, -2.0, 0.0, 1e6], [2.0, 0.0, 0.0, 3.0], [0.0, 0.0, 2.0, -4.0], [0, 0, 0, 1]])
    write_transform(tmp_path / "T.txt", T)
    assert np.array_equal(read_transform(tmp_path / "T.txt"), T)
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    with pytest.raises(FileFormatError, match="16"):
        read_transform(tmp_path / "bad.txt")


def test_bunny_conf_convention(data_dir, tmp_path):
    """bun.conf with the conjugate quaternion: bun045 mapped into bun000's frame lies on bun000."""
    from mapfuse.core import transforms as tf
    from mapfuse.geometry.neighbors import NeighborIndex
    from mapfuse.io.datasets import read_bunny_conf

    d = data_dir / "stanford_bunny_scans/data"
    poses = read_bunny_conf(d / "bun.conf")
    assert np.allclose(poses["bun000.ply"], np.eye(4)) and len(poses) == 10
    src, tgt = read_cloud(d / "bun045.ply"), read_cloud(d / "bun000.ply")
    T = tf.invert(poses["bun000.ply"]) @ poses["bun045.ply"]
    _, d2 = NeighborIndex(tgt.points).nearest(tf.apply(T, src.points))
    _, d2_plain = NeighborIndex(tgt.points).nearest(src.points)
    assert np.median(np.sqrt(d2)) < 0.001 < np.median(np.sqrt(d2_plain))
    (tmp_path / "bad.conf").write_text("bmesh a.ply 1 2 3\n")
    with pytest.raises(FileFormatError, match=":1: a bmesh line"):
        read_bunny_conf(tmp_path / "bad.conf")
