"""Corner recovery: the shared rule over per-frame (count, primary motion, fallback motion), and the
stereo-cloud ICP taking over a blurred turn. No real stereo sequence with a sharp turn exists in
../shared/data, so the stereo case is SYNTHETIC: a textured room rendered as a stereo pair per frame
(mapfuse.synthetic.render), a 90 deg turn in place with three motion-blurred frames in the middle."""

from __future__ import annotations

import numpy as np
import pytest

from mapfuse.core import transforms as tf
from mapfuse.core.errors import InputError
from mapfuse.vo.config import CornerConfig
from mapfuse.vo.corner import chain, choose_motions, collapse_flags, relative_motions


def se2(x, y, th):
    c, s = np.cos(th), np.sin(th)
    return np.array([[c, -s, x], [s, c, y], [0, 0, 1.0]])


def test_collapse_is_relative_to_the_running_median_of_unflagged_frames():
    # synthetic counts: steady ~400, a three-frame collapse, a slow dimming that is NOT a collapse
    counts = [400, 410, 390, 405, 395, 60, 20, 80, 398, 380, 350, 320, 300, 280]
    flags = collapse_flags(counts, CornerConfig(median_window=5, collapse_ratio=0.5, min_history=3))
    assert np.flatnonzero(flags).tolist() == [5, 6, 7]


def test_choose_motions_takes_the_fallback_only_where_flagged_or_failed():
    counts = [300, 300, 310, 290, 20, 300, 305]
    primary = [np.eye(3)] + [se2(1, 0, 0)] * 3 + [se2(1, 0, 0.0), None, se2(1, 0, 0)]
    fallback = [None, None, None, None, se2(0, 0, np.pi / 2), se2(1, 0, 0), None]
    d = choose_motions(counts, primary, fallback, CornerConfig(min_history=3))
    assert d.source == ["start", "primary", "primary", "primary", "fallback", "fallback", "primary"]
    assert d.flagged.tolist() == [False, False, False, False, True, True, False]
    assert d.reasons[4] == "feature collapse" and d.reasons[5] == "primary failed"
    poses = chain(d.motions)
    assert np.allclose(poses[-1], se2(3, 2, np.pi / 2))
    assert all(np.allclose(a, b) for a, b in zip(relative_motions(poses)[1:], d.motions[1:]))
    with pytest.raises(InputError, match="one entry per frame"):
        choose_motions(counts, primary[:-1], fallback)


ROOM_BOXES = [((-6, -6, 0), (6, 6, 3), True, 1.0), ((2, -1, 0), (2.6, 0.5, 1.5), False, 0.7),
              ((-1, 3, 0), (0.5, 3.8, 2.0), False, 0.8), ((4, 3, 0), (5, 4, 1), False, 0.6),
              ((-4, -4, 0), (-3, -3, 2.5), False, 0.75), ((3, -4.5, 0), (4.5, -3.5, 1.2), False, 0.65)]


@pytest.fixture(scope="module")
def blurred_turn():
    """Synthetic: 6 frames forward, a 90 deg left turn in 15 steps of 6 deg with frames 7-9 of the turn
    blurred by 25 px, 6 frames forward again; 320x240 stereo, f = 160 px, baseline 0.3 m."""
    from mapfuse.sensors.calibration import PinholeCamera, StereoCalibration
    from mapfuse.synthetic.render import Box, Scene, look_at_yaw, render

    scene = Scene([Box(lo, hi, inside, b) for lo, hi, inside, b in ROOM_BOXES], seed=3)
    W, H, B = 320, 240, 0.3
    K = np.array([[160, 0, 160], [0, 160, 120], [0, 0, 1.0]])
    cam = PinholeCamera(K, np.zeros(5), (W, H))
    calib = StereoCalibration(cam, cam, tf.make_transform(None, [-B, 0, 0]), rectified=True)
    start = np.array([-3.0, -1.0, 1.2])
    poses, blur = [], []
    for i in range(7):
        poses.append(look_at_yaw(start + [0.25 * i, 0, 0], 0.0))
        blur.append(0)
    corner = start + [1.5, 0, 0]
    for k in range(1, 16):
        poses.append(look_at_yaw(corner, np.radians(6 * k)))
        blur.append(25 if 7 <= k <= 9 else 0)
    for i in range(1, 7):
        poses.append(look_at_yaw(corner + [0, 0.25 * i, 0], np.radians(90)))
        blur.append(0)
    right = tf.make_transform(None, [B, 0, 0])
    frames = [(0.1 * i, render(scene, K, T, (W, H), b)[0], render(scene, K, T @ right, (W, H), b)[0])
              for i, (T, b) in enumerate(zip(poses, blur))]
    gt = np.array([tf.invert(poses[0]) @ T for T in poses])
    return frames, calib, gt, np.flatnonzero(blur)


