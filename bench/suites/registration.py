"""Benchmarks against the peers users would pick instead (Open3D, small_gicp, KISS-Matcher, evo).

    python bench/suites/registration.py --json bench/results/results.json [--cases fine,global,eval,georef] [--repeats 5] [--poses 20]

Installs nothing: peers come from `pip install ".[bench]"`; a missing peer is reported as missing.
Every time is a median of interleaved repeats after a warm-up, with all libraries pinned to the same
thread count, and reported next to its accuracy against the ground truth.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # bench/: harness, peers, suites
from harness import THREADS, interleaved, peak_memory_of, pin_threads  # noqa: E402

pin_threads()

import numpy as np  # noqa: E402
import peers  # noqa: E402

from mapfuse.core import transforms as tf
from mapfuse.io import read_cloud, read_trajectory  # noqa: E402

DATA = Path(__file__).resolve().parents[3] / "shared" / "data"


def draw_scaled_pose(rng: np.random.Generator, extent: float) -> tuple[np.ndarray, float]:
    """One draw of the global case: a random rigid pose (any rotation, translation within ``extent``), then a
    scale in [0.05, 20], log-uniform. The scripts that reuse the case's poses draw with this, in this order."""
    from mapfuse.synthetic.simulate import random_similarity

    P = random_similarity(rng, np.pi, extent, (1.0, 1.0))
    return P, float(np.exp(rng.uniform(np.log(0.05), np.log(20.0))))


def bunny_pose(name):
    from mapfuse.io.datasets import read_bunny_conf

    return read_bunny_conf(DATA / "stanford_bunny_scans/data/bun.conf")[name]


def pairs():
    d = DATA / "lidar_pair_koide_gicp/small_gicp"
    b = DATA / "stanford_bunny_scans/data"
    T0 = tf.invert(bunny_pose("bun000.ply"))
    side = ["bun000.ply", "bun045.ply", "bun090.ply", "bun180.ply", "bun270.ply", "bun315.ply"]
    union = np.vstack([tf.apply(T0 @ bunny_pose(n), read_cloud(b / n).points) for n in side])
    return {
        "lidar": (read_cloud(d / "source.ply").points, read_cloud(d / "target.ply").points,
                  np.loadtxt(d / "T_target_source.txt"), 0.25, 1.0),
        "bunny bun045->bun000": (read_cloud(b / "bun045.ply").points, read_cloud(b / "bun000.ply").points,
                                 T0 @ bunny_pose("bun045.ply"), 0.002, 0.01),
        "bunny top2->bun000": (read_cloud(b / "top2.ply").points, read_cloud(b / "bun000.ply").points,
                               T0 @ bunny_pose("top2.ply"), 0.002, 0.01),
        "bunny top3->bun000": (read_cloud(b / "top3.ply").points, read_cloud(b / "bun000.ply").points,
                               T0 @ bunny_pose("top3.ply"), 0.002, 0.01),
        "bunny top2->side scans": (read_cloud(b / "top2.ply").points, union, T0 @ bunny_pose("top2.ply"), 0.002, 0.01),
    }


# sensor positions (source, target) in each cloud's own frame: the LiDAR at its origin, the bunny's
# scanner on +z; the fused side scans have no single viewpoint
SCANNER = (0.0, 0.0, 1.0)
VIEWPOINTS = {"lidar": ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), "bunny bun045->bun000": (SCANNER, SCANNER),
              "bunny top2->bun000": (SCANNER, SCANNER), "bunny top3->bun000": (SCANNER, SCANNER)}


def errors(T, T_gt):
    e = tf.transform_errors(T, T_gt)
    return {"err_r_deg": e["rotation_error_deg"], "err_t": e["translation_error"], "scale_error": e["scale_error"]}


