"""Margins of the low-overlap trust evidence, from bench/diagnostics/low_overlap_evidence.py's JSON lines: the range of
each number over right answers, and for wrong answers how many pass each check of the stable path
(trust.low_overlap_admitted) and the closest of those that fail it.

    python bench/diagnostics/low_overlap_evidence.py ... > ev.jsonl; python bench/diagnostics/low_overlap_margins.py ev.jsonl [...]
"""

from __future__ import annotations

import json
import sys

from mapfuse.registration.config import GlobalConfig


def main(paths: list[str]) -> int:
    rows = [json.loads(line) for p in paths for line in open(p) if line.startswith("{")]
    cfg = GlobalConfig()
    right = [r for r in rows if r["ok"]]
    wrong = [r for r in rows if not r["ok"]]
    print(f"{len(rows)} answers: {len(right)} right ({sum(r['trusted'] for r in right)} trusted), {len(wrong)} wrong "
          f"({sum(r['trusted'] for r in wrong)} trusted)")
    measured = [r for r in right if r["st_deg"] is not None]
    for key in ("rmse_v", "st_deg", "st_vox", "ov", "cons", "con", "amb"):
        vals = [r[key] for r in measured]
        if vals:
            print(f"right, stability measured ({len(vals)}): {key} {min(vals)} .. {max(vals)}")
    checks = {
        "rmse": lambda r: r["rmse_v"] <= cfg.max_low_overlap_rmse,
        "stable": lambda r: r["st_deg"] is not None and r["st_deg"] <= cfg.max_stability_deg
        and r["st_vox"] <= cfg.max_stability_voxels,
        "consensus": lambda r: r["cons"] >= cfg.min_low_overlap_consensus,
        "ambiguity": lambda r: r["amb"] <= cfg.max_low_overlap_ambiguity,
    }
    for name, ok in checks.items():
        passing = [r for r in wrong if ok(r)]
        print(f"wrong passing {name}: {len(passing)}")
    for a, b in (("rmse", "stable"), ("rmse", "ambiguity"), ("stable", "ambiguity")):
        both = [r for r in wrong if checks[a](r) and checks[b](r)]
        print(f"wrong passing {a} and {b}: {len(both)}", [(r['case'], r['k']) for r in both])
    every = [r for r in wrong if all(ok(r) for ok in checks.values())]
    print(f"wrong passing every check: {len(every)}")
    st = [r for r in wrong if checks["stable"](r)]
    if st:
        print("stable wrong answers, smallest inlier RMSE:", min(r["rmse_v"] for r in st))
    low = [r for r in wrong if checks["rmse"](r) and r["st_deg"] is not None]
    if low:
        print("wrong answers within the RMSE, least unstable:",
              min((max(r["st_deg"] / cfg.max_stability_deg, r["st_vox"] / cfg.max_stability_voxels), r["st_deg"],
                   r["st_vox"]) for r in low))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
