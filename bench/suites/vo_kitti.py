"""Monocular VO over every KITTI sequence in ../shared/data, mapfuse next to two OpenCV peers, one table.

    PYTHONPATH=src python bench/suites/vo_kitti.py [--repeats 1] [--json bench/results/vo_kitti.json] [--only 07_160]
        [--set bundle.window=10 ...] [--candidates mapfuse depth_ratio]

Sequences: kitti_mono_07_160 (KITTI 07 frames 0-159, turns of 96 and 82 deg) and the two kitti_mono_2x51
sequences (06 frames 0-50 straight; a 98 deg right turn). kitti_odometry_06_frames_pyslam holds five
non-consecutive frames, not a sequence: no VO runs on it.

Candidates:
- ``mapfuse`` (default config) and ``mapfuse_orb`` (``features.detector = "orb"``), the library's VO.
- ``opencv_klt_essential_gt_scale``: KLT tracks, findEssentialMat, recoverPose, each step's length taken
  from the ground truth: OpenCV's plain chain at its best case (it has no scale of its own).
- ``depth_ratio``: the same KLT + essential chain that sets each step's length from the median ratio of the
  depths of the points it triangulated in the previous step to those of this step (clamped to 0.5-2x the
  previous step): the 60-line baseline of issue 29, with no ground truth.

Per candidate: ATE RMSE as % of the ground-truth path after Sim(3) alignment, the final heading error (the
rotation from the first to the last frame against the ground truth's), the scale drift (after the Sim(3)
alignment, the ratio of estimated to true path length over windows of ``SCALE_WINDOW_M`` metres: min, max,
and max/min - 1) and frames/s (frames decoded beforehand; threads pinned to MAPFUSE_BENCH_THREADS, default 2).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # bench/: the harness
from harness import THREADS, pin_threads  # noqa: E402

pin_threads()

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from mapfuse.core import transforms as tf
from mapfuse.core.trajectory import Trajectory  # noqa: E402
from mapfuse.eval import ate  # noqa: E402
from mapfuse.io import read_trajectory  # noqa: E402
from mapfuse.vo.config import VOConfig  # noqa: E402
from mapfuse.vo.images import iter_images, load_calibration  # noqa: E402
from mapfuse.vo.pipeline import run_mono_frames  # noqa: E402

DATA = Path(os.environ.get("MAPFUSE_DATA", Path(__file__).resolve().parents[3] / "shared" / "data"))
SEQUENCES = {  # name: (folder, image folder, ground truth)
    "07_160": ("kitti_mono_07_160", "image_0", "poses.txt"),
    "06_0-50": ("kitti_mono_2x51/KITTI_sequence_1", "image_l", "poses.txt"),
    "turn_51": ("kitti_mono_2x51/KITTI_sequence_2", "image_l", "poses.txt"),
}
SCALE_WINDOW_M = 10.0  # long enough that a pose's few-cm error does not dominate the length ratio

KLT = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))


def _detect(gray, mask_uv=None):
    mask = None
    if mask_uv is not None and len(mask_uv):
        mask = np.full(gray.shape, 255, np.uint8)
        for u, v in np.round(mask_uv).astype(int):
            cv2.circle(mask, (int(u), int(v)), 7, 0, -1)
    p = cv2.goodFeaturesToTrack(gray, 2000, 0.01, 7, mask=mask)
    return np.zeros((0, 2), np.float32) if p is None else p.reshape(-1, 2)


def klt_essential_chain(frames, K, step_length) -> Trajectory:
    """KLT + essential matrix, frame to frame; ``step_length(i, R, t, pts_a, pts_b, ids, X_a)`` sets the
    length of step i-1 -> i (X_a: the step's triangulated inliers in camera i-1, unit baseline)."""
    prev = frames[0][1]
    uv = _detect(prev)
    ids = np.arange(len(uv))
    next_id = len(uv)
    T_w = [np.eye(4)]
    for i in range(1, len(frames)):
        cur = frames[i][1]
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, uv.reshape(-1, 1, 2), None, **KLT)
        ok = st.ravel() == 1
        a, b, ids = uv[ok], nxt.reshape(-1, 2)[ok], ids[ok]
        E, mask = cv2.findEssentialMat(a, b, K, cv2.RANSAC, 0.999, 1.0)
        _, R, t, mask, X = cv2.recoverPose(E, a, b, K, distanceThresh=1e3, mask=mask)
        inl = mask.ravel() > 0
        X = (X[:3] / X[3]).T
        s = step_length(i, R, t.ravel(), ids[inl], X[inl])
        T_ba = tf.make_transform(R, t.ravel() * s)  # camera i-1 -> camera i
        T_w.append(T_w[-1] @ tf.invert(T_ba))
        uv, ids = b[inl], ids[inl]
        if len(uv) < 1000:
            fresh = _detect(cur, uv)
            uv = np.vstack([uv, fresh]).astype(np.float32)
            ids = np.concatenate([ids, np.arange(next_id, next_id + len(fresh))])
            next_id += len(fresh)
        prev = cur
    return Trajectory(np.array([f[0] for f in frames]), np.array(T_w))


