"""Where one fine-registration call spends its time, stage by stage, against small_gicp's stages.

    PYTHONPATH=src python bench/diagnostics/engine_profile.py [--data lidar ...] [--methods gicp fgicp] [--repeats 9]

One thread, CPU time (``time.process_time``): on a shared machine CPU time scatters far less than wall
time. Each stage is timed by wrapping the function that does it during whole ``register`` calls on raw
clouds (voxel grid, tree build, k-NN covariances, eigen / regularisation, every search + linearisation
pass, the final statistics); what is left is Python between the stages. small_gicp reports
``iterations`` counted from 0: it linearises ``iterations + 1`` times (plus one error evaluation per
accepted step, without a search). The tables in BENCHMARKS.md (issue 10) came from this script.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # bench/: harness, peers, suites
from harness import pin_threads  # noqa: E402

pin_threads(1)

import numpy as np  # noqa: E402
import small_gicp  # noqa: E402
from suites.registration import pairs  # noqa: E402

from mapfuse.core import transforms as tf
from mapfuse.registration import compiled as ck  # noqa: E402
from mapfuse.registration import factors, fine, kdtree, prepared, register  # noqa: E402

DATA = ("lidar", "bunny bun045->bun000", "bunny top3->bun000")
_acc: dict[str, list] = {}


def _timed(owner, name: str, label: str) -> None:
    """Replace owner.name by a wrapper adding its CPU time and call count to _acc[label]."""
    fn = getattr(owner, name)

    def wrapper(*args, **kwargs):
        t0 = time.process_time()
        out = fn(*args, **kwargs)
        rec = _acc.setdefault(label, [0.0, 0])
        rec[0] += time.process_time() - t0
        rec[1] += 1
        return out

    setattr(owner, name, wrapper)


def _searched(fn):
    # a linearisation with search=False (the final statistics once converged) is its own stage
    def wrapper(self, T, search=True):
        label = "search + linearisation pass" if search else "final statistics (no search)"
        t0 = time.process_time()
        out = fn(self, T, search)
        rec = _acc.setdefault(label, [0.0, 0])
        rec[0] += time.process_time() - t0
        rec[1] += 1
        return out
    return wrapper


_timed(prepared, "voxel_downsample", "voxel grid (both clouds)")
_timed(kdtree, "build_tree", "k-d tree build (both)")
_timed(ck, "covariances", "k-NN covariances (both)")
_timed(ck, "eigen_normals", "eigenvalues + normals (both)")
_timed(ck, "gicp_regularise", "GICP regularisation (both)")
_timed(prepared, "orient_normals", "normal orientation (target)")
_timed(fine, "_constraint_analysis", "constraint analysis")
factors.Factor.linearize = _searched(factors.Factor.linearize)


def cpu_ms(fn, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.process_time()
        fn()
        ts.append(time.process_time() - t0)
    return 1e3 * sorted(ts)[len(ts) // 2]


def profile(data: str, method: str, repeats: int) -> None:
    src, tgt, T_gt, voxel, max_dist = pairs()[data]
    init = tf.make_transform(tf.so3_exp(np.radians(5.0) * np.array([0.6, 0.8, 0.0])),
                             [3 * voxel, -2 * voxel, 2 * voxel]) @ T_gt

    def call():
        return register(src, tgt, method, init=init, voxel_size=voxel, max_correspondence_distance=max_dist,
                        num_threads=1)

    res = call()
    call()  # warm
    _acc.clear()
    total = 0.0
    for _ in range(repeats):
        t0 = time.process_time()
        call()
        total += time.process_time() - t0
    total_ms = 1e3 * total / repeats
    print(f"\n{data}, mapfuse {method}: {total_ms:.2f} ms CPU per call, {res.iterations} iterations, "
          f"load average {os.getloadavg()[0]:.1f}")
    print("| stage | ms per call | calls per call |\n|---|---|---|")
    staged = 0.0
    for label, (t, n) in _acc.items():
        staged += t
        print(f"| {label} | {1e3 * t / repeats:.2f} | {n / repeats:.0f} |")
    passes = _acc.get("search + linearisation pass")
    if passes:
        print(f"| (one search + linearisation pass) | {1e3 * passes[0] / passes[1]:.2f} | |")
    print(f"| Python between the stages | {total_ms - 1e3 * staged / repeats:.2f} | |")


def small_gicp_stages(data: str, repeats: int) -> None:
    src, tgt, T_gt, voxel, max_dist = pairs()[data]
    init = tf.make_transform(tf.so3_exp(np.radians(5.0) * np.array([0.6, 0.8, 0.0])),
                             [3 * voxel, -2 * voxel, 2 * voxel]) @ T_gt
    sd, st = small_gicp.preprocess_points(src, voxel, 10, 1)
    td, tt = small_gicp.preprocess_points(tgt, voxel, 10, 1)
    res = small_gicp.align(td, sd, tt, init, "GICP", max_correspondence_distance=max_dist, num_threads=1)
    rows = [
        ("voxel grid (both clouds)", cpu_ms(lambda: (small_gicp.voxelgrid_sampling(src, voxel, 1),
                                                     small_gicp.voxelgrid_sampling(tgt, voxel, 1)), repeats)),
        ("preprocess_points k=10 (both: voxel, tree, covariances)",
         cpu_ms(lambda: (small_gicp.preprocess_points(src, voxel, 10, 1),
                         small_gicp.preprocess_points(tgt, voxel, 10, 1)), repeats)),
        (f"align GICP, prepared ({res.iterations + 1} linearisations)",
         cpu_ms(lambda: small_gicp.align(td, sd, tt, init, "GICP", max_correspondence_distance=max_dist,
                                         num_threads=1), repeats)),
        ("align GICP, raw points", cpu_ms(lambda: small_gicp.align(
            tgt, src, init, registration_type="GICP", downsampling_resolution=voxel,
            max_correspondence_distance=max_dist, num_threads=1), repeats)),
    ]
    print(f"\n{data}, small_gicp GICP ({len(sd.points())} / {len(td.points())} points):")
    print("| stage | ms CPU |\n|---|---|")
    for label, ms in rows:
        print(f"| {label} | {ms:.2f} |")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", nargs="+", default=list(DATA), choices=list(DATA))
    ap.add_argument("--methods", nargs="+", default=["gicp", "fgicp"], choices=list(fine.METHODS))
    ap.add_argument("--repeats", type=int, default=9)
    args = ap.parse_args()
    for data in args.data:
        for method in args.methods:
            profile(data, method, args.repeats)
        small_gicp_stages(data, args.repeats)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
