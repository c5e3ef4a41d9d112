"""Visual odometry on real data: monocular KITTI (ATE after Sim(3) and the 98 deg turn), relative pose on
KITTI 06 pairs, stereo VO on the stationary EuRoC MAV, the output files and the bad-input errors."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from mapfuse.cli.main import main
from mapfuse.core import transforms as tf
from mapfuse.core.errors import FileFormatError, InputError, RegistrationError
from mapfuse.io import read_trajectory

KITTI_MONO = "kitti_mono_2x51/KITTI_sequence_{}"
KITTI06 = "kitti_odometry_06_frames_pyslam"


@pytest.fixture(scope="session")
def mono_runs(data_dir, tmp_path_factory):
    """`mapfuse vo` then `mapfuse eval --align sim3` on both 51-frame KITTI sequences (run once)."""
    out = {}
    for seq in (1, 2):
        d = data_dir / KITTI_MONO.format(seq)
        root = tmp_path_factory.mktemp(f"vo_seq{seq}")
        assert main(["vo", str(d / "image_l"), "--calib", str(d / "calib.txt"), "-o", str(root / "vo")]) == 0
        assert main(["eval", str(d / "poses.txt"), str(root / "vo/trajectory.kitti"), "--align", "sim3",
                     "--assoc", "index", "-o", str(root / "eval")]) == 0
        out[seq] = (d, root)
    return out


@pytest.mark.parametrize("seq", [1, 2])
def test_mono_kitti_ate_under_one_percent_of_distance(mono_runs, seq):
    d, root = mono_runs[seq]
    gt = read_trajectory(d / "poses.txt", "kitti")
    m = json.loads((root / "eval/metrics.json").read_text())
    assert m["matched_poses"] == 51  # every frame posed, none dropped
    # goal of the issue: ATE RMSE <= 1 % of the travelled distance (measured 0.1-0.4 %)
    assert m["ate"]["rmse_m"] <= 0.01 * gt.path_length(), m["ate"]


@pytest.mark.parametrize("seq", [1, 2])
def test_mono_kitti_meets_the_scale_goal_on_the_51_frame_sequences(mono_runs, seq):
    """Issue 29's goal, ATE <= 0.3 % of the path: measured 0.13 % straight and 0.18 % through the 98 deg turn
    (0.39 % there before new points were kept off the image's side borders, triangulation.max_bearing_deg)."""
    d, root = mono_runs[seq]
    gt = read_trajectory(d / "poses.txt", "kitti")
    m = json.loads((root / "eval/metrics.json").read_text())
    assert m["ate"]["rmse_m"] <= 0.003 * gt.path_length(), m["ate"]


def test_mono_kitti_recovers_the_98_degree_turn(mono_runs):
    d, root = mono_runs[2]
    gt = read_trajectory(d / "poses.txt", "kitti")
    est = read_trajectory(root / "vo/trajectory.kitti", "kitti")
    R_gt = gt.poses[0, :3, :3].T @ gt.poses[-1, :3, :3]
    R_est = est.poses[0, :3, :3].T @ est.poses[-1, :3, :3]
    turn = np.degrees(np.linalg.norm(tf.so3_log(R_gt)))
    assert 97 < turn < 99
    assert tf.rotation_error_deg(R_est, R_gt) < 1.0
    # and no frame's relative rotation is far off (a failed step would show here)
    rel_err = [tf.rotation_error_deg((np.linalg.inv(est.poses[i]) @ est.poses[i + 1])[:3, :3],
                                     (np.linalg.inv(gt.poses[i]) @ gt.poses[i + 1])[:3, :3]) for i in range(50)]
    assert max(rel_err) < 0.25


def test_mono_outputs(mono_runs):
    from plyfile import PlyData

    _, root = mono_runs[2]
    vo = root / "vo"
    kitti_rows = np.loadtxt(vo / "trajectory.kitti")
    assert kitti_rows.shape == (51, 12)
    tum = read_trajectory(vo / "trajectory.tum")
    kfs = read_trajectory(vo / "keyframes.tum")
    assert len(tum) == 51 and 2 <= len(kfs) <= 51
    assert set(np.round(kfs.timestamps, 6)) <= set(np.round(tum.timestamps, 6))
    ply = PlyData.read(str(vo / "map.ply"))["vertex"]
    assert len(ply) > 1000 and ply["observations"].min() >= 2
    m = json.loads((vo / "metrics.json").read_text())
    pf = m["per_frame"]
    assert len(pf["tracked_features"]) == 51 and sum(pf["keyframe"]) == m["keyframes"] == len(kfs)
    assert np.nanmedian([v for v in pf["reprojection_px"] if v is not None]) < 1.0
    assert all(t > 0 for t in pf["time_s"])
    assert "mapfuse vo report" in (vo / "report.html").read_text()
    assert not [p for p in vo.iterdir() if p.name.startswith(".")]  # no temporary left behind
    from mapfuse.io.outputs import verify_manifest

    assert {f["name"] for f in verify_manifest(vo)["files"]} >= {"trajectory.tum", "map.ply", "metrics.json"}


@pytest.mark.slow
@pytest.mark.parametrize("seq", [1, 2])
def test_mono_kitti_orb_front_end(data_dir, tmp_path, seq):
    """`mapfuse vo --features orb` (ORB keypoints matched by descriptor, the aerial/ground paper's front end)
    poses every frame of both 51-frame KITTI sequences within 1 % of the path (measured 0.31 % straight,
    0.37 % through the 98 deg turn; KLT, the default, 0.13 % / 0.18 %)."""
    d = data_dir / KITTI_MONO.format(seq)
    assert main(["vo", str(d / "image_l"), "--calib", str(d / "calib.txt"), "--features", "orb",
                 "-o", str(tmp_path / "vo")]) == 0
    assert json.loads((tmp_path / "vo/config.json").read_text())["vo"]["features"]["detector"] == "orb"
    assert main(["eval", str(d / "poses.txt"), str(tmp_path / "vo/trajectory.kitti"), "--align", "sim3",
                 "--assoc", "index", "-o", str(tmp_path / "eval")]) == 0
    m = json.loads((tmp_path / "eval/metrics.json").read_text())
    assert m["matched_poses"] == 51
    assert m["ate"]["rmse_m"] <= 0.01 * read_trajectory(d / "poses.txt", "kitti").path_length(), m["ate"]


def test_mono_metrics_carry_a_per_keyframe_scale_consistency(mono_runs):
    """metrics.json holds, per keyframe, the log ratio of the map's depths to the poses' baseline: present for
    the keyframes with enough shared points, and near zero on both real KITTI sequences (measured: at most
    0.003 straight, 0.06 through the 98 deg turn; a wrong scale bookkeeping gives log ratios of order 1)."""
    for seq in (1, 2):
        _, root = mono_runs[seq]
        m = json.loads((root / "vo/metrics.json").read_text())
        sc = m["scale_consistency"]
        assert len(sc["log_ratio"]) == len(sc["keyframe_frames"]) == m["keyframes"]
        checked = [v for v in sc["log_ratio"] if v is not None]
        assert len(checked) == sc["checked_keyframes"] >= 0.8 * (m["keyframes"] - sc["span_keyframes"])
        assert all(np.isfinite(checked))
        assert sc["max_abs_log_ratio"] == pytest.approx(max(abs(v) for v in checked))
        assert sc["median_abs_log_ratio"] < 0.02 and sc["max_abs_log_ratio"] < 0.15


def test_vo_output_set_refuses_an_earlier_run_unless_overwrite(mono_runs, capsys):
    """The VO folder is a mapfuse output set: a second run into it is refused (nothing changes) unless
    --overwrite, which replaces the whole set."""
    d, root = mono_runs[1]
    vo = root / "vo"
    before = (vo / "trajectory.tum").read_bytes()
    args = ["vo", str(d / "image_l"), "--calib", str(d / "calib.txt"), "--max-frames", "12", "-o", str(vo)]
    assert main(args) == InputError.exit_code
    assert "pass --overwrite" in capsys.readouterr().err and (vo / "trajectory.tum").read_bytes() == before
    assert main(args + ["--overwrite"]) == 0
    assert len(read_trajectory(vo / "trajectory.tum")) == 12
    assert not [p for p in root.iterdir() if p.name.startswith(".")]  # no temporary beside it either
    assert main(["vo", str(d / "image_l"), "--calib", str(d / "calib.txt"), "-o", str(d)]) == InputError.exit_code
    assert "holds the input" in capsys.readouterr().err


def _rel_gt(gt, a, b):
    return tf.invert(gt.poses[b]) @ gt.poses[a]


def _direction_error_deg(t, t_gt):
    c = np.dot(t, t_gt) / (np.linalg.norm(t) * np.linalg.norm(t_gt))
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


@pytest.mark.parametrize("a,b", [(12, 13), (435, 436)])
def test_relpose_consecutive_kitti06(data_dir, tmp_path, a, b):
    d = data_dir / KITTI06
    gt = read_trajectory(d / "06.txt", "kitti")
    out = tmp_path / "rp.json"
    assert main(["relpose", str(d / f"kitti06-{a:02d}.png"), str(d / f"kitti06-{b:02d}.png"),
                 "--calib", str(d / "KITTI04-12.yaml"), "-o", str(out)]) == 0
    r = json.loads(out.read_text())
    T, T_gt = np.array(r["T_b_a"]), _rel_gt(gt, a, b)
    assert tf.rotation_error_deg(T[:3, :3], T_gt[:3, :3]) < 0.1  # measured 0.027 / 0.000 deg
    assert _direction_error_deg(T[:3, 3], T_gt[:3, 3]) < 3.0  # measured 0.47 / 0.42 deg
    assert r["model"] == "essential" and r["inliers"] > 200
    assert max(r["rotation_sigma_deg"]) < 0.01  # forward motion constrains all three axes (measured <= 0.003)


def test_relpose_stereo_metric_step(data_dir, tmp_path):
    d = data_dir / KITTI06
    gt = read_trajectory(d / "06.txt", "kitti")
    out = tmp_path / "rp.json"
    assert main(["relpose", str(d / "kitti06-12.png"), str(d / "kitti06-13.png"), "--right-a",
                 str(d / "kitti06-12-R.png"), "--calib", str(d / "KITTI04-12.yaml"), "-o", str(out)]) == 0
    r = json.loads(out.read_text())
    T, T_gt = np.array(r["T_b_a"]), _rel_gt(gt, 12, 13)
    assert r["metric"]
    assert abs(np.linalg.norm(T[:3, 3]) / np.linalg.norm(T_gt[:3, 3]) - 1) < 0.02  # measured 1.2 %
    assert tf.rotation_error_deg(T[:3, :3], T_gt[:3, :3]) < 0.1
    assert _direction_error_deg(T[:3, 3], T_gt[:3, 3]) < 3.0


def test_relpose_on_the_rectified_stereo_pair(data_dir):
    """Left vs right image of frame 12: ground truth R = I, t along -x. The direction is within 3 deg;
    the rotation is NOT within the issue's 0.1 deg: the sub-pixel matches of this pair carry a vertical
    disparity dy ~ theta * x * y / f (a yaw signature; a fit with theta = 0.57 deg takes their RMS dy from
    0.55 to 0.21 px, bench/relpose_stereo_pair.py), which every estimator (RANSAC, MAGSAC, LMedS, two-view
    BA) follows: the rectified pixels, not the estimator, disagree with the identity here. The yaw is not a
    physical rotation of the right camera: one of 0.57 deg would shift every disparity by theta * f = 7 px
    (the median disparity of these matches is 18 px) and put the stereo scale of 12 -> 13 off by tens of percent,
    while test_relpose_stereo_metric_step measures it within 1.2 %; so the pair carries a rectification
    residual (a keystone: the yaw with a compensating principal-point shift). The issue's goals for this
    data (rotation within 0.1 deg and direction within 3 deg of the ground-truth poses on 12 -> 13 and
    435 -> 436, the stereo pair's scale within 2 %) are asserted by the two tests above."""
    from mapfuse.vo.images import load_calibration, read_image
    from mapfuse.vo.relpose import relpose_pair

    d = data_dir / KITTI06
    calib = load_calibration(d / "KITTI04-12.yaml")
    r = relpose_pair(read_image(d / "kitti06-12.png"), read_image(d / "kitti06-12-R.png"), calib)
    assert _direction_error_deg(r.T_b_a[:3, 3], calib.T_right_left[:3, 3]) < 3.0
    rotvec = np.degrees(tf.so3_log(r.T_b_a[:3, :3]))
    assert abs(rotvec[0]) < 0.1 and abs(rotvec[2]) < 0.1  # pitch and roll are observable and near zero
    assert abs(rotvec[1]) < 0.7  # the yaw follows the data's 0.57 deg signature (measured 0.58)
    # the sideways baseline's weak axis is reported: yaw sigma 0.018 deg against 0.0025 about x and z
    sx, sy, sz = r.rotation_sigma_deg
    assert sy > 3 * max(sx, sz) and sy < 0.05


def test_stereo_vo_stationary_euroc_does_not_drift(data_dir, tmp_path):
    d = data_dir / "euroc_V1_01_micro/mav0"
    out = tmp_path / "vo"
    assert main(["vo", str(d / "cam0"), "--right", str(d / "cam1"), "--calib", str(d / "cam0/sensor.yaml"),
                 "-o", str(out)]) == 0
    est = read_trajectory(out / "trajectory.tum")
    assert len(est) == 30
    drift = np.linalg.norm(est.positions - est.positions[0], axis=1)
    assert drift.max() < 0.01  # the goal: below 1 cm over the 30 frames (measured 0.2 mm)
    gt = read_trajectory(d.parent / "V101_gt_evo.txt")
    inside = (gt.timestamps >= est.timestamps[0] - 0.01) & (gt.timestamps <= est.timestamps[-1] + 0.01)
    g = gt.poses[inside]
    assert len(g) == 30 and np.linalg.norm(g[:, :3, 3] - g[0, :3, 3], axis=1).max() < 0.01  # truly still
    # the MAV wobbles by up to 0.17 deg (Vicon); the VO's rotation from frame 0 stays as small (measured
    # at most 0.13 deg, within 0.13 deg of the Vicon's angle at every frame)
    rot_est = [tf.rotation_error_deg(est.poses[0, :3, :3], R) for R in est.rotations]
    rot_gt = [tf.rotation_error_deg(g[0, :3, :3], R) for R in g[:, :3, :3]]
    assert max(rot_est) < 0.2 and np.max(np.abs(np.subtract(rot_est, rot_gt))) < 0.2


# ---------------------------------------------------------------- bad input


def test_unreadable_image_is_a_one_line_error(data_dir, tmp_path, capsys):
    d = data_dir / KITTI06
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"not a png")
    rc = main(["relpose", str(bad), str(d / "kitti06-13.png"), "--calib", str(d / "KITTI04-12.yaml")])
    err = capsys.readouterr().err.strip()
    assert rc == FileFormatError.exit_code and len(err.splitlines()) == 1 and "broken.png" in err