def gt_scale_chain(frames, K, gt: Trajectory) -> Trajectory:
    steps = np.linalg.norm(np.diff(gt.positions, axis=0), axis=1)
    return klt_essential_chain(frames, K, lambda i, R, t, ids, X: steps[i - 1])


def depth_ratio_chain(frames, K) -> Trajectory:
    """Each step's length from the median ratio of the depths the last step triangulated (moved into this
    step's first camera, in the run's units) to those this step triangulates (unit baseline), clamped."""
    state = {"step": 1.0, "depth": {}}

    def step_length(i, R, t, ids, X):
        front = X[:, 2] > 0
        common = [(state["depth"][k], z) for k, z in zip(ids[front].tolist(), X[front, 2].tolist())
                  if k in state["depth"]]
        s = state["step"]
        if len(common) >= 10:
            d_prev, d_now = np.array(common).T
            s = float(np.clip(np.median(d_prev / d_now), 0.5 * s, 2.0 * s))
        Xb = (X[front] @ R.T + t) * s  # this step's points in camera i, in the run's units
        state["depth"] = dict(zip(ids[front].tolist(), Xb[:, 2].tolist()))
        state["step"] = s
        return s

    return klt_essential_chain(frames, K, step_length)


def scale_drift(gt: Trajectory, est: Trajectory) -> dict:
    """Length ratio of the Sim(3)-aligned estimate to the ground truth over consecutive windows of
    SCALE_WINDOW_M metres of true path."""
    r = ate(gt, est, align="sim3", assoc="index")
    s_gt = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(r.reference_xyz, axis=0), axis=1))])
    s_est = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(r.estimate_xyz, axis=0), axis=1))])
    edges = np.searchsorted(s_gt, np.arange(0.0, s_gt[-1], SCALE_WINDOW_M))
    edges = np.unique(np.append(edges, len(s_gt) - 1))
    ratios = [(s_est[j] - s_est[i]) / (s_gt[j] - s_gt[i]) for i, j in zip(edges[:-1], edges[1:])
              if s_gt[j] - s_gt[i] > 0.5 * SCALE_WINDOW_M]
    return {"window_ratio_min": float(min(ratios)), "window_ratio_max": float(max(ratios)),
            "scale_drift": float(max(ratios) / min(ratios) - 1), "window_ratios": [round(x, 3) for x in ratios]}


def evaluate(gt: Trajectory, est: Trajectory) -> dict:
    if len(est) != len(gt):
        return {"posed": len(est), "error": f"posed {len(est)} of {len(gt)} frames"}
    r = ate(gt, est, align="sim3", assoc="index")
    R_gt = gt.poses[0, :3, :3].T @ gt.poses[-1, :3, :3]
    R_est = est.poses[0, :3, :3].T @ est.poses[-1, :3, :3]
    return {"ate_rmse_m": r.rmse_m, "ate_percent_of_path": 100 * r.rmse_m / gt.path_length(),
            "ate_max_m": r.translation["max_m"],
            "final_heading_error_deg": tf.rotation_error_deg(R_est, R_gt), **scale_drift(gt, est),
            "posed": len(est)}


