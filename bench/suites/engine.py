"""Registration engine v2 against its peers, ratios in one run (issue 10's speed goals).

    python bench/suites/engine.py [--repeats 7] [--threads 2] [--json bench/engine.json]
    python bench/suites/engine.py --threads 1     # less sensitive to a busy machine; adds CPU-time medians
    python bench/suites/engine.py --grid-phases 16 [--seed 0]   # accuracy over voxel-grid phases, no timing

Fine registration from 5 deg + 3 voxels off the reference on the real pairs: every mapfuse method vs
small_gicp GICP (the GICP/FGICP goal: <= 1.0x) and Open3D's symmetric ICP (plane-to-plane: <= 1.0x),
median of interleaved repeats after a warm-up, all libraries on the same thread count; the machine's
load average is printed with the numbers (a shared machine inflates and scatters them).
Also: one prepared target reused by many calls (what odometry and loop checks do) vs raw input.

``--grid-phases N``: a single pose on a single voxel-grid phase is a noisy accuracy measure (which points
share a voxel moves the pose by tenths of a degree on the LiDAR pair). Each pair is repeated N times with
both clouds shifted by the same random vector uniform in [0, voxel)^3 (seeded), for every method and peer
alike, the reference and the start pose conjugated by the shift (T' = Tr(d) T Tr(-d)); median and mean
rotation / translation errors per method over the phases are what "equal accuracy" rests on.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # bench/: harness, peers, suites
from harness import THREADS, interleaved, pin_threads, threads_from_argv  # noqa: E402

pin_threads(threads_from_argv())

import numpy as np  # noqa: E402
import peers  # noqa: E402
from suites.registration import DATA, pairs  # noqa: E402

from mapfuse.core import transforms as tf
from mapfuse.registration import FineConfig, PreparedCloud, register  # noqa: E402
from mapfuse.registration.fine import neighbours_for  # noqa: E402

# the LiDAR pair's two references are both registration results (small_gicp's, which `pairs` uses, and
# fast_gicp's), 0.23 deg / 19 mm apart: errors against both say how much an accuracy gap means
SECOND_REFERENCE = {"lidar": DATA / "lidar_pair_koide_gicp/fast_gicp/relative.txt"}

METHODS = ("p2p", "p2plane", "plane2plane", "gicp", "fgicp")


def bench_pairs():
    """(name, source, target, reference, voxel, window, start) of the three pairs, each started 5 deg and
    3 voxels off its reference."""
    for name, (src, tgt, T_gt, voxel, max_dist) in pairs().items():
        if name not in ("lidar", "bunny bun045->bun000", "bunny top3->bun000"):
            continue
        perturb = tf.make_transform(tf.so3_exp(np.radians(5.0) * np.array([0.6, 0.8, 0.0])),
                                    [3 * voxel, -2 * voxel, 2 * voxel])
        yield name, src, tgt, T_gt, voxel, max_dist, perturb @ T_gt


def fine_rows(repeats: int, threads: int) -> list[dict]:
    rows = []
    for name, src, tgt, T_gt, voxel, max_dist, init in bench_pairs():
        cands = {}
        for m in METHODS:
            cands[f"mapfuse {m}"] = (lambda m=m: register(src, tgt, m, init=init, voxel_size=voxel,
                                                          max_correspondence_distance=max_dist, num_threads=threads))
        t_prep = PreparedCloud.prepare(tgt, voxel, num_threads=threads,
                                       k_neighbors=neighbours_for(FineConfig(method="gicp")))
        cands["mapfuse gicp, prepared target"] = (lambda: register(src, t_prep, "gicp", init=init,
                                                                   max_correspondence_distance=max_dist,
                                                                   num_threads=threads))
        for kind in ("GICP", "PLANE_ICP"):
            fn = peers.small_gicp_align(kind, voxel, max_dist, threads)
            cands[f"small_gicp {kind}"] = (lambda fn=fn: fn(src, tgt, init))
        if peers.available("open3d"):
            fn = peers.open3d_icp("symmetric", voxel, max_dist)
            cands["open3d symmetric"] = (lambda fn=fn: fn(src, tgt, init))
        cpu = {k: [] for k in cands}

        def cpu_timed(label, fn):
            def run():
                t0 = time.process_time()
                out = fn()
                cpu[label].append(time.process_time() - t0)
                return out
            return run

        res = interleaved({k: cpu_timed(k, fn) for k, fn in cands.items()}, repeats=repeats)
        base = {k: res[k]["median_s"] for k in ("small_gicp GICP", "open3d symmetric") if k in res}
        for label, rec in res.items():
            ts = sorted(cpu[label][1:])  # without the warm-up call
            row = {"data": name, "method": label, "time_ms": None if rec["median_s"] is None else 1e3 * rec["median_s"],
                   "cpu_ms": 1e3 * ts[len(ts) // 2] if ts else None, "error": rec["error"]}
            v = rec["value"]
            if v is not None and rec["error"] is None:
                T = v.T_target_source if hasattr(v, "T_target_source") else v
                e = tf.transform_errors(T, T_gt)
                row.update(err_r_deg=e["rotation_error_deg"], err_t=e["translation_error"])
                if name in SECOND_REFERENCE:
                    e2 = tf.transform_errors(T, np.loadtxt(SECOND_REFERENCE[name]))
                    row.update(err2_r_deg=e2["rotation_error_deg"], err2_t=e2["translation_error"])
                if hasattr(v, "iterations"):
                    row.update(iterations=v.iterations, converged=v.converged)
            for k, t in base.items():
                if rec["median_s"] and t:
                    row[f"x_{k.split()[0]}"] = rec["median_s"] / t
            rows.append(row)
        cpu_base = {k: r["cpu_ms"] for r in rows if r["data"] == name
                    for k in ("small_gicp GICP", "open3d symmetric") if r["method"] == k}
        for r in rows:
            if r["data"] == name and r["cpu_ms"]:
                for k, t in cpu_base.items():
                    if t:
                        r[f"cpu_x_{k.split()[0]}"] = r["cpu_ms"] / t
        print(f"fine {name}: done", file=sys.stderr)
    return rows


PHASE_METHODS = {
    "mapfuse gicp": {"method": "gicp"},
    "mapfuse gicp normalised k=20": {"method": "gicp", "gicp_covariance": "normalised"},
    "mapfuse fgicp": {"method": "fgicp"},
    "mapfuse gicp, lattice": {"method": "gicp", "voxel_anchor": "lattice"},
    "mapfuse gicp normalised k=20, lattice": {"method": "gicp", "gicp_covariance": "normalised",
                                              "voxel_anchor": "lattice"},
    "mapfuse fgicp, lattice": {"method": "fgicp", "voxel_anchor": "lattice"},
    "mapfuse plane2plane": {"method": "plane2plane"},
}


def shifted(T: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Tr(d) T Tr(-d): the same relative pose between clouds that both moved by d."""
    return tf.make_transform(np.eye(3), d) @ T @ tf.make_transform(np.eye(3), -d)