# ---------------------------------------------------------------- case 1: fine registration
def case_fine(repeats: int) -> list[dict]:
    from mapfuse.registration import register

    rows = []
    for name, (src, tgt, T_gt, voxel, max_dist) in pairs().items():
        if name == "bunny top2->side scans":
            continue
        perturb = tf.make_transform(tf.so3_exp(np.radians(5.0) * np.array([0.6, 0.8, 0.0])), [3 * voxel, -2 * voxel, 2 * voxel])
        init = perturb @ T_gt
        cands = {}
        for m in ("p2p", "p2plane", "plane2plane", "gicp", "fgicp"):
            cands[f"mapfuse {m}"] = (lambda m=m: register(src, tgt, m, init=init, voxel_size=voxel,
                                                          max_correspondence_distance=max_dist).T_target_source)
        for kind in ("ICP", "PLANE_ICP", "GICP", "VGICP"):
            fn = peers.small_gicp_align(kind, voxel, max_dist, THREADS)
            cands[f"small_gicp {kind}"] = (lambda fn=fn: fn(src, tgt, init))
        if peers.available("open3d"):
            for kind in ("p2p", "p2plane", "symmetric", "gicp"):
                fn = peers.open3d_icp(kind, voxel, max_dist)
                cands[f"open3d {kind}"] = (lambda fn=fn: fn(src, tgt, init))
        res = interleaved(cands, repeats=repeats)
        for label, rec in res.items():
            row = {"case": "fine", "data": name, "method": label, "time_s": rec["median_s"], "error": rec["error"]}
            if rec["value"] is not None and rec["error"] is None:
                row.update(errors(rec["value"], T_gt))
            rows.append(row)
        if not peers.available("open3d"):
            rows.append({"case": "fine", "data": name, "method": "open3d", "error": "missing (pip install .[bench])"})
        print(f"fine {name}: done", file=sys.stderr)
    return rows


# ---------------------------------------------------------------- case 2: global registration
def case_global(poses: int) -> list[dict]:
    from mapfuse.registration import register_global

    rows = []
    rng = np.random.default_rng(2026)
    for name, (src, tgt, T_gt, voxel, _) in pairs().items():
        extent = float(np.linalg.norm(tgt.max(0) - tgt.min(0)))
        gvoxel = float(np.sqrt(np.mean(np.sum((tgt - tgt.mean(0)) ** 2, axis=1)))) / 30.0
        methods = {"mapfuse (unknown scale)": "scale", "mapfuse (rigid)": "rigid"}
        if name in VIEWPOINTS:
            methods["mapfuse (unknown scale, viewpoints)"] = "scale+viewpoints"
        if peers.available("open3d"):
            methods.update({"open3d FPFH+RANSAC": peers.open3d_global("ransac", gvoxel),
                            "open3d FPFH+FGR": peers.open3d_global("fgr", gvoxel)})
        if peers.available("kiss_matcher"):
            methods["KISS-Matcher"] = peers.kiss_matcher_global(gvoxel)
        stats = {m: {"ok": 0, "times": [], "n": 0, "error": None, "trusted": 0, "trusted_wrong": 0} for m in methods}
        for _ in range(poses):
            P, s = draw_scaled_pose(rng, extent)
            moved_rigid = tf.apply(P, src)
            moved_scaled = moved_rigid * s  # scale about the origin of the moved frame
            S = tf.make_transform(scale=s)
            for m, fn in methods.items():  # interleaved: every method sees the same pose in turn
                scaled = fn in ("scale", "scale+viewpoints")
                trusted = None  # the peers do not say
                t0 = time.perf_counter()
                try:
                    if fn == "scale":
                        g = register_global(moved_scaled, tgt)
                    elif fn == "scale+viewpoints":
                        vs, vt = VIEWPOINTS[name]
                        g = register_global(moved_scaled, tgt, source_viewpoint=tuple(tf.apply(S @ P, np.array([vs]))[0]),
                                            target_viewpoint=vt)
                    elif fn == "rigid":
                        g = register_global(moved_rigid, tgt, with_scale=False)
                    if isinstance(fn, str):
                        T, trusted = g.T_target_source, g.trustworthy
                    else:
                        T = fn(moved_rigid, tgt)
                except Exception as exc:  # counted as a failure, the reason kept
                    stats[m]["error"] = f"{type(exc).__name__}: {exc}"
                    T = np.eye(4)
                dt = time.perf_counter() - t0
                e = tf.transform_errors(T @ (S @ P if scaled else P), T_gt)
                ok = e["rotation_error_deg"] < 5.0 and e["translation_error"] < 0.05 * extent
                stats[m]["ok"] += int(ok)
                if trusted is not None:
                    stats[m]["trusted"] += int(trusted)
                    stats[m]["trusted_wrong"] += int(trusted and not ok)
                stats[m]["n"] += 1
                stats[m]["times"].append(dt)
        for m, st in stats.items():
            rows.append({"case": "global", "data": name, "method": m, "success_rate": st["ok"] / st["n"],
                         "poses": st["n"], "median_time_s": float(np.median(st["times"])),
                         "unknown_scale": m.startswith("mapfuse (unknown scale"), "error": st["error"],
                         **({"trusted_rate": st["trusted"] / st["n"], "trusted_wrong": st["trusted_wrong"]}
                            if m.startswith("mapfuse") else {})})
        for missing in ("open3d", "kiss_matcher"):
            if not peers.available(missing):
                rows.append({"case": "global", "data": name, "method": missing, "error": "missing"})
        print(f"global {name}: done", file=sys.stderr)
    return rows


