"""Registration on every real pair in ../shared/data, one default config, mapfuse and its peers interleaved.

    python bench/suites/registration_real.py [--draws 3] [--poses 3] [--threads 2] [--cases fine,global]
                                             [--pairs 3dmatch,lidar,bunny,rgbd] [--json bench/results/registration_real.json]

Pairs (each cloud as stored, no per-pair settings): the LiDAR pair (small_gicp's reference), the bunny scans
bun045 / top2 / top3 -> bun000 (bun.conf), the four 3DMatch fragment pairs (benchmark ground truth, SVD-projected)
and two consecutive slambook2 RGB-D frames (2->1, 4->3; their poses are the author's estimate, good to a few cm,
not an independent ground truth), back-projected with the camera's intrinsics.

One rule for every pair, derived from the data as the global stage does: voxel = the target's RMS radius / 30
(3.3 cm on the indoor fragments, 0.24 m on the LiDAR pair, 1.9 mm on the bunny), correspondence window 4 voxels
(mapfuse's derived default), the same for small_gicp (VGICP's voxel: the window, as bench/peers.py does).

fine: ``--draws`` seeded starts per pair, each 5 deg about a random axis and 3 voxels (10 cm indoors) along a
random direction off the reference; every method runs every start, interleaved (warm-up, then A B C A B C, median
of ``--repeats``), all on ``--threads`` threads. Reported per method: median time over the starts, median and
worst rotation / translation error, and mapfuse's iterations / converged.

global: ``--poses`` seeded random poses per pair (any rotation, translation within the target's extent, and for
the unknown-scale run a scale log-uniform in [0.1, 10]), through the coarse-to-fine pipeline as ``mapfuse register
--global [--scale]`` runs it. Right: rotation < 5 deg and translation < 5 % of the target's extent; trusted wrong:
trusted and not right; with a scale also "scale off": trusted with a scale error above 1 % (issue 25's goal: 0).
KISS-Matcher and Open3D run where importable (reported missing otherwise).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # bench/: harness, peers, suites
from harness import THREADS, interleaved, pin_threads, threads_from_argv  # noqa: E402

pin_threads(threads_from_argv())

import numpy as np  # noqa: E402
import peers  # noqa: E402

from mapfuse.core import transforms as tf
from mapfuse.io import read_cloud  # noqa: E402

DATA = Path(__file__).resolve().parents[3] / "shared" / "data"
FINE_METHODS = ("gicp", "fgicp", "p2plane", "p2p")
# the one derived setting: voxel = RMS radius of the target / VOXEL_DIVISOR (the global stage's rule)
VOXEL_DIVISOR = 30.0
WINDOW_VOXELS = 4.0  # mapfuse's derived correspondence window, in voxels
START_ANGLE_DEG = 5.0
START_SHIFT_VOXELS = 3.0  # 10 cm on the indoor fragments
SUCCESS_DEG = 5.0
SUCCESS_EXTENT = 0.05  # translation below this fraction of the target's extent
SCALE_GOAL = 0.01  # a trusted similarity within 1 % of the true scale (issue 25)
SCALE_RANGE = (0.1, 10.0)


def rms_radius(points: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((points - points.mean(axis=0)) ** 2, axis=1))))


def _bunny_pose(name):
    from mapfuse.io.datasets import read_bunny_conf

    return read_bunny_conf(DATA / "stanford_bunny_scans/data/bun.conf")[name]


def _rgbd_frames(pairs_wanted):
    import cv2

    from mapfuse.sensors.depth import depth_to_cloud

    d = DATA / "rgbd_5frames_slambook2"
    K = np.array([[518.0, 0, 325.5], [0, 519.0, 253.5], [0, 0, 1]])  # ch5/rgbd/joinMap.cpp (README there)
    poses = np.loadtxt(d / "pose.txt")
    T_wc = [tf.make_transform(tf.quat_to_matrix(p[3:7], "xyzw"), p[:3]) for p in poses]

    def cloud(i):
        depth = cv2.imread(str(d / f"depth/{i}.pgm"), cv2.IMREAD_UNCHANGED)
        return depth_to_cloud(depth, K, 1000.0, max_depth=7.0).points

    for a, b in pairs_wanted:  # frame numbers 1..5; source a, target b
        yield f"rgbd slambook2 {a}->{b}", cloud(a), cloud(b), tf.invert(T_wc[b - 1]) @ T_wc[a - 1]


def real_pairs(groups=("3dmatch", "lidar", "bunny", "rgbd")):
    """name -> (source, target, T_target_source reference, note)."""
    out = {}
    if "3dmatch" in groups:
        root = DATA / "real_registration_pairs_3dmatch"
        for p in sorted(q for q in root.iterdir() if q.is_dir()):
            out[p.name] = (np.load(p / "src.npy"), np.load(p / "tgt.npy"), np.loadtxt(p / "T_tgt_src_so3.txt"),
                           "3DMatch benchmark ground truth (good to a few cm / ~1 deg)")
    if "lidar" in groups:
        d = DATA / "lidar_pair_koide_gicp/small_gicp"
        out["lidar koide"] = (read_cloud(d / "source.ply").points, read_cloud(d / "target.ply").points,
                              np.loadtxt(d / "T_target_source.txt"), "small_gicp's registration result")
    if "bunny" in groups:
        b = DATA / "stanford_bunny_scans/data"
        T0 = tf.invert(_bunny_pose("bun000.ply"))
        tgt = read_cloud(b / "bun000.ply").points
        for n in ("bun045", "top2", "top3"):
            out[f"bunny {n}->bun000"] = (read_cloud(b / f"{n}.ply").points, tgt, T0 @ _bunny_pose(f"{n}.ply"),
                                         "bun.conf (scanner alignment)")
    if "rgbd" in groups:
        for name, s, t, T in _rgbd_frames(((2, 1), (4, 3))):
            out[name] = (s, t, T, "the author's estimated poses (not independent, a few cm)")
    return out


def start_poses(T_gt: np.ndarray, voxel: float, draws: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    starts = []
    for _ in range(draws):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        P = tf.make_transform(tf.so3_exp(np.radians(START_ANGLE_DEG) * axis), START_SHIFT_VOXELS * voxel * direction)
        starts.append(P @ T_gt)
    return starts


# ---------------------------------------------------------------- fine
def fine_rows(pairs: dict, draws: int, repeats: int, threads: int) -> list[dict]:
    from mapfuse.registration import register

    rows = []
    for name, (src, tgt, T_gt, _) in pairs.items():
        voxel = rms_radius(tgt) / VOXEL_DIVISOR
        window = WINDOW_VOXELS * voxel
        per = {}
        t_pair = time.perf_counter()
        for k, init in enumerate(start_poses(T_gt, voxel, draws, seed=k_seed(name))):
            cands = {}
            for m in FINE_METHODS:
                cands[f"mapfuse {m}"] = (lambda m=m, init=init: register(
                    src, tgt, m, init=init, voxel_size=voxel, max_correspondence_distance=window, num_threads=threads))
            for kind in ("GICP", "VGICP"):
                fn = peers.small_gicp_align(kind, voxel, window, threads)
                cands[f"small_gicp {kind}"] = (lambda fn=fn, init=init: fn(src, tgt, init))
            if peers.available("open3d"):
                for kind in ("p2plane", "gicp"):
                    fn = peers.open3d_icp(kind, voxel, window)
                    cands[f"open3d {kind}"] = (lambda fn=fn, init=init: fn(src, tgt, init))
            res = interleaved(cands, repeats=repeats)
            for label, rec in res.items():
                d = per.setdefault(label, {"times": [], "r": [], "t": [], "iters": [], "converged": [], "stopped": [],
                                           "error": None})
                if rec["error"]:
                    d["error"] = rec["error"]
                    continue
                v = rec["value"]
                T = v.T_target_source if hasattr(v, "T_target_source") else v
                e = tf.transform_errors(T, T_gt)
                d["times"].append(rec["median_s"])
                d["r"].append(e["rotation_error_deg"])
                d["t"].append(e["translation_error"])
                if hasattr(v, "iterations"):
                    d["iters"].append(v.iterations)
                    d["converged"].append(bool(v.converged))
                    d["stopped"].append(bool(getattr(v, "stopped_improving", False)))
        base = per.get("small_gicp GICP", {}).get("times")
        for label, d in per.items():
            row = {"case": "fine", "data": name, "method": label, "voxel": voxel, "window": window,
                   "starts": len(d["r"]), "error": d["error"]}
            if d["r"]:
                row.update(time_ms=1e3 * float(np.median(d["times"])), median_r_deg=float(np.median(d["r"])),
                           max_r_deg=float(np.max(d["r"])), median_t=float(np.median(d["t"])),
                           max_t=float(np.max(d["t"])))
                if base:
                    row["x_small_gicp_gicp"] = float(np.median(np.array(d["times"]) / np.array(base)))
                if d["iters"]:
                    row.update(iterations=int(np.max(d["iters"])), converged=f"{sum(d['converged'])}/{len(d['converged'])}",
                               stopped_improving=int(sum(d["stopped"])))
            rows.append(row)
        if not peers.available("open3d"):
            rows.append({"case": "fine", "data": name, "method": "open3d", "error": "missing (not importable)"})
        print(f"fine {name}: {time.perf_counter() - t_pair:.1f} s", file=sys.stderr, flush=True)
    return rows


def k_seed(name: str) -> int:
    """A per-pair seed that does not depend on which other pairs run (stable across --pairs choices)."""
    return int.from_bytes(name.encode()[:8].ljust(8, b"\0"), "little") % (2 ** 31)


# ---------------------------------------------------------------- global
def global_rows(pairs: dict, poses: int, threads: int) -> list[dict]:
    from mapfuse.registration import FineConfig, GlobalConfig, register_coarse_to_fine

    rows = []
    for name, (src, tgt, T_gt, _) in pairs.items():
        extent = float(np.linalg.norm(tgt.max(0) - tgt.min(0)))
        rng = np.random.default_rng(k_seed(name) + 1)
        gvoxel = rms_radius(tgt) / VOXEL_DIVISOR
        methods = ["mapfuse rigid", "mapfuse unknown scale"]
        if peers.available("kiss_matcher"):
            methods.append("KISS-Matcher")
        if peers.available("open3d"):
            methods += ["open3d FPFH+RANSAC", "open3d FPFH+FGR"]
        stats = {m: {"right": 0, "trusted": 0, "trusted_wrong": 0, "scale_off": 0, "n": 0, "times": [],
                     "scale_errors_trusted": [], "errors": [], "reasons": []} for m in methods}
        t_pair = time.perf_counter()
        for _ in range(poses):
            P = tf.make_transform(tf.so3_exp(_random_rotvec(rng)), rng.uniform(-extent, extent, 3))
            s = float(np.exp(rng.uniform(np.log(SCALE_RANGE[0]), np.log(SCALE_RANGE[1]))))
            S = tf.make_transform(scale=s)
            moved = tf.apply(P, src)
            for m in methods:  # interleaved: every method sees this pose in turn
                scaled = m == "mapfuse unknown scale"
                trusted = None
                t0 = time.perf_counter()
                try:
                    if m.startswith("mapfuse"):
                        r = register_coarse_to_fine(moved * s if scaled else moved, tgt, with_scale=scaled,
                                                    global_config=GlobalConfig(num_threads=threads),
                                                    fine_config=FineConfig(method="gicp", num_threads=threads))
                        T, trusted, reason = r.T_target_source, r.trustworthy, r.reason
                    elif m == "KISS-Matcher":
                        T, reason = peers.kiss_matcher_global(gvoxel)(moved, tgt), ""
                    else:
                        T, reason = peers.open3d_global("ransac" if "RANSAC" in m else "fgr", gvoxel)(moved, tgt), ""
                except Exception as exc:  # a failure is counted and its reason kept
                    T, reason = np.eye(4), f"{type(exc).__name__}: {exc}"
                    trusted = False if m.startswith("mapfuse") else None
                st = stats[m]
                st["times"].append(time.perf_counter() - t0)
                e = tf.transform_errors(T @ (S @ P if scaled else P), T_gt)
                right = e["rotation_error_deg"] < SUCCESS_DEG and e["translation_error"] < SUCCESS_EXTENT * extent
                st["n"] += 1
                st["right"] += int(right)
                st["errors"].append([round(e["rotation_error_deg"], 2), round(e["translation_error"], 4),
                                     round(e["scale_error"], 4)])
                if trusted is not None:
                    st["trusted"] += int(trusted)
                    st["trusted_wrong"] += int(trusted and not right)
                    if trusted and scaled:
                        st["scale_errors_trusted"].append(e["scale_error"])
                        st["scale_off"] += int(e["scale_error"] > SCALE_GOAL)
                    if not trusted:
                        st["reasons"].append(reason[:160])
        for m, st in stats.items():
            row = {"case": "global", "data": name, "method": m, "poses": st["n"], "right": st["right"],
                   "median_time_s": float(np.median(st["times"])), "errors": st["errors"]}
            if m.startswith("mapfuse"):
                row.update(trusted=st["trusted"], trusted_wrong=st["trusted_wrong"], refusals=st["reasons"])
                if m == "mapfuse unknown scale":
                    row.update(scale_off=st["scale_off"],
                               max_trusted_scale_error=max(st["scale_errors_trusted"], default=None))
            rows.append(row)
        for missing, label in (("kiss_matcher", "KISS-Matcher"), ("open3d", "open3d FPFH+RANSAC / FGR")):
            if not peers.available(missing):
                rows.append({"case": "global", "data": name, "method": label, "error": "missing (not importable)"})
        print(f"global {name}: {time.perf_counter() - t_pair:.1f} s", file=sys.stderr, flush=True)
    return rows


def _random_rotvec(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation as a rotation vector (a random unit quaternion)."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    if q[0] < 0:
        q = -q
    angle = 2.0 * np.arccos(np.clip(q[0], -1.0, 1.0))
    axis = q[1:] / max(np.linalg.norm(q[1:]), 1e-12)
    return angle * axis


# ---------------------------------------------------------------- table
def print_tables(rows: list[dict]) -> None:
    fine = [r for r in rows if r["case"] == "fine"]
    if fine:
        print("| pair | method | time [ms] | / small_gicp GICP | median err_r [deg] | max err_r | median err_t [m] | "
              "max err_t | iterations (max) | converged | stopped improving |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for r in fine:
            if r.get("error") and "median_r_deg" not in r:
                print(f"| {r['data']} | {r['method']} | {r['error']} |||||||||")
                continue
            x = r.get("x_small_gicp_gicp")
            print(f"| {r['data']} | {r['method']} | {r['time_ms']:.1f} | {'' if x is None else f'{x:.2f}x'} | "
                  f"{r['median_r_deg']:.3f} | {r['max_r_deg']:.3f} | {r['median_t']:.4f} | {r['max_t']:.4f} | "
                  f"{r.get('iterations', '')} | {r.get('converged', '')} | {r.get('stopped_improving', '')} |")
    glob = [r for r in rows if r["case"] == "global"]
    if glob:
        print("\n| pair | method | right | trusted | trusted wrong | trusted scale > 1 % off | max trusted scale err | "
              "median time [s] |")
        print("|---|---|---|---|---|---|---|---|")
        for r in glob:
            if r.get("error"):
                print(f"| {r['data']} | {r['method']} | {r['error']} ||||||")
                continue
            mx = r.get("max_trusted_scale_error")
            print(f"| {r['data']} | {r['method']} | {r['right']}/{r['poses']} | {r.get('trusted', '-')} | "
                  f"{r.get('trusted_wrong', '-')} | {r.get('scale_off', '-')} | "
                  f"{'-' if mx is None else f'{100 * mx:.2f} %'} | {r['median_time_s']:.2f} |")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--draws", type=int, default=3, help="fine: seeded starts per pair")
    ap.add_argument("--repeats", type=int, default=3, help="fine: timed rounds per start after the warm-up")
    ap.add_argument("--poses", type=int, default=3, help="global: seeded random poses per pair")
    ap.add_argument("--threads", type=int, default=THREADS)
    ap.add_argument("--cases", default="fine,global")
    ap.add_argument("--pairs", default="3dmatch,lidar,bunny,rgbd", help="groups: 3dmatch, lidar, bunny, rgbd")
    ap.add_argument("--only", default="", help="comma-separated substrings of pair names to keep")
    ap.add_argument("--json", default="bench/results/registration_real.json")
    args = ap.parse_args()
    pairs = real_pairs(args.pairs.split(","))
    if args.only:
        pairs = {k: v for k, v in pairs.items() if any(s in k for s in args.only.split(","))}
    load_before = os.getloadavg()[0]
    rows = []
    cases = args.cases.split(",")
    if "fine" in cases:
        rows += fine_rows(pairs, args.draws, args.repeats, args.threads)
    if "global" in cases:
        rows += global_rows(pairs, args.poses, args.threads)
    print(f"load average before {load_before:.2f}, after {os.getloadavg()[0]:.2f} ({os.cpu_count()} cores), "
          f"{args.threads} threads")
    print_tables(rows)
    out = {"machine": {"python": platform.python_version(), "platform": platform.platform(), "threads": args.threads,
                       "cores": os.cpu_count(), "load": [load_before, os.getloadavg()[0]],
                       "peers": {p: peers.available(p) for p in ("open3d", "small_gicp", "kiss_matcher")}},
           "command": " ".join(sys.argv), "references": {k: v[3] for k, v in pairs.items()}, "rows": rows}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=1, default=float))
    print(f"wrote {args.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