def test_stereo_cloud_icp_recovers_the_blurred_turn(blurred_turn):
    from mapfuse.vo.recovery import recover_corners

    frames, calib, gt, blurred = blurred_turn
    res = recover_corners(frames, calib)
    flagged = np.flatnonzero(res.decision.flagged)
    assert set(blurred) <= set(flagged)  # every blurred frame was caught
    assert len(flagged) <= len(blurred) + 4  # and not much else
    assert all(res.decision.source[i] == "fallback" for i in blurred)

    def turn(poses):
        return np.degrees(np.linalg.norm(tf.so3_log(poses[-1][:3, :3])))

    vo_turn = turn(res.vo.trajectory.poses)
    fixed_turn = turn(res.trajectory.poses)
    assert abs(vo_turn - 90) > 10  # the plain VO loses part of the turn in the blur (measured 66 deg)
    assert abs(fixed_turn - 90) < 2.0  # the ICP bridge recovers it (measured 89.99 deg)
    err_vo = np.linalg.norm(res.vo.trajectory.poses[-1][:3, 3] - gt[-1][:3, 3])
    err_fixed = np.linalg.norm(res.trajectory.poses[-1][:3, 3] - gt[-1][:3, 3])
    assert err_fixed < 0.5 * err_vo and err_fixed < 0.3  # measured 0.66 m -> 0.14 m
    m = res.metrics()["corner_recovery"]
    assert m["flagged_frames"] == flagged.tolist() and len(m["icp"]) >= 1


@pytest.fixture(scope="module")
def aces_log(data_dir):
    from mapfuse.mapping.sources.sequences import read_carmen

    return read_carmen(data_dir / "laser2d_radish_freiburg_slam_eval/aces.clf.bz2")


def test_planar_mode_on_the_aces_corridor_turns(data_dir, aces_log):
    """Real ACES laser log (mapping's CARMEN reader): wheel odometry is the primary motion, the count is how
    many laser points the odometry motion lays onto the previous scan (it collapses where odometry slips in
    a turn), mapping's point-to-line ICP (odometry translation as its prior) the fallback. Relation errors
    (Freiburg metric, the hand-verified aces.relations) over 60 scans around each 90 deg turn."""
    from mapfuse.eval.relations import read_relations, relation_errors
    from mapfuse.vo.planar_corner import planar_corner_recovery

    rel = read_relations(data_dir / "laser2d_radish_freiburg_slam_eval/aces.relations")
    heading = np.unwrap(aces_log.odometry[:, 2])
    turn_idx = np.flatnonzero(np.abs(heading[20:] - heading[:-20]) > np.radians(80))
    turns = [i for k, i in enumerate(turn_idx) if k == 0 or i - turn_idx[k - 1] > 100]
    assert len(turns) >= 10  # the README's "about twelve 90 deg corridor turns"
    errs = {True: ([], []), False: ([], [])}
    flagged_total = used_icp = 0
    for t0 in turns:
        res = planar_corner_recovery(aces_log, t0 - 10, t0 + 50)
        flagged_total += int(res.decision.flagged.sum())
        used_icp += res.decision.source.count("fallback")
        inside = (rel[:, 0] >= res.stamps[0]) & (rel[:, 1] <= res.stamps[-1])
        if not inside.any():  # a turn the hand-verified relations do not cover
            continue
        for corrected in (True, False):
            t, r = relation_errors(res.trajectory(corrected), rel[inside])
            errs[corrected][0].extend(t)
            errs[corrected][1].extend(r)
    n = len(errs[False][0])
    assert n > 100 and flagged_total > 100 and used_icp > 0.95 * flagged_total  # 288 of 290
    t_odo, r_odo = np.mean(errs[False][0]), np.mean(errs[False][1])
    t_fix, r_fix = np.mean(errs[True][0]), np.mean(errs[True][1])
    # measured over 140 relations around 16 turns (290 of 960 scans flagged, ICP at 288): rotation
    # 1.56 -> 0.60 deg, translation 3.43 -> 3.00 cm
    assert r_fix < 0.5 * r_odo
    assert t_fix < 0.92 * t_odo


def test_planar_corner_rejects_a_range_outside_the_log(aces_log):
    from mapfuse.vo.planar_corner import planar_corner_recovery

    log = aces_log.subset(slice(0, 20))
    with pytest.raises(InputError, match="not inside the log"):
        planar_corner_recovery(log, 10, 30)