def phase_rows(phases: int, threads: int, seed: int) -> list[dict]:
    """Errors of every method over ``phases`` common shifts of both clouds (one call each, no timing)."""
    rng = np.random.default_rng(seed)
    rows = []
    for name, src, tgt, T_gt, voxel, max_dist, init in bench_pairs():
        cands = {label: (lambda s, t, i, kw=kw: register(s, t, init=i, voxel_size=voxel,
                                                         max_correspondence_distance=max_dist,
                                                         num_threads=threads, **kw).T_target_source)
                 for label, kw in PHASE_METHODS.items()}
        cands["small_gicp GICP"] = peers.small_gicp_align("GICP", voxel, max_dist, threads)
        if peers.available("open3d"):
            cands["open3d symmetric"] = peers.open3d_icp("symmetric", voxel, max_dist)
        errs = {k: [] for k in cands}
        for _ in range(phases):
            d = rng.uniform(0.0, voxel, 3)
            s, t = src + d, tgt + d
            for label, fn in cands.items():
                e = tf.transform_errors(fn(s, t, shifted(init, d)), shifted(T_gt, d))
                errs[label].append((e["rotation_error_deg"], e["translation_error"]))
        for label, es in errs.items():
            a = np.array(es)
            rows.append({"data": name, "method": label, "phases": phases,
                         "median_r_deg": float(np.median(a[:, 0])), "mean_r_deg": float(a[:, 0].mean()),
                         "max_r_deg": float(a[:, 0].max()), "median_t": float(np.median(a[:, 1])),
                         "mean_t": float(a[:, 1].mean()), "max_t": float(a[:, 1].max())})
        print(f"phases {name}: done", file=sys.stderr)
    return rows


