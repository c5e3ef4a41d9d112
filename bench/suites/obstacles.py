"""Obstacle level maps: time per keyframe on real 752x480 EuRoC pairs, and update time vs map size on
a long path through the real keyframes repeated, next to a plain 3D voxel grid and OctoMap.

    PYTHONPATH=src python bench/suites/obstacles.py [--pairs 10] [--repeats 3] [--path 2000] [--octomap 600]
        [--json bench/results/obstacles.json]

Thread count: 2 (OpenCV, small_gicp, BLAS). The machine's load average is recorded with the numbers:
on a shared machine they are upper bounds.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import platform
import sys
import time
from pathlib import Path

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "2")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from mapfuse.core import transforms as tf
from mapfuse.eval import interpolate_poses  # noqa: E402
from mapfuse.io import read_trajectory  # noqa: E402
from mapfuse.maps import ObstacleConfig, ObstacleMap  # noqa: E402
from mapfuse.maps.voxels import VoxelOccupancy  # noqa: E402
from mapfuse.sensors import read_calibration  # noqa: E402
from mapfuse.sensors.calibration import read_euroc_camera  # noqa: E402

DATA = Path(__file__).resolve().parents[3] / "shared" / "data"
EUROC = DATA / "euroc_V1_01_micro"
CFG = dict(stripe=(-0.5, 0.5), min_depth=0.5, max_depth=6.0, threads=2)


def euroc_keyframes(n: int):
    calib = read_calibration(EUROC / "mav0/cam0/sensor.yaml", EUROC / "mav0/cam1/sensor.yaml")
    _, T_B0 = read_euroc_camera(EUROC / "mav0/cam0/sensor.yaml")
    files = sorted(glob.glob(str(EUROC / "mav0/cam0/data/*.png")))
    files = files[:: max(1, len(files) // n)][:n]
    stamps = np.array([int(Path(p).stem) for p in files]) * 1e-9
    body, _ = interpolate_poses(read_trajectory(EUROC / "V101_gt_evo.txt"), stamps)
    pairs = [(cv2.imread(f, 0), cv2.imread(f.replace("cam0", "cam1"), 0)) for f in files]
    return calib, pairs, body @ T_B0


def per_keyframe(calib, pairs, poses, repeats: int) -> dict:
    """The whole chain per keyframe (rectify + SGBM + cloud + filter + clusters + hulls + levels)."""
    stages: dict[str, list[float]] = {}
    for _ in range(repeats):
        omap = ObstacleMap(ObstacleConfig(**CFG))
        for (L, R), T in zip(pairs, poses):
            out = omap.add_stereo_keyframe(L, R, calib, T)
            for k, v in out.timings_ms.items():
                stages.setdefault(k, []).append(v)
    return {k: {"median": float(np.median(v)), "min": float(np.min(v)), "p90": float(np.percentile(v, 90))}
            for k, v in stages.items()}


def growth(calib, pairs, poses, n_path: int, n_octomap: int, bins: int = 8) -> dict:
    """Keyframe k is real keyframe k mod n moved 1.5 m further along x per step: the map grows one
    way while each update sees the same amount of real data."""
    prep = ObstacleMap(ObstacleConfig(**CFG))
    hulls, clouds = [], []
    for (L, R), T in zip(pairs, poses):
        cloud = prep.stereo_cloud(L, R, calib)
        filtered, labels, _ = prep.clusters_of(cloud)
        from mapfuse.maps.hulls import cluster_hulls

        hulls.append(cluster_hulls(filtered.points, labels))
        clouds.append(filtered.points)
    step = 1.5
    cfg = ObstacleConfig(**CFG, tile_size=100, resolution=20.0)  # 5 m tiles: thousands over the path
    omap = ObstacleMap(cfg)
    vox = VoxelOccupancy(cfg.voxel_size)
    try:
        import octomap

        octree, octree_rays = octomap.OcTree(cfg.voxel_size), octomap.OcTree(cfg.voxel_size)
        octomap_error = None
    except ImportError as exc:  # reported, not hidden
        octree = octree_rays = None
        octomap_error = f"octomap-python not importable: {exc}"
    rec = {"levels": [], "voxels": [], "octomap_nodes": [], "octomap_rays": [], "tiles": [], "levels_cpu": [],
           "voxels_cpu": []}
    for k in range(n_path):
        i = k % len(pairs)
        T = tf.translation_matrix([step * k, 0, 0]) @ poses[i]
        # CPU time beside wall time: both updates run on one thread, and CPU time does not count the
        # waits that other processes on a shared machine impose
        t0, c0 = time.perf_counter(), time.process_time()
        omap.add_hulls(hulls[i], T)
        rec["levels"].append(time.perf_counter() - t0)
        rec["levels_cpu"].append(time.process_time() - c0)
        rec["tiles"].append(omap.levels.tile_count())
        world = tf.apply(T, clouds[i])
        t0, c0 = time.perf_counter(), time.process_time()
        vox.update(world)
        rec["voxels"].append(time.perf_counter() - t0)
        rec["voxels_cpu"].append(time.process_time() - c0)
        if octree is not None and k < n_octomap:
            t0 = time.perf_counter()
            octree.updateNodes(world, True)
            rec["octomap_nodes"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            octree_rays.insertPointCloud(world, T[:3, 3].copy(), maxrange=CFG["max_depth"])
            rec["octomap_rays"].append(time.perf_counter() - t0)
    edges = np.linspace(0, n_path, bins + 1).astype(int)
    table = []
    for a, b in zip(edges[:-1], edges[1:]):
        # p25 next to the median: on a shared machine load spikes move medians, not the lower quartile
        row = {"keyframes": [int(a), int(b)], "tiles_at_end": rec["tiles"][b - 1],
               "levels_update_ms": 1e3 * float(np.median(rec["levels"][a:b])),
               "levels_update_p25_ms": 1e3 * float(np.percentile(rec["levels"][a:b], 25)),
               "voxel_update_ms": 1e3 * float(np.median(rec["voxels"][a:b])),
               "voxel_update_p25_ms": 1e3 * float(np.percentile(rec["voxels"][a:b], 25)),
               "levels_update_cpu_ms": 1e3 * float(np.median(rec["levels_cpu"][a:b])),
               "voxel_update_cpu_ms": 1e3 * float(np.median(rec["voxels_cpu"][a:b]))}
        # the voxel update costs the same at any map size: their ratio cancels the machine's drift
        row["levels_over_voxel_cpu"] = row["levels_update_cpu_ms"] / row["voxel_update_cpu_ms"]
        for name in ("octomap_nodes", "octomap_rays"):
            seg = rec[name][a:min(b, len(rec[name]))]
            row[f"{name}_update_ms"] = 1e3 * float(np.median(seg)) if len(seg) else None
        table.append(row)
    memory = {"level_map_bytes": omap.levels.memory_bytes(), "level_tiles": omap.levels.tile_count(),
              "levels": len(omap.level_numbers()), "voxel_grid_bytes": vox.memory_bytes(), "voxels": vox.voxels()}
    if octree is not None:
        memory.update({"octomap_nodes_bytes_after": int(octree.memoryUsage()), "octomap_rays_bytes_after":
                       int(octree_rays.memoryUsage()), "octomap_keyframes": min(n_octomap, n_path)})
    return {"path_keyframes": n_path, "step_m": step, "tile_size_px": cfg.tile_size, "resolution": cfg.resolution,
            "bins": table, "memory": memory, "octomap_error": octomap_error,
            "points_per_update_median": int(np.median([len(c) for c in clouds]))}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--path", type=int, default=2000)
    ap.add_argument("--octomap", type=int, default=600, help="keyframes OctoMap integrates (it is the slow one)")
    ap.add_argument("--json", default=str(Path(__file__).resolve().parents[1] / "results" / "obstacles.json"))
    args = ap.parse_args()
    cv2.setNumThreads(2)
    calib, pairs, poses = euroc_keyframes(args.pairs)
    load_before = os.getloadavg()
    result = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_before": load_before},
              "per_keyframe_752x480": per_keyframe(calib, pairs, poses, args.repeats),
              "growth": growth(calib, pairs, poses, args.path, args.octomap) if args.path else None}
    result["machine"]["load_after"] = os.getloadavg()
    Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    pk = result["per_keyframe_752x480"]
    print(f"load {load_before[0]:.1f} -> {result['machine']['load_after'][0]:.1f}")
    for k, v in pk.items():
        print(f"  {k:16s} median {v['median']:7.1f} ms  min {v['min']:7.1f}  p90 {v['p90']:7.1f}")
    if not result["growth"]:
        return 0
    print("keyframes      tiles  levels ms (p25, cpu)    voxels ms (p25, cpu)  cpu ratio  octomap nodes ms  rays ms")
    for r in result["growth"]["bins"]:
        fmt = lambda v: f"{v:9.2f}" if v is not None else "        -"  # noqa: E731
        print(f"{r['keyframes'][0]:5d}-{r['keyframes'][1]:<5d} {r['tiles_at_end']:6d} {r['levels_update_ms']:7.2f} "
              f"({r['levels_update_p25_ms']:5.2f}, {r['levels_update_cpu_ms']:5.2f})  {r['voxel_update_ms']:7.2f} "
              f"({r['voxel_update_p25_ms']:5.2f}, {r['voxel_update_cpu_ms']:5.2f})  {r['levels_over_voxel_cpu']:6.2f}  "
              f"{fmt(r['octomap_nodes_update_ms'])}        {fmt(r['octomap_rays_update_ms'])}")
    print(json.dumps(result["growth"]["memory"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
