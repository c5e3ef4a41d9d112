"""Relative pose of image pairs of KITTI 06 against ground truth, and the vertical-disparity signature of
the rectified stereo pair 12 L->R: a yaw theta between the rectified cameras shows only as dy ~ theta*x*y/f
(the horizontal part is absorbed by the depths), so a least-squares fit of dy over the sub-pixel matches says
what rotation the pixels themselves support.

    PYTHONPATH=src python bench/diagnostics/relpose_stereo_pair.py [--data ../shared/data]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.io.trajectories import read_trajectory
from mapfuse.vo.config import VOConfig
from mapfuse.vo.features import to_gray
from mapfuse.vo.images import load_calibration, read_image
from mapfuse.vo.relpose import matched_points, relpose_pair, relpose_stereo


def direction_error_deg(t, t_gt):
    c = np.dot(t, t_gt) / (np.linalg.norm(t) * np.linalg.norm(t_gt))
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


def row(name, T, T_gt, res, seconds):
    s = f"{name:24s} rotation error {tf.rotation_error_deg(T[:3, :3], T_gt[:3, :3]):.3f} deg, direction error " \
        f"{direction_error_deg(T[:3, 3], T_gt[:3, 3]):.2f} deg, {res.inliers}/{res.matches} inliers, {seconds:.2f} s"
    if res.metric:
        s += f", scale error {100 * (np.linalg.norm(T[:3, 3]) / np.linalg.norm(T_gt[:3, 3]) - 1):+.2f} %"
    print(s)


def yaw_signature(left: np.ndarray, right: np.ndarray, K: np.ndarray, refine: bool) -> None:
    cfg = VOConfig()
    cfg.features.refine_matches = refine
    ua, ub, _ = matched_points(to_gray(left), to_gray(right), cfg)
    dy = ub[:, 1] - ua[:, 1]
    x, y = ua[:, 0] - K[0, 2], ua[:, 1] - K[1, 2]
    keep = np.abs(dy - np.median(dy)) < 2.0
    A = np.column_stack([np.ones(len(x)), x, y, x * y / K[0, 0]])[keep]
    coef, *_ = np.linalg.lstsq(A, dy[keep], rcond=None)
    rms0, rms1 = np.sqrt(np.mean(dy[keep] ** 2)), np.sqrt(np.mean((dy[keep] - A @ coef) ** 2))
    print(f"  {'KLT-refined' if refine else 'raw ORB'} matches ({keep.sum()}): dy = c + a x + b y + theta x y / f fits "
          f"theta = {np.degrees(coef[3]):.3f} deg; RMS dy {rms0:.3f} -> {rms1:.3f} px")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[3] / "shared" / "data"))
    d = Path(ap.parse_args().data) / "kitti_odometry_06_frames_pyslam"
    calib = load_calibration(d / "KITTI04-12.yaml")
    gt = read_trajectory(d / "06.txt", "kitti")
    img = {n: read_image(d / f"kitti06-{n}.png") for n in ("12", "12-R", "13", "435", "436")}
    t0 = time.perf_counter()
    r = relpose_pair(img["12"], img["12-R"], calib)
    row("stereo pair 12 L->R", r.T_b_a, calib.T_right_left, r, time.perf_counter() - t0)
    print("  rotation vector [deg]", np.round(np.degrees(tf.so3_log(r.T_b_a[:3, :3])), 3).tolist())
    for refine in (False, True):
        yaw_signature(img["12"], img["12-R"], calib.left.K, refine)
    for a, b in (("12", "13"), ("435", "436")):
        t0 = time.perf_counter()
        r = relpose_pair(img[a], img[b], calib)
        row(f"{a}->{b}", r.T_b_a, tf.invert(gt.poses[int(b)]) @ gt.poses[int(a)], r, time.perf_counter() - t0)
    t0 = time.perf_counter()
    r = relpose_stereo(img["12"], img["12-R"], img["13"], calib)
    row("12->13 stereo (metric)", r.T_b_a, tf.invert(gt.poses[13]) @ gt.poses[12], r, time.perf_counter() - t0)


if __name__ == "__main__":
    main()
