"""Bench: map the whole ACES log (and the other Radish logs) with `mapfuse map`; relation metric and timings.

Run from the repository root:
  PYTHONPATH=src python bench/suites/mapping_aces.py [--logs aces intel fr079 mit-csail] [--out /tmp/mapfuse_bench_mapping]
Prints one line per log and writes OUT/<log>/ (the full results folder) and OUT/summary.json.
Timings depend on machine load: the script records `os.getloadavg()` next to them.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
DATA = Path(os.environ.get("MAPFUSE_DATA", REPO.parent / "shared" / "data")) / "laser2d_radish_freiburg_slam_eval"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--logs", nargs="+", default=["aces"])
    ap.add_argument("--out", default="/tmp/mapfuse_bench_mapping")
    ap.add_argument("--split-only", action="store_true",
                    help="no mapping: split the relation errors of OUT/aces by span (short < 5 s, long)")
    args = ap.parse_args()
    if args.split_only:
        return split_relations(Path(args.out) / "aces")
    from mapfuse.cli.main import main as cli

    summary = {}
    for name in args.logs:
        out = Path(args.out) / name
        cmd = ["map", str(DATA / f"{name}.clf.bz2"), "-o", str(out), "--no-progress"]
        if (DATA / f"{name}.relations").is_file():
            cmd += ["--relations", str(DATA / f"{name}.relations")]
        load0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        rc = cli(cmd)
        wall = time.perf_counter() - t0
        m = json.loads((out / "metrics.json").read_text()) if rc == 0 else {}
        entry = {"rc": rc, "wall_s": wall, "load_before": load0, "load_after": os.getloadavg()[0],
                 "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, **m}
        summary[name] = entry
        line = f"{name}: rc {rc} wall {wall:.1f} s load {load0:.1f}"
        if m:
            line += (f" scans {m['scans']} kf {m['keyframes']} loops {m['loops']['accepted']}/{m['loops']['candidates']}"
                     f" per scan median {m['time_per_scan']['median_ms']:.2f} ms p95 {m['time_per_scan']['p95_ms']:.2f}"
                     f" max local map {m['max_local_map_points']} pts")
            for k, r in m.get("relations", {}).items():
                line += (f"\n  {k:15s} trans {r['translation']['mean_m']:.4f} +- {r['translation']['std_m']:.4f} m"
                         f"  rot {r['rotation']['mean_deg']:.3f} +- {r['rotation']['std_deg']:.3f} deg")
        print(line, flush=True)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "summary.json").write_text(json.dumps(summary, indent=2))
    return 0


def split_relations(out: Path, short_s: float = 5.0) -> int:
    """Relation errors of the written trajectories, split into short relations and revisits."""
    import numpy as np

    from mapfuse.eval.relations import read_relations, relation_errors
    from mapfuse.io import read_trajectory

    rel = read_relations(DATA / "aces.relations")
    short = rel[:, 1] - rel[:, 0] < short_s
    for name in ("trajectory_odometry.tum", "trajectory.tum"):
        t, r = relation_errors(read_trajectory(out / name), rel)
        print(f"{name:26s} short ({short.sum()}): {t[short].mean():.4f} m {r[short].mean():.3f} deg | "
              f"long ({(~short).sum()}): {t[~short].mean():.4f} m {r[~short].mean():.3f} deg")
    return 0


if __name__ == "__main__":
    sys.exit(main())
