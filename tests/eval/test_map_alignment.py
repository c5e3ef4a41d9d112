"""`mapfuse eval --align map`: the evaluation frame from the maps (the panoramic-camera thesis's protocol), on the
real hku2 LiDAR keyframes: FAST-LIO2's odometry and its map against the loop-closed reference and its map."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mapfuse.cli.main import main
from mapfuse.core import transforms as tf
from mapfuse.core.cloud import PointCloud
from mapfuse.core.trajectory import Trajectory
from mapfuse.eval import ate
from mapfuse.geometry.voxel import voxel_downsample
from mapfuse.io import read_cloud, write_cloud, write_trajectory

KEYFRAMES = 80  # 0-79: about 17 m of the hand-held path
pytestmark = pytest.mark.slow  # a GICP over two 60 k-point maps per run


def _kitti(path, n):
    a = np.loadtxt(path)[:n]
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :4] = a.reshape(-1, 3, 4)
    return T


@pytest.fixture(scope="module")
def hku2_runs(data_dir, tmp_path_factory):
    d = data_dir / "lidar3d_fastlio_keyframes" / "hku2"
    scans = [read_cloud(p).points for p in sorted((d / "Scans").glob("*.pcd"))[:KEYFRAMES]]
    stamps = np.loadtxt(d / "times.txt")[:KEYFRAMES]
    ref, odo = _kitti(d / "optimized_poses.txt", KEYFRAMES), _kitti(d / "odom_poses.txt", KEYFRAMES)
    out = tmp_path_factory.mktemp("hku2_eval")

    def write(name, poses, frame=np.eye(4)):
        cloud = voxel_downsample(np.vstack([tf.apply(frame @ T, c) for T, c in zip(poses, scans)]), 0.1)
        write_cloud(out / f"{name}.ply", PointCloud(cloud))
        write_trajectory(out / f"{name}.tum", Trajectory(stamps, frame @ poses), "tum")

    write("reference", ref)
    write("odometry", odo)
    # the same odometry run expressed in another start frame, as another SLAM run would report it
    write("odometry_moved", odo, tf.make_transform(tf.euler_zyx_to_matrix(0.1, -0.05, 0.6), [5.0, -3.0, 1.0]))
    return out


def _eval(folder, estimate, tmp_path, *extra):
    out = tmp_path / f"eval_{estimate}"
    code = main(["eval", str(folder / "reference.tum"), str(folder / f"{estimate}.tum"), "--align", "map",
                 "--reference-map", str(folder / "reference.ply"), "--estimate-map", str(folder / f"{estimate}.ply"),
                 "-o", str(out), *extra])
    return code, out


def test_map_alignment_gives_the_frame_from_the_maps(hku2_runs, tmp_path):
    code, out = _eval(hku2_runs, "odometry", tmp_path)
    assert code == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["alignment"] == "map" and m["map_alignment"]["fitness"] > 0.9
    from mapfuse.io import read_trajectory

    gt, est = read_trajectory(hku2_runs / "reference.tum"), read_trajectory(hku2_runs / "odometry.tum")
    fitted = ate(gt, est, align="se3").translation["rmse_m"]
    # a trajectory fit minimises the error it reports, so the maps' frame can only show as much or more; on
    # this stretch FAST-LIO2's odometry is within centimetres either way
    assert fitted <= m["ate"]["rmse_m"] < fitted + 0.05
    # the maps' frame differs from the trajectory-fitted one by a small, non-zero amount
    moved = m["map_alignment"]["from_trajectory_alignment"]
    assert 0 < moved["translation_error"] < 0.2 and moved["rotation_error_deg"] < 1.0


def test_map_alignment_does_not_depend_on_the_estimate_frame(hku2_runs, tmp_path):
    _, a = _eval(hku2_runs, "odometry", tmp_path)
    code, b = _eval(hku2_runs, "odometry_moved", tmp_path)
    assert code == 0
    ate_a = json.loads((a / "metrics.json").read_text())["ate"]["rmse_m"]
    ate_b = json.loads((b / "metrics.json").read_text())["ate"]["rmse_m"]
    assert ate_b == pytest.approx(ate_a, abs=2e-3)


def test_maps_that_do_not_overlap_are_refused(hku2_runs, tmp_path, capsys):
    # the estimate's map carried 40 m away: no common surface, so no frame to measure in (exit 3, one line)
    far = read_cloud(hku2_runs / "odometry.ply")
    write_cloud(tmp_path / "far.ply", PointCloud(far.points + np.array([40.0, 0.0, 0.0])))
    code = main(["eval", str(hku2_runs / "reference.tum"), str(hku2_runs / "odometry.tum"), "--align", "map",
                 "--reference-map", str(hku2_runs / "reference.ply"), "--estimate-map", str(tmp_path / "far.ply"),
                 "-o", str(tmp_path / "refused")])
    assert code == 3 and not (tmp_path / "refused").exists()
    assert "map alignment" in capsys.readouterr().err


def test_map_alignment_needs_one_map_per_estimate(hku2_runs, tmp_path, capsys):
    code = main(["eval", str(hku2_runs / "reference.tum"), str(hku2_runs / "odometry.tum"), "--align", "map",
                 "--reference-map", str(hku2_runs / "reference.ply")])
    assert code == 2 and "one --estimate-map per estimate" in capsys.readouterr().err