def print_phase_rows(rows: list[dict]) -> None:
    print("| data | method | phases | median err_r [deg] | mean err_r | max err_r | median err_t [m] | mean err_t | max err_t |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['data']} | {r['method']} | {r['phases']} | {r['median_r_deg']:.3f} | {r['mean_r_deg']:.3f} | "
              f"{r['max_r_deg']:.3f} | {r['median_t']:.4f} | {r['mean_t']:.4f} | {r['max_t']:.4f} |")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=THREADS)
    ap.add_argument("--json")
    ap.add_argument("--grid-phases", type=int, default=0,
                    help="accuracy over N common random shifts of both clouds instead of the timing run")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.grid_phases > 0:
        rows = phase_rows(args.grid_phases, args.threads, args.seed)
        print_phase_rows(rows)
        if args.json:
            Path(args.json).write_text(json.dumps({"threads": args.threads, "seed": args.seed, "rows": rows}, indent=1))
        return 0
    load_before = os.getloadavg()
    rows = fine_rows(args.repeats, args.threads)
    load_after = os.getloadavg()
    print(f"load average before {load_before[0]:.2f}, after {load_after[0]:.2f} ({os.cpu_count()} cores), "
          f"{args.threads} threads")
    one = args.threads == 1  # CPU time is only a load-insensitive measure of a single-threaded run
    cpu_head = " CPU [ms] | CPU / small_gicp GICP | CPU / Open3D symmetric |" if one else ""
    print("| data | method | err_r [deg] | err_t [m] | iterations | time [ms] | / small_gicp GICP | / Open3D symmetric |"
          + cpu_head)
    print("|---|---|---|---|---|---|---|---|" + ("---|---|---|" if one else ""))
    nan = float("nan")
    for r in rows:
        if r["error"]:
            print(f"| {r['data']} | {r['method']} | error: {r['error']} |||||")
            continue
        cpu_cols = (f" {r['cpu_ms']:.1f} | {r.get('cpu_x_small_gicp', nan):.2f}x | {r.get('cpu_x_open3d', nan):.2f}x |"
                    if one else "")
        print(f"| {r['data']} | {r['method']} | {r['err_r_deg']:.3f} | {r['err_t']:.4f} | {r.get('iterations', '')} | "
              f"{r['time_ms']:.1f} | {r.get('x_small_gicp', nan):.2f}x | {r.get('x_open3d', nan):.2f}x |" + cpu_cols)
    second = [r for r in rows if "err2_r_deg" in r]
    if second:
        print("\nagainst the second reference (fast_gicp's relative.txt):\n| data | method | err_r [deg] | err_t [m] |"
              "\n|---|---|---|---|")
        for r in second:
            print(f"| {r['data']} | {r['method']} | {r['err2_r_deg']:.3f} | {r['err2_t']:.4f} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"load": [load_before, load_after], "threads": args.threads,
                                               "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
