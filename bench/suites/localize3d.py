"""3D localisation on a prior map: time per scan and pose error (`mapfuse localize` on scan sequences).

The prior map is what `mapfuse map` makes (mapper3d.map_scans + map_cloud_3d, odometry only) from scans
cut along a circle (radius --radius) through the real outdoor LiDAR pair fused in one frame (no real 3D
LiDAR sequence with ground truth ships with the data; see bench/suites/mapping3d.py). The localised scans are
cut along a second circle --offset m further out, with their own random point subsets; the cut poses
are the ground truth. The first pose is found by global registration (no initial pose), every later
scan by tracking against the fixed map.

    PYTHONPATH=src /work/venv/bin/python bench/suites/localize3d.py            # 30 map scans, 60 tracked, 30k points
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.cloud import PointCloud
from mapfuse.mapping.config import MapConfig
from mapfuse.mapping.metrics import time_stats
from mapfuse.mapping.scan3d.localize import localize_scans
from mapfuse.mapping.scan3d.mapper import map_cloud_3d, map_scans
from mapfuse.synthetic.scan_cuts import cut_scans, loop_path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # bench/: mapping3d's scan environment
from mapping3d import environment  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--map-scans", type=int, default=30)
    ap.add_argument("--scans", type=int, default=60)
    ap.add_argument("--points", type=int, default=30000)
    ap.add_argument("--range", type=float, default=30.0)
    ap.add_argument("--radius", type=float, default=8.0)
    ap.add_argument("--offset", type=float, default=0.5, help="m, the tracked path outside the mapping path")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "results" / "localize3d_results.json"))
    args = ap.parse_args()
    load = os.getloadavg()
    env = environment()
    map_path = loop_path(args.map_scans, args.radius)
    cfg = MapConfig()
    cfg.loops3d.enabled = False
    cfg.odometry3d.num_threads = args.threads
    t0 = time.perf_counter()
    mapped = map_scans(((PointCloud(s), None) for s in cut_scans(env, map_path, args.range, args.points, seed=1)),
                       np.arange(float(args.map_scans)), cfg)
    prior = map_cloud_3d(mapped, mapped.odometry.voxel_size)
    t_map = time.perf_counter() - t0
    path = loop_path(args.scans, args.radius + args.offset)
    scans = cut_scans(env, path, args.range, args.points, seed=2)
    t0 = time.perf_counter()
    res = localize_scans(((PointCloud(s), None) for s in scans), prior.points, cfg.odometry3d)
    t_loc = time.perf_counter() - t0
    truth = np.array([tf.invert(map_path[0]) @ T for T in path])
    err_t, err_r = [], []
    for T_est, T_ref in zip(res.poses, truth):
        E = tf.invert(T_ref) @ T_est
        err_t.append(float(np.linalg.norm(E[:3, 3])))
        err_r.append(float(np.degrees(np.linalg.norm(tf.so3_log(E[:3, :3])))))
    result = {
        "map_scans": args.map_scans, "scans": args.scans, "points_per_scan": int(np.median([len(s) for s in scans])),
        "prior_map_points": len(prior), "map_build_s": t_map, "localize_s": t_loc,
        "first_pose_s": float(res.times_s[0]), "tracking_per_scan": time_stats(res.times_s[1:]),
        "localised": int(res.localised.sum()), "events": res.events,
        "error_m": {"rmse": float(np.sqrt(np.mean(np.square(err_t)))), "max": max(err_t)},
        "error_deg": {"rmse": float(np.sqrt(np.mean(np.square(err_r)))), "max": max(err_r)},
        "first_pose_error": {"m": err_t[0], "deg": err_r[0]}, "worst_scan": int(np.argmax(err_t)),
        "threads": args.threads, "load_average_before": load, "load_average_after": os.getloadavg(),
    }
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    t = result["tracking_per_scan"]
    print(f"{args.scans} scans of ~{result['points_per_scan']} points in a map of {len(prior)} points "
          f"(load {load[0]:.1f} -> {os.getloadavg()[0]:.1f}): first pose {result['first_pose_s']:.2f} s, tracking "
          f"{t['median_ms']:.1f} ms median / {t['p95_ms']:.1f} p95; {result['localised']} localised; error "
          f"{result['error_m']['rmse'] * 1e3:.2f} mm RMSE (max {result['error_m']['max'] * 1e3:.2f}), "
          f"{result['error_deg']['rmse']:.3f} deg RMSE (max {result['error_deg']['max']:.3f})")


if __name__ == "__main__":
    main()
