"""Where a monocular VO run loses its scale (issue 29): per frame, after a Sim(3) alignment of the whole run to
the ground truth, the step length against the true one, next to the true rotation rate and the tracker's state.

    PYTHONPATH=src python bench/diagnostics/vo_scale_turns.py [--only 07_160] [--set section.key=value ...]
        [--span 5] [--every 1]

Columns: frame, true rotation in deg/frame, step ratio (aligned estimate / truth) over ``--span`` frames
centred on the frame, keyframe flag, PnP inliers. The summary gives the median ratio over the turn frames
(> 1 deg/frame of true rotation, segment by segment) and over the straight ones, and the ATE % of path.

Measured (main 9914ea1, default config): 07_160 ratio 0.88 at the start, rising through the first turn (frames
8-44) to 0.98, flat 0.99-1.00 on the straight, rising again through the second turn (120-150) to 1.17; turn_51
0.94 -> 1.01. Neither bundle.window (15, 25), triangulation.min_parallax_deg (2: turn_51 lost) nor
keyframes.ref_ratio (0.7) changes it. A full adjustment of the run's own observations started at the ground
truth drifts the same way (07: +16 % through the first turn; with ORB tracks too), while synthetic
observations (the same landmarks, ground-truth projections + 0.3-0.6 px noise) do not drift at all: the
tracks carry a systematic, focal-length-like inconsistency. ``--focal-scale 0.98`` (the unchanged VO with fx,
fy 2 % smaller): 07_160 0.552 -> 0.318 %, 06_0-50 0.127 -> 0.124 %, turn_51 0.182 -> 0.103 %; 0.97: 0.229 /
0.113 / 0.214 %. But a smaller focal length also scales the rotations (refined in the adjustment, fx -3.7 %: the
second turn 91.0 deg against 88.0 true); a radial correction x <- x (1 + k r^2) does not (the run's tracks
adjusted from the ground truth with k = -0.02: cost lower than at k = 0, the turns 95.5 / 87.2 deg against
96.0 / 87.6). With it refined in the local adjustment (bundle.refine_radial, the default): 07_160 0.128 %
(turn step ratios 0.99-1.04 / 0.99-1.06), 06_0-50 0.033 %, turn_51 0.086 %, k -0.008 to -0.011 on all three.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path[:0] = [str(Path(__file__).resolve().parents[1] / d) for d in ("suites", ".")]
import numpy as np  # noqa: E402
import vo_kitti as vk  # noqa: E402  (pins the threads)

from mapfuse.core import transforms as tf
from mapfuse.eval import ate  # noqa: E402
from mapfuse.io import read_trajectory  # noqa: E402
from mapfuse.vo.images import iter_images, load_calibration  # noqa: E402
from mapfuse.vo.pipeline import run_mono_frames  # noqa: E402

TURN_DEG_PER_FRAME = 1.0


def profile(name: str, cfg, span: int, focal_scale: float = 1.0):
    folder, images, poses = vk.SEQUENCES[name]
    d = vk.DATA / folder
    calib = load_calibration(d / "calib.txt")
    if focal_scale != 1.0:  # a diagnostic: how much the scale drift owes to the focal length the VO assumes
        calib.left.K[0, 0] *= focal_scale
        calib.left.K[1, 1] *= focal_scale
    gt = read_trajectory(d / poses, "kitti")
    frames = list(iter_images(d / images))
    res = run_mono_frames(frames, calib, cfg)
    est = res.trajectory
    if len(est) != len(gt):
        return None, f"posed {len(est)} of {len(gt)}"
    r = ate(gt, est, align="sim3", assoc="index")
    g, e = r.reference_xyz, r.estimate_xyz
    rot = np.array([0.0] + [tf.rotation_error_deg(gt.poses[i, :3, :3], gt.poses[i + 1, :3, :3])
                            for i in range(len(gt) - 1)])
    h = span // 2
    ratio = np.full(len(g), np.nan)
    for i in range(len(g)):
        a, b = max(0, i - h), min(len(g) - 1, i + h)
        lg = np.linalg.norm(np.diff(g[a:b + 1], axis=0), axis=1).sum()
        le = np.linalg.norm(np.diff(e[a:b + 1], axis=0), axis=1).sum()
        ratio[i] = le / lg if lg > 1e-6 else np.nan
    m = res.metrics()["per_frame"]
    return dict(rot=rot, ratio=ratio, kf=np.array(m["keyframe"]), matches=np.array(m["map_matches"]),
                ate=100 * r.rmse_m / gt.path_length(), fps=res.metrics()["fps"],
                heading=tf.rotation_error_deg(est.poses[0, :3, :3].T @ est.poses[-1, :3, :3],
                                              gt.poses[0, :3, :3].T @ gt.poses[-1, :3, :3]),
                focal=res.intrinsics), None


def segments(mask):
    out, start = [], None
    for i, v in enumerate(np.append(mask, False)):
        if v and start is None:
            start = i
        if not v and start is not None:
            out.append((start, i))
            start = None
    return [(a, b) for a, b in out if b - a >= 3]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--only", nargs="*", default=list(vk.SEQUENCES))
    ap.add_argument("--set", nargs="*", default=[])
    ap.add_argument("--span", type=int, default=5)
    ap.add_argument("--focal-scale", type=float, default=1.0,
                    help="run the VO with fx, fy scaled by this (a diagnostic of the focal length's part)")
    ap.add_argument("--every", type=int, default=0, help="print every n-th frame (0: summary only)")
    args = ap.parse_args()
    cfg = vk.make_config(args.set)
    for name in args.only:
        p, err = profile(name, cfg, args.span, args.focal_scale)
        if err:
            print(name, err)
            continue
        if args.every:
            for i in range(0, len(p["rot"]), args.every):
                print(f"{name} {i:4d} rot {p['rot'][i]:5.2f} ratio {p['ratio'][i]:.3f} kf {int(p['kf'][i])} "
                      f"pnp {p['matches'][i]}")
        turn = p["rot"] > TURN_DEG_PER_FRAME
        segs = " ".join(f"[{a}-{b - 1}: {np.nanmin(p['ratio'][a:b]):.3f}-{np.nanmax(p['ratio'][a:b]):.3f} "
                        f"med {np.nanmedian(p['ratio'][a:b]):.3f}]" for a, b in segments(turn))
        print(f"{name}: ATE {p['ate']:.3f} % of path, final heading error {p['heading']:.2f} deg, "
              f"ratio min-max {np.nanmin(p['ratio']):.3f}-"
              f"{np.nanmax(p['ratio']):.3f}, straight median {np.nanmedian(p['ratio'][~turn]):.3f}, turns {segs}, "
              f"keyframes {int(p['kf'].sum())}, fps {p['fps']:.1f}", flush=True)
        if p["focal"]:
            print(f"  refined intrinsics: {p['focal']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