def test_mismatched_left_right_sizes(data_dir):
    from mapfuse.vo.images import load_calibration, read_image
    from mapfuse.vo.pipeline import run_stereo_frames

    d = data_dir / "euroc_V1_01_micro/mav0"
    calib = load_calibration(d / "cam0/sensor.yaml")
    left = read_image(sorted((d / "cam0/data").iterdir())[0], grey=True)
    right = read_image(sorted((d / "cam1/data").iterdir())[0], grey=True)[:400]
    with pytest.raises(InputError, match="left image is 752x480, right 752x400"):
        run_stereo_frames([(0.0, left, right)], calib)


def test_calibration_that_does_not_match_the_images(data_dir, tmp_path, capsys):
    d = data_dir / KITTI_MONO.format(1)
    rc = main(["vo", str(d / "image_l"), "--calib", str(data_dir / "euroc_V1_01_micro/mav0/cam0/sensor.yaml"),
               "-o", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == InputError.exit_code and "1226x370 but the calibration is for 752x480" in err
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_black_frames_never_initialise(data_dir, tmp_path, capsys):
    black = tmp_path / "black"
    black.mkdir()
    for i in range(5):
        cv2.imwrite(str(black / f"{i:06d}.png"), np.zeros((370, 1226), np.uint8))
    d = data_dir / KITTI_MONO.format(1)
    rc = main(["vo", str(black), "--calib", str(d / "calib.txt"), "-o", str(tmp_path / "out")])
    assert rc == RegistrationError.exit_code
    assert "never initialised" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_lost_tracking_mid_sequence_is_reinitialised_and_reported(data_dir, tmp_path):
    """Real KITTI frames with two black frames spliced in after frame 14 (the blackout is made up)."""
    from mapfuse.vo.images import iter_images, load_calibration
    from mapfuse.vo.pipeline import run_mono_frames

    d = data_dir / KITTI_MONO.format(1)
    frames = list(iter_images(d / "image_l", limit=30))
    black = np.zeros_like(frames[0][1])
    seq = frames[:15] + [(frames[14][0] + 0.03, black), (frames[14][0] + 0.06, black)] + frames[15:]
    res = run_mono_frames(seq, load_calibration(d / "calib.txt"))
    events = [e["event"] for e in res.events]
    assert "textureless or black frame: no features" in events and "reinitialized" in events
    status = res.metrics()["per_frame"]["status"]
    assert status[15] == status[16] == "lost"
    # the black frames get no pose; frames after the restart do, and they continue the motion forwards
    assert 15 not in res.posed and 16 not in res.posed and res.posed[-1] == len(seq) - 1
    z = res.trajectory.positions[:, 2]
    assert z[-1] > z[np.searchsorted(res.posed, 14)]


def test_video_input_gives_the_same_kind_of_trajectory(data_dir, tmp_path):
    """The real KITTI frames packed into a video (MJPG, written here) run through VideoCapture."""
    d = data_dir / KITTI_MONO.format(2)
    files = sorted((d / "image_l").glob("*.png"))[:20]
    first = cv2.imread(str(files[0]))
    video = tmp_path / "seq2.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (first.shape[1], first.shape[0]))
    assert w.isOpened()
    for f in files:
        w.write(cv2.imread(str(f)))
    w.release()
    assert main(["vo", str(video), "--calib", str(d / "calib.txt"), "-o", str(tmp_path / "out")]) == 0
    est = read_trajectory(tmp_path / "out/trajectory.tum")
    gt = read_trajectory(d / "poses.txt", "kitti")
    assert len(est) == 20 and np.allclose(est.timestamps, np.arange(20) * 0.1)
    R_gt = gt.poses[0, :3, :3].T @ gt.poses[19, :3, :3]
    R_est = est.poses[0, :3, :3].T @ est.poses[-1, :3, :3]
    assert tf.rotation_error_deg(R_est, R_gt) < 1.0  # JPEG-compressed frames, still on the turn


def test_missing_video_and_empty_folder(tmp_path, data_dir, capsys):
    calib = str(data_dir / KITTI_MONO.format(2) / "calib.txt")
    assert main(["vo", str(tmp_path / "none.mp4"), "--calib", calib, "-o", str(tmp_path / "o")]) == 2
    assert "no such video file" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["vo", str(tmp_path / "empty"), "--calib", calib, "-o", str(tmp_path / "o")]) == 2
    assert "no images" in capsys.readouterr().err


def test_vo_config_round_trip_and_unknown_key(data_dir, tmp_path, capsys):
    assert main(["defaults", "vo"]) == 0
    (tmp_path / "vo.yaml").write_text(capsys.readouterr().out.replace("max_features: 1500", "max_features: 800"))
    d = data_dir / KITTI_MONO.format(1)
    out = tmp_path / "o"
    assert main(["vo", str(d / "image_l"), "--calib", str(d / "calib.txt"), "--config", str(tmp_path / "vo.yaml"),
                 "--max-frames", "8", "-o", str(out)]) == 0
    cfg = json.loads((out / "config.json").read_text())["vo"]
    assert cfg["features"]["max_features"] == 800
    assert max(json.loads((out / "metrics.json").read_text())["per_frame"]["tracked_features"]) <= 800
    (tmp_path / "bad.yaml").write_text("keyframes:\n  max_gapp: 3\n")
    rc = main(["vo", str(d / "image_l"), "--calib", str(d / "calib.txt"), "--config", str(tmp_path / "bad.yaml"),
               "-o", str(tmp_path / "o2")])
    err = capsys.readouterr().err
    assert rc == 2 and "bad.yaml" in err and "keyframes: unknown key 'max_gapp'" in err
    (tmp_path / "bad2.yaml").write_text("keyframes:\n  max_gap: 0\n")
    rc = main(["vo", str(d / "image_l"), "--calib", str(d / "calib.txt"), "--config", str(tmp_path / "bad2.yaml"),
               "-o", str(tmp_path / "o2")])
    err = capsys.readouterr().err
    assert rc == 2 and "vo.keyframes.max_gap: Input should be greater than or equal to 1" in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "o2").exists()


def test_vo_settings_from_the_whole_config_tree(data_dir, tmp_path, capsys):
    """One schema, one loader: `mapfuse defaults` (the whole tree) works as a `mapfuse vo --config` file."""
    import yaml

    assert main(["defaults"]) == 0
    tree = yaml.safe_load(capsys.readouterr().out)
    tree["vo"]["features"]["max_features"] = 700
    (tmp_path / "all.yaml").write_text(yaml.safe_dump(tree))
    d = data_dir / KITTI_MONO.format(1)
    out = tmp_path / "o"
    assert main(["vo", str(d / "image_l"), "--calib", str(d / "calib.txt"), "--config", str(tmp_path / "all.yaml"),
                 "--max-frames", "6", "-o", str(out)]) == 0
    assert json.loads((out / "config.json").read_text())["vo"]["features"]["max_features"] == 700
