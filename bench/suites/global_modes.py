"""Global registration time per mode (issue 10's global speed goals), printed with the load.

    PYTHONPATH=src python bench/suites/global_modes.py [--repeats 3]      # this version
    PYTHONPATH=/path/to/other/src python bench/suites/global_modes.py    # the same for another checkout
    ... --rigid [--no-peer]     # only the rigid pairs without viewpoints (the KISS-Matcher comparison)

top2 -> bun000 with both scanner positions (rigid, then unknown scale), bun045 -> bun000 and the LiDAR pair
without them (rigid, unknown scale), and KISS-Matcher on the rigid pairs. One warm-up call first (numba
compiles on first use), then the median of ``--repeats`` calls on one random pose, wall time and process CPU
time: on a shared machine the CPU time is the steadier number (two threads: it can exceed the wall time).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # bench/: harness, peers, suites
from harness import pin_threads  # noqa: E402

pin_threads()

import numpy as np  # noqa: E402
import peers  # noqa: E402
from suites.registration import DATA  # noqa: E402

from mapfuse.core import transforms as tf
from mapfuse.io import read_cloud  # noqa: E402
from mapfuse.registration import register_global  # noqa: E402
from mapfuse.synthetic.simulate import random_similarity  # noqa: E402

SCANNER = (0.0, 0.0, 1.0)


def timed(fn, repeats):
    wall, cpu, out = [], [], None
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return float(np.median(wall)), float(np.median(cpu)), out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rigid", action="store_true", help="only the rigid pairs without viewpoints, and KISS-Matcher")
    ap.add_argument("--no-peer", action="store_true", help="skip KISS-Matcher (A/B runs of two checkouts)")
    args = ap.parse_args()
    d = DATA / "stanford_bunny_scans/data"
    top2, bun045, bun000 = (read_cloud(d / n).points for n in ("top2.ply", "bun045.ply", "bun000.ply"))
    lp = DATA / "lidar_pair_koide_gicp/small_gicp"
    l_src, l_tgt = read_cloud(lp / "source.ply").points, read_cloud(lp / "target.ply").points
    P = random_similarity(np.random.default_rng(1), np.pi, 0.3, (1.0, 1.0))
    P_lidar = random_similarity(np.random.default_rng(1), np.pi, 20.0, (1.0, 1.0))
    vp = tuple(tf.apply(P, np.array([SCANNER]))[0])
    register_global(tf.apply(P, bun045), bun000, with_scale=False)  # warm-up (numba compilation)
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores, median of {args.repeats}")
    cases = [("top2->bun000 viewpoints", tf.apply(P, top2), bun000,
              {"source_viewpoint": vp, "target_viewpoint": SCANNER}),
             ("bun045->bun000", tf.apply(P, bun045), bun000, {}),
             ("lidar", tf.apply(P_lidar, l_src), l_tgt, {})]
    if args.rigid:
        cases = cases[1:]
    for name, src, tgt, kw in cases:
        rigid = None
        for with_scale in ((False,) if args.rigid else (False, True)):
            wall, cpu, g = timed(lambda: register_global(src, tgt, with_scale=with_scale, **kw), args.repeats)
            rigid = rigid or wall
            print(f"{name}, {'unknown scale' if with_scale else 'rigid'}: {wall:.2f} s (cpu {cpu:.2f} s), "
                  f"trusted {g.trustworthy}" + (f", {wall / rigid:.2f}x rigid" if with_scale else ""))
            if args.rigid:
                # the found pose itself, to compare two checkouts' answers
                print("  T_target_source rows " + " ".join(f"{v:.5f}" for v in g.T_target_source[:3].ravel()))
        if not kw and not args.no_peer:
            gvoxel = float(np.sqrt(np.mean(np.sum((tgt - tgt.mean(0)) ** 2, axis=1)))) / 30.0
            km = peers.kiss_matcher_global(gvoxel)
            km(src, tgt)  # warm-up
            wall, cpu, _ = timed(lambda: km(src, tgt), args.repeats)
            print(f"{name}, KISS-Matcher: {wall:.2f} s (cpu {cpu:.2f} s); mapfuse rigid / KISS-Matcher "
                  f"{rigid / wall:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
