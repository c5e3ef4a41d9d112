"""`mapfuse map --as-2d`: 3D scans (LiDAR or a depth camera's cloud) projected to 2D scans and mapped by the 2D
mapper, as the panoramic-camera thesis feeds Cartographer. No real level 3D sequence with ground truth ships with
the data (the keyframe sequences are hand-held, swinging 7 deg per step), so the scans are cut from the real
outdoor LiDAR pair along a known level path (synthetic path, real geometry), as the 3D mapping tests do."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mapfuse.cli.main import main
from mapfuse.core.errors import InputError
from mapfuse.core.trajectory import Trajectory
from mapfuse.eval import ate
from mapfuse.io import read_trajectory
from mapfuse.io.trajectories import write_trajectory
from mapfuse.mapping.sources.config import Projection2DConfig
from mapfuse.mapping.sources.projected import projected_log
from mapfuse.synthetic.scan_cuts import cut_scans, loop_path

LIDAR_TO_CAMERA = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # x fwd z up -> z fwd y down


def _write(folder, scans, stamps):
    folder.mkdir(parents=True)
    for i, s in enumerate(scans):
        np.save(folder / f"{i:06d}.npy", s.astype(np.float32))
    np.savetxt(folder / "times.txt", stamps)


@pytest.mark.slow
def test_cut_lidar_scans_map_in_2d(environment, tmp_path):
    poses = loop_path(120, 6.0)  # a 38 m lap, 0.31 m and 3 deg per scan
    stamps = np.arange(len(poses)) * 0.1
    _write(tmp_path / "scans", cut_scans(environment, poses, 30.0, 20000, seed=1), stamps)
    write_trajectory(tmp_path / "gt.tum", Trajectory(stamps, poses), "tum")
    code = main(["map", str(tmp_path / "scans"), "--as-2d", "--ground-truth", str(tmp_path / "gt.tum"),
                 "-o", str(tmp_path / "out"), "--no-progress"])
    assert code == 0  # the map-quality check found nothing broken
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["scans"] == 120 and not metrics["map_quality"]["poor"]
    est = read_trajectory(tmp_path / "out" / "trajectory.tum")
    # measured 0.012 m RMSE, 0.033 m max over the lap
    assert ate(read_trajectory(tmp_path / "gt.tum"), est, align="se3").translation["rmse_m"] < 0.05


def _clouds(scans):
    from mapfuse.core.cloud import PointCloud

    return ((PointCloud(s), None) for s in scans)


def test_camera_axes_give_the_same_scans(environment):
    scans = cut_scans(environment, loop_path(6, 6.0), 30.0, 20000, seed=2)
    stamps = np.arange(6) * 0.1
    lidar = projected_log(_clouds(scans), stamps, Projection2DConfig(), "lidar")
    camera = projected_log(_clouds([s @ LIDAR_TO_CAMERA.T for s in scans]), stamps,
                           Projection2DConfig(frame="camera"), "camera")
    assert lidar.beams == camera.beams and np.allclose(lidar.ranges, camera.ranges, atol=1e-6)
    # a 360-deg LiDAR: the whole circle of bearings, most of them with a return
    assert lidar.beams == 720 and (lidar.ranges > 0).mean() > 0.5
    assert lidar.angle_start[0] == pytest.approx(-np.pi)


def test_band_without_points_is_refused(environment):
    scans = cut_scans(environment, loop_path(3, 6.0), 30.0, 5000, seed=3)
    with pytest.raises(InputError, match="height band"):
        projected_log(_clouds(scans), np.arange(3) * 0.1, Projection2DConfig(band_min=50.0, band_max=60.0), "x")


def test_as_2d_is_for_3d_sequences(data_dir, tmp_path, capsys):
    log = data_dir / "laser2d_radish_freiburg_slam_eval" / "aces.clf.bz2"
    assert main(["map", str(log), "--as-2d", "-o", str(tmp_path / "out")]) == 2
    assert "--as-2d is for 3D sequences" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
