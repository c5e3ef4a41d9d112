"""2D laser logs from ROS bags (sensor_msgs/LaserScan + nav_msgs/Odometry). The data holds no ROS laser bag, so
the first 300 scans of the real ACES log and its wheel odometry are written into ROS 1 and ROS 2 (MCAP) bags with
rosbags' own writer (tests/bag_writer.py) and read back through mapfuse."""

from __future__ import annotations

import json

import numpy as np
import pytest
from bag_writer import write_laser_bag

from mapfuse.cli.main import main
from mapfuse.io import read_trajectory
from mapfuse.mapping.sources.laser_bags import read_laser_bag
from mapfuse.mapping.sources.open import is_2d_log
from mapfuse.mapping.sources.sequences import read_carmen

LOGS = "laser2d_radish_freiburg_slam_eval"


@pytest.fixture(scope="module")
def aces300(data_dir):
    return read_carmen(data_dir / LOGS / "aces.clf.bz2").subset(slice(0, 300))


@pytest.mark.parametrize("kind", ["ros1", "mcap"])
def test_laser_scans_and_odometry_come_back_from_a_bag(aces300, tmp_path, kind):
    path = tmp_path / ("aces.bag" if kind == "ros1" else "aces_bag")
    write_laser_bag(path, kind, aces300)
    assert is_2d_log(path)
    log = read_laser_bag(path)
    assert log.ranges.shape == aces300.ranges.shape and log.kind == "LaserScan"
    assert np.allclose(log.ranges, aces300.ranges, atol=1e-5)  # float32 in the message
    assert np.allclose(log.scan_angles(7), aces300.scan_angles(7), atol=1e-6)
    assert np.allclose(log.odometry, aces300.odometry, atol=1e-9)
    bare = tmp_path / "bare.bag"
    write_laser_bag(bare, "ros1", aces300, odometry=False)
    assert read_laser_bag(bare).odometry is None


def test_a_bag_without_laser_scans_is_refused_naming_its_topics(data_dir, tmp_path, capsys):
    from bag_writer import write_bag

    from mapfuse.core.cloud import PointCloud
    from mapfuse.core.trajectory import Trajectory

    cloud = PointCloud(np.random.default_rng(0).normal(size=(100, 3)), intensity=np.zeros(100))
    traj = Trajectory(np.array([0.0, 0.1]), np.tile(np.eye(4), (2, 1, 1)))
    write_bag(tmp_path / "points.bag", "ros1", [(0.0, cloud), (0.1, cloud)], traj)
    assert main(["map", str(tmp_path / "points.bag"), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sensor_msgs/msg/LaserScan" in err[0] and "/velodyne_points" in err[0]
    assert not (tmp_path / "out").exists()


def test_map_a_laser_bag(data_dir, aces300, tmp_path):
    write_laser_bag(tmp_path / "aces.bag", "ros1", aces300)
    assert main(["map", str(tmp_path / "aces.bag"), "-o", str(tmp_path / "out"), "--no-progress",
                 "--relations", str(data_dir / LOGS / "aces.relations")]) == 0
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["scans"] == 300 and len(read_trajectory(tmp_path / "out" / "trajectory.tum")) == 300
    # ACES's relations within these scans: 0.039 m / 0.38 deg from the bag (no ODOM messages between the scans to
    # interpolate), 0.032 m / 0.36 deg from the CARMEN log itself
    rel = m["relations"]["odometry_only"]
    assert rel["translation"]["mean_m"] < 0.05 and rel["rotation"]["mean_deg"] < 0.5
