"""Bench: peak memory of `mapfuse map` against the log length (issue 11: bounded by the local map).

Run from the repository root:
  PYTHONPATH=src python bench/suites/mapping_memory.py [--log intel] [--scans 1000 4000 13631] [--loops]
Each length runs in its own process (`mapfuse map LOG --max-scans N`), so each peak RSS is that run's
alone; prints one line per length with the local map's peak size and the keyframe store.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
DATA = Path(os.environ.get("MAPFUSE_DATA", REPO.parent / "shared" / "data")) / "laser2d_radish_freiburg_slam_eval"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--log", default="intel")
    ap.add_argument("--scans", nargs="+", type=int, default=[1000, 4000, 13631])
    ap.add_argument("--loops", action="store_true", help="with loop closure (default: odometry only)")
    args = ap.parse_args()
    env = {**os.environ, "PYTHONPATH": str(REPO / "src")}
    rows = []
    for n in args.scans:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "out"
            cmd = [sys.executable, "-m", "mapfuse.cli.main", "map", str(DATA / f"{args.log}.clf.bz2"), "-o", str(out),
                   "--max-scans", str(n), "--no-progress"] + ([] if args.loops else ["--no-loops"])
            before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
            rc = subprocess.run(cmd, env=env, capture_output=True, text=True).returncode
            rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
            m = json.loads((out / "metrics.json").read_text()) if rc == 0 else {}
        # ru_maxrss of children is the largest child so far: lengths run in increasing order
        row = {"scans": n, "rc": rc, "peak_rss_mb": rss / 1024, "grew": rss > before, "load": os.getloadavg()[0],
               "keyframes": m.get("keyframes"), "max_local_map_points": m.get("max_local_map_points"),
               "keyframe_scans_mb": m.get("keyframe_scans_mb")}
        rows.append(row)
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