# ---------------------------------------------------------------- case 3: filter chain
def _euroc_cloud(n_points: int) -> np.ndarray:
    import glob

    import cv2

    from mapfuse.sensors import read_calibration, stereo_to_cloud

    d = DATA / "euroc_V1_01_micro/mav0"
    calib = read_calibration(d / "cam0/sensor.yaml")
    pts = []
    for f in sorted(glob.glob(str(d / "cam0/data/*.png"))):
        cloud, _ = stereo_to_cloud(cv2.imread(f, 0), cv2.imread(f.replace("cam0", "cam1"), 0), calib,
                                   min_depth=0.3, max_depth=8.0)
        pts.append(cloud.points)
        if sum(len(p) for p in pts) >= n_points:
            break
    allp = np.vstack(pts)
    return allp[np.random.default_rng(0).choice(len(allp), n_points, replace=False)]


def case_filters(repeats: int) -> list[dict]:
    from mapfuse.core.cloud import PointCloud
    from mapfuse.filters import (
        pass_through,
        plane_fitting,
        radius_outlier_removal,
        statistical_outlier_removal,
        voxel_grid,
    )

    rows = []
    for n in (15_000, 1_000_000):
        pts = _euroc_cloud(n)
        cloud = PointCloud(pts)
        voxel = 0.01 if n == 15_000 else 0.02
        steps = {
            "voxel": lambda c: voxel_grid(c, voxel),
            "radius_outlier": lambda c: radius_outlier_removal(c, 3 * voxel, 2),
            "statistical_outlier": lambda c: statistical_outlier_removal(c, 8, 2.0),
            "plane_fitting": lambda c: plane_fitting(c, k=10, delta=0.01, angle_deg=10.0, min_points=50).cloud,
        }

        def chain(c=cloud):
            c = pass_through(c, "z", 0.3, 8.0)
            for fn in steps.values():
                c = fn(c)
            return len(c)

        cands = {f"mapfuse {k}": (lambda fn=fn: len(fn(cloud))) for k, fn in steps.items()}
        cands["mapfuse whole chain (range, voxel, radius, statistical, planes)"] = chain
        if peers.available("open3d"):
            import open3d as o3d

            pc = peers._o3d_cloud(pts)
            cands["open3d voxel_down_sample"] = lambda: len(pc.voxel_down_sample(voxel).points)
            cands["open3d remove_radius_outlier"] = lambda: len(pc.remove_radius_outlier(2, 3 * voxel)[1])
            cands["open3d remove_statistical_outlier"] = lambda: len(pc.remove_statistical_outlier(8, 2.0)[1])
            cands["open3d segment_plane (one plane)"] = lambda: len(pc.segment_plane(0.01, 3, 1000)[1])

            def o3d_chain():
                c = pc.crop(o3d.geometry.AxisAlignedBoundingBox([-1e9, -1e9, 0.3], [1e9, 1e9, 8.0]))
                c = c.voxel_down_sample(voxel)
                c = c.remove_radius_outlier(2, 3 * voxel)[0]
                c = c.remove_statistical_outlier(8, 2.0)[0]
                return len(c.segment_plane(0.01, 3, 1000)[1])

            cands["open3d whole chain (crop, voxel, radius, statistical, one plane)"] = o3d_chain
        res = interleaved(cands, repeats=repeats if n < 100_000 else max(3, repeats // 2))
        for k, v in res.items():
            rows.append({"case": "filters", "data": f"EuRoC stereo points, {n:,}", "method": k, "time_s": v["median_s"],
                         "points_out": v["value"], "error": v["error"]})
        print(f"filters {n}: done", file=sys.stderr)
    return rows


# ---------------------------------------------------------------- case 4: trajectory evaluation
def case_eval(repeats: int) -> list[dict]:
    from mapfuse.eval import ate

    d = DATA / "evo_trajectories"
    gt_path, est_path = d / "KITTI_00_gt.txt", d / "KITTI_00_ORB.txt"
    cands = {"mapfuse ate (read + align + stats)": lambda: ate(read_trajectory(gt_path), read_trajectory(est_path),
                                                                align="se3", assoc="index").rmse_m}
    if peers.available("evo"):
        from evo.core import metrics
        from evo.main_ape import ape
        from evo.tools import file_interface

        def evo_run():
            ref = file_interface.read_kitti_poses_file(str(gt_path))
            est = file_interface.read_kitti_poses_file(str(est_path))
            return ape(ref, est, metrics.PoseRelation.translation_part, align=True).stats["rmse"]

        cands["evo ape (read + align + stats)"] = evo_run
    res = interleaved(cands, repeats=repeats)
    rows = [{"case": "eval", "data": "KITTI 00 (4541 poses)", "method": k, "time_s": v["median_s"],
             "ate_rmse_m": v["value"], "error": v["error"]} for k, v in res.items()]
    if not peers.available("evo"):
        rows.append({"case": "eval", "data": "KITTI 00", "method": "evo", "error": "missing"})
    return rows


# ---------------------------------------------------------------- case 5: georef end to end
# peak memory from the kernel's high-water mark of this process's own address space: ru_maxrss would
# include the parent's size at fork time (Linux keeps it across exec)
HWM = """
def hwm_mb():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
"""

GEOREF_DEMO = HWM + """
import json, time
from mapfuse.synthetic.demo import make_scenario
from mapfuse.jobs.georef import georeference
sc = make_scenario(7)
t0 = time.perf_counter()
r = georeference(sc.reference_map, sc.moving_map, sc.moving_trajectory, sc.ground_truth, sc.init_guess)
dt = time.perf_counter() - t0
print(json.dumps({"time_s": dt, "reference_points": len(sc.reference_map), "improvement": r.metrics["trajectory"]["improvement"],
  "corrected_rmse_m": r.metrics["trajectory"]["corrected"]["rmse_m"], "peak_rss_mb": hwm_mb()}))
"""

GEOREF_10M = HWM + """
import json, time, numpy as np
from mapfuse.core.cloud import PointCloud
from mapfuse.synthetic.demo import make_scenario
from mapfuse.jobs.georef import georeference
sc = make_scenario(7)
rng = np.random.default_rng(0)
ref = sc.reference_map.points
reps = int(np.ceil(10_000_000 / len(ref)))
big = np.repeat(ref, reps, axis=0)[:10_000_000]
big += rng.normal(scale=0.01, size=big.shape)  # jitter: the size test only, not an accuracy claim
cloud = PointCloud(big)
del big
t0 = time.perf_counter()
r = georeference(cloud, sc.moving_map, sc.moving_trajectory, sc.ground_truth, sc.init_guess)
dt = time.perf_counter() - t0
print(json.dumps({"time_s": dt, "reference_points": len(cloud), "improvement": r.metrics["trajectory"]["improvement"],
  "corrected_rmse_m": r.metrics["trajectory"]["corrected"]["rmse_m"], "peak_rss_mb": hwm_mb()}))
"""


def case_georef() -> list[dict]:
    rows = []
    for label, code in (("demo (35k-point reference)", GEOREF_DEMO), ("demo reference repeated to 10M points", GEOREF_10M)):
        rec = peak_memory_of(code)
        rows.append({"case": "georef", "data": label, "method": "mapfuse georef", **rec})
        print(f"georef {label}: {rec}", file=sys.stderr)
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", default="bench/results/results.json")
    ap.add_argument("--cases", default="fine,global,filters,eval,georef")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--poses", type=int, default=20)
    ap.add_argument("--merge", action="store_true", help="keep the other cases' rows already in --json")
    args = ap.parse_args()
    cases = args.cases.split(",")
    rows = []
    if args.merge and Path(args.json).exists():
        rows = [r for r in json.loads(Path(args.json).read_text())["rows"] if r["case"] not in cases]
    if "fine" in cases:
        rows += case_fine(args.repeats)
    if "global" in cases:
        rows += case_global(args.poses)
    if "filters" in cases:
        rows += case_filters(args.repeats)
    if "eval" in cases:
        rows += case_eval(args.repeats)
    if "georef" in cases:
        rows += case_georef()
    out = {"machine": {"python": platform.python_version(), "platform": platform.platform(),
                       "processor": platform.processor(), "threads": THREADS,
                       "peers": {p: peers.available(p) for p in ("open3d", "small_gicp", "kiss_matcher", "evo")}},
           "command": " ".join(sys.argv), "rows": rows}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=2, default=float))
    print(f"wrote {args.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
