"""The corner-recovery paper's evaluation view in `mapfuse eval`: deviation per axis along the trajectory and the
motion spikes, on a real visual-inertial run of EuRoC V1_02 against its ground truth."""

from __future__ import annotations

import json

import numpy as np

from mapfuse.cli.main import main
from mapfuse.core.trajectory import Trajectory
from mapfuse.eval import ate, deviation_report
from mapfuse.io import read_trajectory
from mapfuse.io.trajectories import write_trajectory

RUNS = "rpg_euroc_vislam/V1_02"


def _pair(data_dir):
    d = data_dir / RUNS
    return read_trajectory(d / "stamped_groundtruth.txt"), read_trajectory(sorted(d.glob("vislam_ba/stamped_ba_estimate*.txt"))[0])


def test_a_real_run_has_no_spikes_and_an_injected_jump_is_found(data_dir):
    gt, est = _pair(data_dir)
    clean = deviation_report(ate(gt, est, align="se3"))
    # the visual-inertial run is smooth: its step errors stay near their median, no spike
    assert clean["spikes"] == [] and clean["axes"]["x"]["max_abs_m"] < 0.2
    poses = est.poses.copy()
    k = len(poses) // 2
    poses[k:, 0, 3] += 0.3  # a 30 cm jump in x from pose k on, as a lost track leaves it
    jumped = deviation_report(ate(gt, Trajectory(est.timestamps, poses), align="se3"))
    assert [s["pose"] for s in jumped["spikes"]] == [k]
    assert jumped["spikes"][0]["step_error_m"] > 0.25


def test_eval_reports_the_deviation(data_dir, tmp_path, capsys):
    gt, est = _pair(data_dir)
    poses = est.poses.copy()
    poses[100:, 1, 3] -= 0.2
    write_trajectory(tmp_path / "est.tum", Trajectory(est.timestamps, poses), "tum")
    code = main(["eval", str(data_dir / RUNS / "stamped_groundtruth.txt"), str(tmp_path / "est.tum"),
                 "-o", str(tmp_path / "out")])
    assert code == 0
    assert "1 motion spike(s)" in capsys.readouterr().out
    dv = json.loads((tmp_path / "out" / "metrics.json").read_text())["deviation"]
    assert set(dv["axes"]) == {"x", "y", "z"} and dv["spikes"][0]["pose"] == 100
    assert np.isfinite(dv["spike_threshold_m"])
