"""Bench: global localisation (no initial pose) of ACES scans 2000+ in the one-pass prior map written by
bench/suites/localize_aces.py (run that first): the exhaustive search against branch and bound.

Run from the repository root:
  PYTHONPATH=src python bench/diagnostics/global_localize2d.py [--map /tmp/mapfuse_bench_localize/prior.ply] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
DATA = Path(os.environ.get("MAPFUSE_DATA", REPO.parent / "shared" / "data")) / "laser2d_radish_freiburg_slam_eval"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--map", default="/tmp/mapfuse_bench_localize/prior.ply")
    ap.add_argument("--start", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    from mapfuse.io import read_cloud
    from mapfuse.mapping.planar.config import GlobalLocalization2DConfig, Odometry2DConfig
    from mapfuse.mapping.planar.global_localize import global_localize
    from mapfuse.mapping.sources.sequences import read_carmen

    m = read_cloud(args.map).points[:, :2]
    part = read_carmen(DATA / "aces.clf.bz2").subset(slice(args.start, args.start + 20))
    for search in ("exhaustive", "branch_and_bound"):
        g = GlobalLocalization2DConfig(search=search)
        global_localize(part, m, Odometry2DConfig(), g)  # compile
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            found = global_localize(part, m, Odometry2DConfig(), g)
            times.append(time.perf_counter() - t0)
        print(f"{search:17s} median {np.median(times):.2f} s (load {os.getloadavg()[0]:.1f}) pose "
              f"{np.round(found.pose, 3).tolist()} score {found.score:.3f} second {found.second_score:.3f} "
              f"scored {found.hypotheses:,}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
