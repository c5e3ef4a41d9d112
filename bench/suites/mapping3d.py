"""3D odometry speed and accuracy: mapfuse vs KISS-ICP on the same scans, in the same run.

No real 3D LiDAR sequence with ground truth ships in ../shared/data, so the scans are cut along a
closed circular path through real geometry: the outdoor LiDAR pair (lidar_pair_koide_gicp, both
sweeps fused in the target frame with the reference pose). Each scan holds up to --points real
points within --range of the virtual sensor (its own random subset); the cut poses are the ground
truth. Both odometries get the same scans (no deskewing: the cuts are instantaneous) and the same
voxel (max range / 100, KISS-ICP's rule), at 2 threads. Wall time per scan (median, p95) and the
process's CPU time per scan (median, all threads: less inflated by a busy machine than wall time).

    PYTHONPATH=src /work/venv/bin/python bench/suites/mapping3d.py            # 60 scans, 30k points
    PYTHONPATH=src /work/venv/bin/python bench/suites/mapping3d.py --scans 120 --method gicp
    PYTHONPATH=src /work/venv/bin/python bench/suites/mapping3d.py --real   # every real keyframe sequence (mapping3d_real.py)
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.trajectory import Trajectory
from mapfuse.eval import ate
from mapfuse.eval.metrics import rpe
from mapfuse.io import read_cloud
from mapfuse.mapping.scan3d.config import Odometry3DConfig
from mapfuse.mapping.scan3d.odometry import Odometry3D
from mapfuse.synthetic.scan_cuts import cut_scans, loop_path

DATA = Path(os.environ.get("MAPFUSE_DATA", Path(__file__).resolve().parents[3] / "shared" / "data"))


def environment() -> np.ndarray:
    d = DATA / "lidar_pair_koide_gicp/small_gicp"
    src, tgt = read_cloud(d / "source.ply").points, read_cloud(d / "target.ply").points
    return np.vstack([tgt, tf.apply(np.loadtxt(d / "T_target_source.txt"), src)])


def errors(poses: np.ndarray, gt: np.ndarray) -> dict:
    stamps = np.arange(len(gt), dtype=float)
    ref = Trajectory(stamps, np.array([tf.invert(gt[0]) @ T for T in gt]))
    est = Trajectory(stamps, poses)
    a = ate(ref, est, align="se3")
    r = rpe(ref, est, 1, "frames")
    return {"ate_rmse_m": a.rmse_m, "ate_max_m": a.translation["max_m"], "rpe_rmse_m": r["translation"]["rmse_m"],
            "rpe_rmse_deg": r["rotation"]["rmse_deg"],
            "final_drift_m": float(np.linalg.norm((tf.invert(ref.poses[-1]) @ poses[-1])[:3, 3]))}


def run_mapfuse(scans, max_range: float, method: str, threads: int, overrides: dict | None = None):
    odo = Odometry3D(Odometry3DConfig(method=method, max_range=max_range, num_threads=threads, **(overrides or {})))
    times, cpu, first = [], [], {}
    for s in scans:
        t0, c0 = time.perf_counter(), time.process_time()
        odo.add(s)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        first = first or dict(odo.stage_s)
    r = odo.result()
    # ms per scan as the median: without the first scan (it loads the compiled kernels and starts the map)
    stages = {k: round((v - first[k]) * 1e3 / (len(scans) - 1), 2) for k, v in r.stage_s.items()}
    return r.poses, np.array(times), {"cpu_median_ms": float(np.median(cpu[1:]) * 1e3),
                                      "max_map_points": r.max_map_points, "events": r.events,
                                      "keyframes": int(len(r.keyframes)), "stage_ms_per_scan": stages}


def run_kiss(scans, max_range: float, threads: int):
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    cfg = KISSConfig()
    cfg.data.max_range, cfg.data.deskew = max_range, False
    cfg.mapping.voxel_size = max_range / 100.0
    cfg.registration.max_num_threads = threads
    kiss = KissICP(cfg)
    poses, times, cpu, peak = [], [], [], 0
    for s in scans:
        t0, c0 = time.perf_counter(), time.process_time()
        kiss.register_frame(s, np.zeros(len(s)))
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        poses.append(kiss.last_pose.copy())
        peak = max(peak, len(kiss.local_map.point_cloud()))
    return np.array(poses), np.array(times), {"cpu_median_ms": float(np.median(cpu[1:]) * 1e3), "max_map_points": peak}


def main() -> None:
    import sys

    if "--real" in sys.argv:  # the real keyframe sequences of ../shared/data (bench/suites/mapping3d_real.py)
        sys.argv.remove("--real")
        from mapping3d_real import main as real_main

        return real_main()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scans", type=int, default=60)
    ap.add_argument("--points", type=int, default=30000)
    ap.add_argument("--range", type=float, default=30.0)
    ap.add_argument("--radius", type=float, default=8.0, help="m, the circular path's radius")
    ap.add_argument("--method", default="fgicp")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="Odometry3DConfig overrides")
    ap.add_argument("--skip-kiss", action="store_true")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "results" / "mapping3d_results.json"))
    args = ap.parse_args()
    gt = loop_path(args.scans, args.radius)
    scans = cut_scans(environment(), gt, args.range, args.points, seed=0)
    load = os.getloadavg()
    rows = {}
    overrides = {k: json.loads(v) if v[:1] in "0123456789-[{tfn" else v for k, v in (kv.split("=", 1) for kv in args.set)}
    runs = [("mapfuse", lambda: run_mapfuse(scans, args.range, args.method, args.threads, overrides))]
    if not args.skip_kiss:
        runs.append(("kiss_icp", lambda: run_kiss(scans, args.range, args.threads)))
    for name, fn in runs:
        poses, times, info = fn()
        ms = times[1:] * 1e3  # the first scan only initialises the map
        rows[name] = {"median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)),
                      "mean_ms": float(ms.mean()), **errors(poses, gt), **info}
    result = {"scans": args.scans, "points_per_scan": int(np.median([len(s) for s in scans])),
              "max_range_m": args.range, "path_radius_m": args.radius, "method": args.method,
              "threads": args.threads, "overrides": overrides, "load_average_before": load, "load_average_after": os.getloadavg(),
              "results": rows}
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"{args.scans} scans of ~{result['points_per_scan']} points, load {load[0]:.1f} -> {os.getloadavg()[0]:.1f}")
    print(f"{'':10s} {'median ms':>10s} {'p95 ms':>8s} {'CPU ms':>8s} {'ATE m':>8s} {'RPE m':>8s} {'RPE deg':>8s} "
          f"{'map pts':>8s}")
    for name, r in rows.items():
        print(f"{name:10s} {r['median_ms']:10.1f} {r['p95_ms']:8.1f} {r['cpu_median_ms']:8.1f} {r['ate_rmse_m']:8.4f} "
              f"{r['rpe_rmse_m']:8.4f} "
              f"{r['rpe_rmse_deg']:8.3f} {r['max_map_points']:8d}")
        if "stage_ms_per_scan" in r:
            print(f"{'':10s} ms per scan by stage: {r['stage_ms_per_scan']}; events {r['events']}")


if __name__ == "__main__":
    main()
