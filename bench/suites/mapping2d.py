"""Bench: map every Freiburg 2D laser log with `mapfuse map` and its defaults (one config for all).

Per log: the relation error where the log has relations (aces), the map-quality check (scan points in cells
other scans saw through; no ground truth needed), loops accepted / refused as inconsistent / removed after
the optimisation, and the time per scan. Run from the repository root:
  PYTHONPATH=src python bench/suites/mapping2d.py [--logs aces intel fr079 mit-csail fr-clinic]
      [--out /tmp/mapfuse_bench_mapping]
Prints one line per log, then a markdown table; writes OUT/<log>/ (the full results folder), OUT/summary.json
(every metric) and bench/results/mapping2d.json (per log: relation errors, time per scan, loops, quality verdict).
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
LOGS = {"aces": "aces.clf.bz2", "intel": "intel.clf.bz2", "fr079": "fr079.clf.bz2", "mit-csail": "mit-csail.clf.bz2",
        "fr-clinic": "fr-clinic_robotlaser.clf.bz2"}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--logs", nargs="+", default=list(LOGS))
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
        cmd = ["map", str(DATA / LOGS[name]), "-o", str(out), "--no-progress", "--overwrite"]
        if (DATA / f"{name}.relations").is_file():
            cmd += ["--relations", str(DATA / f"{name}.relations")]
        load0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        rc = cli(cmd)
        wall = time.perf_counter() - t0
        # rc 3: mapped, but the map-quality check calls the map broken (the results are written all the same)
        m = json.loads((out / "metrics.json").read_text()) if rc in (0, 3) and (out / "metrics.json").is_file() else {}
        entry = {"rc": rc, "wall_s": wall, "load_before": load0, "load_after": os.getloadavg()[0],
                 "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, **m}
        summary[name] = entry
        line = f"{name}: rc {rc} wall {wall:.1f} s load {load0:.1f}"
        if m:
            q = m.get("map_quality") or {}
            line += (f" quality {q.get('conflict_fraction')} / {q.get('worst_window_conflict_fraction')}"
                     f"{' POOR' if q.get('poor') else ''}")
            line += (f" scans {m['scans']} kf {m['keyframes']} loops {m['loops']['accepted']}/{m['loops']['candidates']}"
                     f" per scan median {m['time_per_scan']['median_ms']:.2f} ms p95 {m['time_per_scan']['p95_ms']:.2f}"
                     f" max local map {m['max_local_map_points']} pts")
            for k, r in m.get("relations", {}).items():
                line += (f"\n  {k:15s} trans {r['translation']['mean_m']:.4f} +- {r['translation']['std_m']:.4f} m"
                         f"  rot {r['rotation']['mean_deg']:.3f} +- {r['rotation']['std_deg']:.3f} deg")
        print(line, flush=True)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "summary.json").write_text(json.dumps(summary, indent=2))
    print(table(summary))
    results = REPO / "bench" / "results"
    results.mkdir(parents=True, exist_ok=True)
    (results / "mapping2d.json").write_text(json.dumps({name: compact(m) for name, m in summary.items()}, indent=2))
    return 0


def compact(m: dict) -> dict:
    """The bench's per-log record: what BENCHMARKS.md quotes."""
    if not m.get("scans"):
        return {"rc": m["rc"]}
    q = m.get("map_quality") or {}
    rel = {k: {"matched": r["matched"], "translation_mean_m": r["translation"]["mean_m"],
               "translation_std_m": r["translation"]["std_m"], "rotation_mean_deg": r["rotation"]["mean_deg"],
               "rotation_std_deg": r["rotation"]["std_deg"]} for k, r in (m.get("relations") or {}).items()}
    lp = m["loops"]
    return {"rc": m["rc"], "scans": m["scans"], "laser": m["laser"], "keyframes": m["keyframes"],
            "relations": rel or None,
            "time_per_scan_ms": {"median": m["time_per_scan"]["median_ms"], "p95": m["time_per_scan"]["p95_ms"]},
            "wall_s": round(m["wall_s"], 2), "time_s": m.get("time_s"), "load_before": m["load_before"],
            "loops": {"candidates": lp["candidates"], "accepted": lp["accepted"],
                      "refused_inconsistent": lp.get("refused_inconsistent", 0),
                      "removed_after_optimisation": lp.get("removed_after_optimisation", 0)},
            "map_quality": {k: q.get(k) for k in ("conflict_fraction", "worst_window_conflict_fraction",
                                                  "worst_window_scans", "poor", "warning")},
            "events": m.get("events")}


def table(summary: dict) -> str:
    rows = ["| log | scans (beams) | relation error (loop closure) | map quality: conflict fraction / worst window "
            "| verdict | loops accepted / refused inconsistent / removed after opt. / candidates | ms per scan "
            "(median) | wall s |", "|---|---|---|---|---|---|---|---|"]
    for name, m in summary.items():
        if not m.get("scans"):
            rows.append(f"| {name} | failed (rc {m['rc']}) | | | | | | |")
            continue
        rel = (m.get("relations") or {}).get("loop_closure")
        rel_s = (f"{rel['translation']['mean_m']:.4f} +- {rel['translation']['std_m']:.4f} m, "
                 f"{rel['rotation']['mean_deg']:.3f} deg" if rel else "no relations")
        q, lp = m.get("map_quality") or {}, m["loops"]
        rows.append(f"| {name} | {m['scans']} ({m['laser']['beams']}) | {rel_s} | "
                    f"{q.get('conflict_fraction', float('nan')):.4f} / "
                    f"{q.get('worst_window_conflict_fraction', float('nan')):.4f} | "
                    f"{'POOR' if q.get('poor') else 'ok'} | {lp['accepted']} / {lp.get('refused_inconsistent', 0)} / "
                    f"{lp.get('removed_after_optimisation', 0)} / {lp['candidates']} | "
                    f"{m['time_per_scan']['median_ms']:.2f} | {m['wall_s']:.0f} |")
    return "\n".join(rows)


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