def make_config(settings) -> VOConfig:
    """The default config with ``section.key=value`` overrides (values parsed as JSON, else strings)."""
    cfg = VOConfig()
    for item in settings or []:
        key, value = item.split("=", 1)
        section, name = key.split(".")
        try:
            value = json.loads(value)
        except json.JSONDecodeError:
            pass
        setattr(getattr(cfg, section), name, value)
    return cfg


def candidates(frames, calib, gt, cfg: VOConfig):
    K = calib.left.K
    out = {"mapfuse": lambda: run_mono_frames(frames, calib, cfg)}
    if "detector" in VOConfig().features.__dataclass_fields__:
        orb = copy.deepcopy(cfg)
        orb.features.detector = "orb"
        out["mapfuse_orb"] = lambda: run_mono_frames(frames, calib, orb)
    out["opencv_klt_essential_gt_scale"] = lambda: gt_scale_chain(frames, K, gt)
    out["depth_ratio"] = lambda: depth_ratio_chain(frames, K)
    return out


def run_sequence(name, repeats, cfg: VOConfig, only=None) -> dict:
    folder, images, poses = SEQUENCES[name]
    d = DATA / folder
    calib = load_calibration(d / "calib.txt")
    gt = read_trajectory(d / poses, "kitti")
    frames = list(iter_images(d / images))
    run_mono_frames(frames[:8], calib)  # warm-up: numba kernels loaded
    rec = {"frames": len(frames), "path_m": gt.path_length(),
           "size": f"{frames[0][1].shape[1]}x{frames[0][1].shape[0]}"}
    for cand, fn in candidates(frames, calib, gt, cfg).items():
        if only and cand not in only:
            continue
        times, res = [], None
        for _ in range(repeats):
            t0 = time.perf_counter()
            res = fn()
            times.append(time.perf_counter() - t0)
        med = sorted(times)[len(times) // 2]
        est = res.trajectory if hasattr(res, "trajectory") else res
        rec[cand] = {"fps": len(frames) / med, **evaluate(gt, est)}
        if hasattr(res, "metrics"):
            m = res.metrics()
            rec[cand]["keyframes"] = m["keyframes"]
            if "scale_consistency" in m:
                rec[cand]["scale_consistency_max_dev"] = m["scale_consistency"]["max_abs_log_ratio"]
        print(name, cand, json.dumps({k: v for k, v in rec[cand].items() if k != "window_ratios"}), flush=True)
    return rec


def table(out) -> str:
    lines = ["| sequence | candidate | ATE % path | final heading err deg | window scale min-max | scale drift | fps |",
             "|---|---|---|---|---|---|---|"]
    for seq, rec in out["sequences"].items():
        for cand, r in rec.items():
            if not isinstance(r, dict):
                continue
            if "error" in r:
                lines.append(f"| {seq} | {cand} | {r['error']} | | | | {r['fps']:.1f} |")
                continue
            lines.append(f"| {seq} | {cand} | {r['ate_percent_of_path']:.3f} | {r['final_heading_error_deg']:.2f} | "
                         f"{r['window_ratio_min']:.3f}-{r['window_ratio_max']:.3f} | {100 * r['scale_drift']:.1f} % | "
                         f"{r['fps']:.1f} |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--json")
    ap.add_argument("--only", nargs="*", choices=list(SEQUENCES))
    ap.add_argument("--set", nargs="*", default=[], metavar="SECTION.KEY=VALUE",
                    help="config overrides for the mapfuse candidates (A/B of one setting)")
    ap.add_argument("--candidates", nargs="*", help="run only these candidates")
    args = ap.parse_args()
    cv2.setNumThreads(THREADS)
    cfg = make_config(args.set)
    out = {"threads": THREADS, "load_average": os.getloadavg(), "config_overrides": args.set, "sequences": {}}
    for name in args.only or SEQUENCES:
        out["sequences"][name] = run_sequence(name, args.repeats, cfg, args.candidates)
    out["load_average_after"] = os.getloadavg()
    print(table(out))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
