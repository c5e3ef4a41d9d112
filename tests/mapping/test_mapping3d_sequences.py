"""3D odometry that cannot run away: orthonormal poses over long compositions, tracking lost on a sequence
whose motion cannot be followed (reported in metrics.json), and the real LiDAR keyframe sequences of
lidar3d_fastlio_keyframes against their SLAM reference (slow)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mapfuse.core import transforms as tf
from mapfuse.mapping.scan3d.config import Odometry3DConfig
from mapfuse.mapping.scan3d.odometry import Odometry3D, orthonormalized
from mapfuse.synthetic.scan_cuts import cut_scans, loop_path


def _run(argv):
    from mapfuse.cli.main import main

    return main(argv)



def _orthogonality(T: np.ndarray) -> float:
    R = T[:3, :3]
    return float(np.abs(R.T @ R - np.eye(3)).max())


def test_poses_stay_rotations_over_10000_compositions(environment):
    """Each increment a registration returns is a rotation only to its last bits; a product of 10,000 of
    them, unchecked, drifts off the rotation group (GICP's run ended with a non-positive determinant)."""
    odo = Odometry3D(Odometry3DConfig(max_range=30.0))
    odo.add(cut_scans(environment, loop_path(1, 8.0), 30.0, 5000, seed=1)[0])
    rng = np.random.default_rng(0)
    inc = tf.make_transform(tf.euler_zyx_to_matrix(*np.deg2rad([3.0, -2.0, 7.0])), [0.2, 0.01, -0.02])
    inc[:3, :3] += 1e-7 * rng.standard_normal((3, 3))  # as off as a float32 rotation
    unchecked = np.eye(4)
    for _ in range(10000):
        odo.skip(inc)
        unchecked = unchecked @ inc
    assert _orthogonality(unchecked) > 1e-4  # what the product becomes without the correction (8e-4)
    worst = max(_orthogonality(T) for T in odo.poses)
    assert worst < 1e-12 and min(np.linalg.det(T[:3, :3]) for T in odo.poses) > 0.999999
    np.testing.assert_allclose(orthonormalized(odo.poses[-1]), odo.poses[-1], atol=1e-12)


def test_motion_that_cannot_be_followed_stops_the_pose_and_says_so(environment, data_dir, tmp_path, caplog):
    """Twelve scans cut along a circle (1.25 m a step), then eight real keyframes of another place (hkumb):
    after lost_after doubtful scans the pose is no longer predicted forward, the scans stay out of the map and
    metrics.json names the span. Before, the last motion kept being applied (hkumb ran off to 693 m)."""
    from mapfuse.core.cloud import PointCloud
    from mapfuse.io import read_cloud, write_cloud

    poses = loop_path(40, 8.0)[:12]
    scans = cut_scans(environment, poses, 30.0, 15000, seed=5)
    foreign = sorted((data_dir / "lidar3d_fastlio_keyframes/hkumb/Scans").glob("*.pcd"))[100:108]
    folder = tmp_path / "scans"
    folder.mkdir()
    for i, pts in enumerate(scans + [read_cloud(p).points for p in foreign]):
        write_cloud(folder / f"{i:06d}.npy", PointCloud(pts))
    out = tmp_path / "out"
    assert _run(["map", str(folder), "-o", str(out), "--no-progress", "--no-loops"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    lost_after = Odometry3DConfig().lost_after
    assert m["tracking_lost"] == [[12, 19]]
    assert m["events"]["tracking_lost"] == 1 and m["events"]["kept_out_of_map"] >= 1
    assert "no longer predicted forward" in caplog.text
    from mapfuse.io import read_trajectory

    est = read_trajectory(out / "trajectory.tum").poses
    step = np.linalg.norm(est[11, :3, 3] - est[10, :3, 3])
    away = np.linalg.norm(est[12:, :3, 3] - est[11, :3, 3], axis=1)
    # measured: 1.25, 2.5, then 3.73 m for every later scan (constant velocity 8 steps on: 10 m)
    assert away.max() <= lost_after * step + 0.1
    np.testing.assert_allclose(est[12 + lost_after:, :3, 3], est[12 + lost_after - 1, :3, 3][None].repeat(
        len(est) - 12 - lost_after, 0), atol=0.05)


def _kitti_poses(path) -> np.ndarray:
    P = np.loadtxt(path).reshape(-1, 3, 4)
    return np.concatenate([P, np.tile([[[0.0, 0.0, 0.0, 1.0]]], (len(P), 1, 1))], axis=1)


@pytest.mark.slow
def test_hand_held_keyframes_with_their_loop_against_the_slam_reference(data_dir):
    """hku2: 266 real solid-state keyframes of a hand-held walk (58.5 m, turning 7 deg a step and reversing)
    with the defaults of `mapfuse map`: ATE against the SLAM reference (FAST-LIO2 + SC-PGO, ~2 cm locally),
    the start-end loop found and no loop accepted that the reference contradicts. Measured: ATE 0.106 m
    (odometry 0.095 m; was 9.1 m before the robust odometry; KISS-ICP 0.83 m with its defaults, 0.49 m at a
    0.5 m voxel), 218 loops right, 0 wrong."""
    from mapfuse.core.trajectory import Trajectory
    from mapfuse.eval import ate
    from mapfuse.io import read_cloud
    from mapfuse.mapping.config import MapConfig
    from mapfuse.mapping.scan3d.mapper import map_scans

    seq = data_dir / "lidar3d_fastlio_keyframes/hku2"
    ref = _kitti_poses(seq / "optimized_poses.txt")
    stamps = np.loadtxt(seq / "times.txt")
    scans = ((read_cloud(p), None) for p in sorted((seq / "Scans").glob("*.pcd")))
    res = map_scans(scans, stamps, MapConfig())
    assert ate(Trajectory(stamps, ref), Trajectory(stamps, res.poses), align="se3").rmse_m < 0.2
    assert ate(Trajectory(stamps, ref), Trajectory(stamps, res.odometry_poses), align="se3").rmse_m < 0.2
    accepted = [c for c in res.loops if c.accepted]
    for c in accepted:  # right loops are within 0.25 m / 1 deg of the reference's (itself ~0.2 m off there)
        E = tf.invert(tf.invert(ref[c.candidate]) @ ref[c.query]) @ np.array(c.relative_pose)
        assert np.linalg.norm(E[:3, 3]) < 1.0 and np.degrees(np.linalg.norm(tf.so3_log(E[:3, :3]))) < 5.0
    n = len(ref)
    assert any(min(c.query, c.candidate) < 0.1 * n and max(c.query, c.candidate) > 0.9 * n for c in accepted)
    assert res.odometry.lost_spans == []
