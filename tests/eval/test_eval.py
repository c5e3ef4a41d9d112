"""Trajectory evaluation against evo's numbers on evo's own data, plus runs, splines and bad input.

The expected values were computed with evo 1.38.1 (evo.main_ape.ape on the translation part, after
evo.core.sync.associate_trajectories with max_diff=0.01 s; KITTI without association). evo is not a
dependency: the numbers are pinned here.
"""

import glob
import json

import numpy as np
import pytest

from mapfuse.cli.main import main
from mapfuse.core import transforms as tf
from mapfuse.core.errors import AssociationError, FileFormatError, InputError
from mapfuse.core.trajectory import Trajectory
from mapfuse.eval import ate, registration_errors, repeated_runs, rpe, spline_distance
from mapfuse.io import read_trajectory

EVO = {  # name: (ground truth, estimate, align, assoc, rmse, mean, median, max, matched)
    "fr2_desk_se3": ("fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt", "se3", "time",
                     0.008118977562044926, 0.0074917768702161495, 0.007414629829316952, 0.024299593694385276, 2174),
    "fr2_desk_mono_sim3": ("fr2_desk_groundtruth.txt", "fr2_desk_ORB_kf_mono.txt", "sim3", "time",
                           0.007729264783424068, 0.007103615951625619, 0.007099822211333756, 0.015688557595242313, 118),
    "kitti00_se3": ("KITTI_00_gt.txt", "KITTI_00_ORB.txt", "se3", "index",
                    1.3034497145650337, 1.1569971285389835, 1.0656247695557912, 3.587949120678975, 4541),
    "v102_se3": ("V102_groundtruth.csv", "V102.txt", "se3", "time",
                 0.09172711520685745, 0.08152162194619841, 0.07791194901949514, 0.2558167338139711, 798),
}


@pytest.mark.parametrize("case", list(EVO))
def test_ate_matches_evo(data_dir, case):
    gt_name, est_name, align, assoc, rmse, mean, median, mx, matched = EVO[case]
    d = data_dir / "evo_trajectories"
    r = ate(read_trajectory(d / gt_name), read_trajectory(d / est_name), align=align, assoc=assoc)
    assert r.matched_poses == matched
    for got, want in ((r.translation["rmse_m"], rmse), (r.translation["mean_m"], mean),
                      (r.translation["median_m"], median), (r.translation["max_m"], mx)):
        assert got == pytest.approx(want, rel=1e-6)
    if align == "sim3":
        assert r.scale == pytest.approx(2.23, abs=0.01)  # the data README's monocular scale


def test_trueness_and_repeatability_over_ten_runs(data_dir):
    d = data_dir / "rpg_euroc_vislam/V1_02"
    gt = read_trajectory(d / "stamped_groundtruth.txt")
    for kind, pattern in (("rp", "vislam_rp/*.txt"), ("ba", "vislam_ba/*.txt")):
        runs = [read_trajectory(f) for f in sorted(glob.glob(str(d / pattern)))]
        assert len(runs) == 10
        out = repeated_runs(gt, runs, align="se3")
        acc = [a["rmse_m"] for a in out["accuracy"]]
        # |mean of runs - truth| <= mean of |run - truth| at every stamp (triangle inequality); the
        # accuracies come from each run's own association, hence the small allowance
        assert out["trueness"]["mean_m"] <= 1.05 * np.mean([a["mean_m"] for a in out["accuracy"]])
        assert out["common_stamps"] > 200
        assert out["repeatability"]["mean_m"] > 0
        assert out["best_run_rmse_m"] == pytest.approx(min(acc))
        assert out["repeatability_best_worst_m"] == pytest.approx(max(acc) - min(acc))
        if kind == "rp":  # data README: trial 0, SE3, V1_02 rp 0.065 m / ba 0.022 m
            assert acc[0] == pytest.approx(0.065, abs=0.002)
        else:
            assert acc[0] == pytest.approx(0.022, abs=0.002)


