"""`mapfuse obstacles --clouds SCANS --run RUN`: a mapping run replayed into the obstacle map, its accepted loop
triggering the local rebuild (UAV obstacle-map thesis 3.3.8), on the real hku2 keyframes: the run's folder holds
FAST-LIO2's odometry as the poses at the time, the loop-closed poses as the optimised ones, and the loop the
sequence closes (keyframes 262 -> 3, 0.11 m apart). Every tenth keyframe keeps the test short (27 of 266, linked,
not copied)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mapfuse.cli.main import main
from mapfuse.core.trajectory import Trajectory
from mapfuse.io.trajectories import write_trajectory

pytestmark = pytest.mark.slow  # 27 keyframes through the obstacle chain
STEP = 10


def _kitti(path):
    a = np.loadtxt(path)
    T = np.tile(np.eye(4), (len(a), 1, 1))
    T[:, :3, :4] = a.reshape(-1, 3, 4)
    return T


def keep_of(scans):
    return sorted(scans.glob("*.pcd"))


@pytest.fixture(scope="module")
def hku2_run(data_dir, tmp_path_factory):
    d = data_dir / "lidar3d_fastlio_keyframes" / "hku2"
    out = tmp_path_factory.mktemp("hku2_run")
    keep = np.arange(0, 266, STEP)  # 0, 10, ..., 260: scan 26 is keyframe 260, next to the loop's 262
    scans = out / "scans"
    scans.mkdir()
    for k in keep:
        (scans / f"{k:06d}.pcd").symlink_to(d / "Scans" / f"{k:06d}.pcd")
    stamps = np.loadtxt(d / "times.txt")[keep]
    write_trajectory(out / "trajectory_odometry.tum", Trajectory(stamps, _kitti(d / "odom_poses.txt")[keep]), "tum")
    write_trajectory(out / "trajectory.tum", Trajectory(stamps, _kitti(d / "optimized_poses.txt")[keep]), "tum")
    loops = [{"query": 26, "candidate": 0, "accepted": True}, {"query": 10, "candidate": 4, "accepted": False}]
    (out / "loops.json").write_text(json.dumps({"loops": loops}))
    return scans, out


def test_an_accepted_loop_rebuilds_the_map_locally(hku2_run, tmp_path):
    scans, run = hku2_run
    clouds = str(scans / "*.pcd")
    assert main(["obstacles", "--clouds", clouds, "--run", str(run), "-o", str(tmp_path / "replayed"),
                 "--no-progress"]) == 0
    metrics = json.loads((tmp_path / "replayed" / "metrics.json").read_text())
    rebuild = metrics["rebuilds"]
    # one rebuild, at the accepted loop only (the refused one triggers nothing), re-adding the keyframes near it
    assert [r["at_scan"] for r in rebuild] == [26]
    assert 0 < rebuild[0]["keyframes_re_added"] < len(keep_of(scans))
    assert metrics["keyframes"]["given"] == len(keep_of(scans))


def test_run_and_its_clouds_must_agree(hku2_run, tmp_path, capsys):
    scans, run = hku2_run
    some = str(scans / "0000[0-3]*.pcd")  # 0, 10, 20, 30: 4 of the run's scans
    assert main(["obstacles", "--clouds", some, "--run", str(run), "-o", str(tmp_path / "o")]) == 2
    assert f"4 clouds for the {len(keep_of(scans))} scans" in capsys.readouterr().err
    assert main(["obstacles", "--clouds", some, "--run", str(tmp_path), "-o", str(tmp_path / "o2")]) == 2
    assert "not a `mapfuse map` output folder" in capsys.readouterr().err
