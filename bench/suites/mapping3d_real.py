"""3D mapping on the real LiDAR keyframe sequences in ../shared/data against KISS-ICP, in the same run.

Every folder under ../shared/data holding Scans/ with optimized_poses.txt (KITTI 3x4 T_map_body, the
SLAM reference after loop closure) and times.txt beside it is one sequence (lidar3d_fastlio_keyframes:
hku2, hkumb). mapfuse runs `mapfuse map`'s defaults (MapConfig(): odometry, loops, pose graph), KISS-ICP
its defaults (voxel = max_range / 100 = 1 m, no deskewing: the keyframes are deskewed and carry no
per-point time) and each voxel of --kiss-voxels; both at 2 threads. Reported per sequence: ATE (SE(3)
aligned, RMSE and max), RPE over one keyframe, wall time per scan, loops accepted right / wrong (a loop
is wrong when its relative pose is more than LOOP_WRONG_M or LOOP_WRONG_DEG from the reference's:
the reference is only good to ~0.2 m / 0.5 deg across its own loops, README 3<->262).

    PYTHONPATH=src:/tmp/kiss_site nice -n 10 /work/main/.venv/bin/python bench/suites/mapping3d_real.py
    (or bench/suites/mapping3d.py --real ...; kiss-icp 1.3.0 was installed with
     pip install --no-deps --target /tmp/kiss_site kiss-icp pydantic-settings python-dotenv natsort)
    ... bench/suites/mapping3d_real.py --only hku2 --skip-kiss --set odometry3d.coarse_factor=4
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
from mapfuse.mapping.config import MapConfig, from_dict

DATA = Path(os.environ.get("MAPFUSE_DATA", Path(__file__).resolve().parents[3] / "shared" / "data"))
LOOP_WRONG_M, LOOP_WRONG_DEG = 1.0, 5.0


def sequences(data: Path = DATA) -> list[Path]:
    return sorted(p.parent for p in data.glob("*/*/Scans")
                  if (p.parent / "optimized_poses.txt").exists() and (p.parent / "times.txt").exists())


def load(seq: Path):
    paths = sorted((seq / "Scans").glob("*.pcd"))
    ref = np.loadtxt(seq / "optimized_poses.txt").reshape(-1, 3, 4)
    ref = np.concatenate([ref, np.tile([[[0.0, 0.0, 0.0, 1.0]]], (len(ref), 1, 1))], axis=1)
    stamps = np.loadtxt(seq / "times.txt")
    clouds = [read_cloud(p) for p in paths]
    assert len(clouds) == len(ref) == len(stamps), seq
    return clouds, stamps, ref


def errors(poses: np.ndarray, ref: np.ndarray, stamps: np.ndarray) -> dict:
    r = Trajectory(stamps, ref)
    e = Trajectory(stamps, np.asarray(poses))
    a = ate(r, e, align="se3")
    q = rpe(r, e, 1, "frames")
    return {"ate_rmse_m": round(a.rmse_m, 4), "ate_max_m": round(a.translation["max_m"], 4),
            "rpe_rmse_m": round(q["translation"]["rmse_m"], 4), "rpe_rmse_deg": round(q["rotation"]["rmse_deg"], 3)}


def loop_truth(loops, ref: np.ndarray) -> dict:
    right, wrong, start_end, worst = 0, [], False, 0.0
    n = len(ref)
    for c in loops:
        if not c.accepted:
            continue
        E = tf.invert(tf.invert(ref[c.candidate]) @ ref[c.query]) @ np.array(c.relative_pose)
        dt, dr = float(np.linalg.norm(E[:3, 3])), float(np.degrees(np.linalg.norm(tf.so3_log(E[:3, :3]))))
        if dt > LOOP_WRONG_M or dr > LOOP_WRONG_DEG:
            wrong.append([c.candidate, c.query, round(dt, 3), round(dr, 2)])
        else:
            right += 1
            worst = max(worst, dt)
            start_end |= min(c.query, c.candidate) < 0.1 * n and max(c.query, c.candidate) > 0.9 * n
    return {"loops_right": right, "loops_wrong": len(wrong), "wrong": wrong, "start_end_loop": start_end,
            "right_max_error_m": round(worst, 3)}


def run_mapfuse(clouds, stamps, ref, overrides: dict) -> dict:
    from mapfuse.mapping.scan3d.mapper import map_scans

    cfg = from_dict(MapConfig, overrides) if overrides else MapConfig()
    t0 = time.perf_counter()
    res = map_scans(((c, None) for c in clouds), stamps, cfg)
    wall = time.perf_counter() - t0
    ms = res.odometry.times_s[1:] * 1e3
    return {"odometry": errors(res.odometry_poses, ref, stamps), **errors(res.poses, ref, stamps),
            **loop_truth(res.loops, ref), "loops_candidates": len(res.loops),
            "median_ms": round(float(np.median(ms)), 1), "p95_ms": round(float(np.percentile(ms, 95)), 1),
            "total_s": round(wall, 1), "timings_s": {k: round(v, 2) for k, v in res.timings_s.items()},
            "events": res.odometry.events, "lost_spans": res.odometry.lost_spans,
            "keyframes": int(len(res.odometry.keyframes)), "voxel_m": round(res.odometry.voxel_size, 3)}


def run_kiss(clouds, stamps, ref, voxel: float | None, threads: int) -> dict:
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    cfg = KISSConfig()
    cfg.data.deskew = False
    if voxel is not None:
        cfg.mapping.voxel_size = voxel
    else:
        cfg.mapping.voxel_size = cfg.data.max_range / 100.0  # KISS-ICP's own default
    cfg.registration.max_num_threads = threads
    kiss = KissICP(cfg)
    poses, times = [], []
    for c in clouds:
        t0 = time.perf_counter()
        kiss.register_frame(np.asarray(c.points, np.float64), np.zeros(len(c.points)))
        times.append(time.perf_counter() - t0)
        poses.append(kiss.last_pose.copy())
    ms = np.array(times[1:]) * 1e3
    return {"voxel_m": cfg.mapping.voxel_size, **errors(np.array(poses), ref, stamps),
            "median_ms": round(float(np.median(ms)), 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="*", default=None, help="sequence names (folder names)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--kiss-voxels", default="0.5", help="voxels tried beside KISS-ICP's default (0.5 m was the best of "
                    "0.25 / 0.5 / 1 on both sequences; 0.25 m: 4.2 and 9.5 m ATE at ~0.6 s a scan)")
    ap.add_argument("--skip-kiss", action="store_true")
    ap.add_argument("--set", nargs="*", default=[], metavar="SECTION.KEY=VALUE", help="MapConfig overrides")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "results" / "mapping3d.json"))
    args = ap.parse_args()
    overrides: dict = {}
    for kv in args.set:
        key, v = kv.split("=", 1)
        sec, name = key.split(".", 1)
        overrides.setdefault(sec, {})[name] = json.loads(v) if v[:1] in "0123456789-[{tfn" else v
    rows = {}
    for seq in sequences():
        if args.only and seq.name not in args.only:
            continue
        clouds, stamps, ref = load(seq)
        path = float(np.sum(np.linalg.norm(np.diff(ref[:, :3, 3], axis=0), axis=1)))
        row = {"scans": len(clouds), "path_m": round(path, 1),
               "points_median": int(np.median([len(c.points) for c in clouds])),
               "mapfuse": run_mapfuse(clouds, stamps, ref, overrides)}
        if not args.skip_kiss:
            row["kiss_icp"] = {"default": run_kiss(clouds, stamps, ref, None, args.threads)}
            for v in (float(x) for x in args.kiss_voxels.split(",") if x):
                row["kiss_icp"][f"voxel_{v:g}"] = run_kiss(clouds, stamps, ref, v, args.threads)
        rows[f"{seq.parent.name}/{seq.name}"] = row
        m = row["mapfuse"]
        print(f"{seq.name}: {len(clouds)} scans, path {path:.1f} m: mapfuse ATE {m['ate_rmse_m']:.3f} m "
              f"(max {m['ate_max_m']:.2f}; odometry {m['odometry']['ate_rmse_m']:.3f}), RPE {m['rpe_rmse_m']:.3f} m "
              f"{m['rpe_rmse_deg']:.2f} deg, {m['median_ms']:.1f} ms/scan, loops {m['loops_right']} right / "
              f"{m['loops_wrong']} wrong, start-end {m['start_end_loop']}; events {m['events']}", flush=True)
        for name, k in row.get("kiss_icp", {}).items():
            print(f"   kiss-icp {name} (voxel {k['voxel_m']:g}): ATE {k['ate_rmse_m']:.3f} m (max {k['ate_max_m']:.2f}) "
                  f"RPE {k['rpe_rmse_m']:.3f} m {k['rpe_rmse_deg']:.2f} deg, {k['median_ms']:.1f} ms/scan", flush=True)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    old = json.loads(out.read_text()) if out.exists() and args.only else {}
    old.setdefault("sequences", {}).update(rows)
    old.update({"overrides": overrides, "threads": args.threads, "loop_wrong_m": LOOP_WRONG_M,
                "loop_wrong_deg": LOOP_WRONG_DEG})
    out.write_text(json.dumps(old, indent=1) + "\n")


if __name__ == "__main__":
    main()