def test_spline_distance_on_unsynchronised_pair(data_dir):
    gt = read_trajectory(data_dir / "evo_trajectories/V101_gt.txt")
    rng = np.random.default_rng(3)
    # an 'estimate' from another clock: every 7th pose, stamps shifted by 0.3 s, small noise
    sub = gt.select(np.arange(5, len(gt) - 5, 7))
    noisy = sub.poses.copy()
    noisy[:, :3, 3] += rng.normal(scale=0.01, size=(len(sub), 3))
    est = Trajectory(sub.timestamps + 0.3, noisy)
    r = spline_distance(gt, est, window_s=1.0)
    # distance to the path is at most the 3-D noise, and well below the 0.3 s time shift's position error
    assert r["distance"]["rmse_m"] < 0.02
    shifted_err = ate(gt, est, align="none", assoc="interpolate", max_dt=0.05).rmse_m
    assert shifted_err > 3 * r["distance"]["rmse_m"]


def test_rpe_and_registration_errors(data_dir):
    d = data_dir / "evo_trajectories"
    gt, est = read_trajectory(d / "fr2_desk_groundtruth.txt"), read_trajectory(d / "fr2_desk_ORB.txt")
    r1 = rpe(gt, est, 1)
    r10 = rpe(gt, est, 10)
    assert 0 < r1["translation"]["rmse_m"] < r10["translation"]["rmse_m"] < 0.05
    rm = rpe(gt, est, 0.5, unit="m")
    assert rm["translation"]["count"] > 100
    T = tf.make_transform(tf.so3_exp([0, 0, np.radians(2)]), [0.01, 0, 0])
    e = registration_errors(T, np.eye(4))
    assert e["err_r_deg"] == pytest.approx(2.0) and e["err_t"] == pytest.approx(0.01)


def test_posyaw_alignment(data_dir):
    d = data_dir / "rpg_euroc_vislam/V1_02"
    gt = read_trajectory(d / "stamped_groundtruth.txt")
    est = read_trajectory(d / "vislam_ba/stamped_ba_estimate0.txt")
    r4 = ate(gt, est, align="posyaw")
    r6 = ate(gt, est, align="se3")
    assert r6.rmse_m <= r4.rmse_m < 0.1  # fewer degrees of freedom can only fit worse
    assert np.allclose(r4.alignment[2, :3], [0, 0, 1], atol=1e-12)  # z axis untouched


def test_bad_inputs(tmp_path, data_dir):
    d = data_dir / "evo_trajectories"
    gt = read_trajectory(d / "fr2_desk_groundtruth.txt")
    est = read_trajectory(d / "fr2_desk_ORB.txt")
    late = Trajectory(est.timestamps + 1e5, est.poses)
    with pytest.raises(AssociationError, match="no time overlap"):
        ate(gt, late)
    with pytest.raises(AssociationError, match="equal lengths"):
        ate(gt, est, assoc="index")
    with pytest.raises(InputError, match="unknown alignment"):
        ate(gt, est, align="affine")
    (tmp_path / "e.tum").write_text("")
    with pytest.raises(FileFormatError):
        read_trajectory(tmp_path / "e.tum")


def test_cli_eval_many_runs(tmp_path, data_dir, capsys):
    d = data_dir / "rpg_euroc_vislam/V1_02"
    runs = sorted(glob.glob(str(d / "vislam_rp/*.txt")))
    out = tmp_path / "ev"
    rc = main(["eval", str(d / "stamped_groundtruth.txt"), *runs, "--align", "se3", "--rpe-delta", "10",
               "--spline", "-o", str(out)])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert len(m["estimates"]) == 10 and "trueness" in m["summary"]
    assert (out / "table.csv").read_text().count("\n") == 11
    for png in ("trajectory_top_view.png", "error_over_time.png", "error_box_plot.png"):
        assert (out / png).stat().st_size > 1000
        assert png in (out / "report.html").read_text()  # offline: images referenced by relative name
    assert "trueness" in capsys.readouterr().out


def test_cli_eval_single_keys(tmp_path, data_dir):
    d = data_dir / "evo_trajectories"
    out = tmp_path / "one"
    rc = main(["eval", str(d / "fr2_desk_groundtruth.txt"), str(d / "fr2_desk_ORB_kf_mono.txt"), "--align", "sim3",
               "-o", str(out)])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    for k in ("rmse_m", "mean_m", "median_m", "max_m", "mae_m"):
        assert k in m["ate"]
    assert m["ate"]["rmse_m"] == pytest.approx(EVO["fr2_desk_mono_sim3"][4], rel=1e-6)
    assert np.array(m["alignment"]).shape == (4, 4) and m["matched_poses"] == 118 and m["scale"] > 2


def test_cli_eval_bad_file_one_line(tmp_path, data_dir, capsys):
    (tmp_path / "bad.tum").write_text("0 1 2\n")
    rc = main(["eval", str(data_dir / "evo_trajectories/fr2_desk_groundtruth.txt"), str(tmp_path / "bad.tum")])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "3 columns" in err[0]


def test_cli_eval_warns_when_few_poses_match(tmp_path, data_dir, capsys, caplog):
    """A KITTI ground truth read with index stamps against an estimate stamped in seconds (times.txt) pairs a
    handful of poses: the run says so and names --assoc index, and its table carries units and the scale."""
    import numpy as np

    from mapfuse.cli.main import main
    from mapfuse.io import read_trajectory, write_trajectory

    d = data_dir / "evo_trajectories"
    est = read_trajectory(d / "KITTI_00_ORB.txt", "kitti")
    times = np.loadtxt(d / "KITTI_00_gt_times.txt")
    est_s = tmp_path / "orb_seconds.tum"
    write_trajectory(est_s, type(est)(times[:len(est)], est.poses), "tum")
    capsys.readouterr()
    assert main(["eval", str(d / "KITTI_00_gt.txt"), str(est_s)]) == 0  # a warning, not a refusal
    out = capsys.readouterr()
    assert "try --assoc index" in caplog.text and "poses matched the ground truth" in caplog.text, caplog.text
    assert "rmse [m]" in out.out and "scale" in out.out
    # the same files paired by index: no warning
    assert main(["eval", str(d / "KITTI_00_gt.txt"), str(d / "KITTI_00_ORB.txt"), "--format", "kitti",
                 "--assoc", "index"]) == 0
    assert caplog.text.count("try --assoc index") == 1


def test_cli_runs_sets_give_the_thesis_deviation_table(tmp_path, data_dir, capsys):
    """The panoramic-camera thesis's Tables 5.2-5.4 from named sets of runs (one column per set) on TUM fr1_xyz:
    RGBD-SLAM with ORB-SLAM's keyframes as two runs, and RGBD-SLAM with its drifted copy (the same trajectory
    moved rigidly: after alignment the runs coincide, so they repeat exactly)."""
    import json

    from mapfuse.cli.main import main

    d = data_dir / "evo_trajectories"
    rgbd, orb, drift = (str(d / f"freiburg1_xyz-{n}.txt") for n in ("rgbdslam", "ORB_kf_mono", "rgbdslam_drift"))
    rc = main(["eval", str(d / "freiburg1_xyz-groundtruth.txt"), "--align", "sim3", "--runs", "two", rgbd, orb,
               "--runs", "drift", rgbd, drift, "-o", str(tmp_path / "out")])
    assert rc == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].split()[-2:] == ["two", "drift"] and [ln.split(":")[0] for ln in out[1:6]] == [
        "Max", "Mean", "Min", "Trueness", "Repeatability"]
    sets = json.loads((tmp_path / "out/metrics.json").read_text())["sets"]
    two, same = sets["two"], sets["drift"]
    t = two["per_sample"]
    assert t["max_m"] > t["mean_m"] > t["min_m"] > 0
    assert two["repeatability"]["mean_m"] == pytest.approx(t["max_m"] - t["min_m"], rel=1e-9)
    assert same["repeatability"]["mean_m"] < 1e-6
    assert same["per_sample"]["max_m"] == pytest.approx(same["per_sample"]["min_m"], abs=1e-6)
    assert main(["eval", str(d / "freiburg1_xyz-groundtruth.txt"), "--runs", "one", rgbd]) == 2
    assert "at least 2 runs" in capsys.readouterr().err
