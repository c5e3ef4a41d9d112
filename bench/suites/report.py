"""Render bench/results/results.json as the tables of BENCHMARKS.md:  python bench/suites/report.py bench/results/results.json"""

from __future__ import annotations

import json
import sys
from collections import defaultdict


def _f(v, fmt="{:.4f}"):
    return "-" if v is None else fmt.format(v)


def fine_table(rows):
    out = ["| data | method | err_r [deg] | err_t [m] | time [ms] | time / small_gicp GICP |", "|---|---|---|---|---|---|"]
    by = defaultdict(list)
    for r in rows:
        by[r["data"]].append(r)
    for data, rs in by.items():
        ref = next((r["time_s"] for r in rs if r["method"] == "small_gicp GICP" and r.get("time_s")), None)
        for r in rs:
            if r.get("error"):
                out.append(f"| {data} | {r['method']} | - | - | - | {r['error']} |")
                continue
            ratio = r["time_s"] / ref if ref and r.get("time_s") else None
            out.append(f"| {data} | {r['method']} | {_f(r.get('err_r_deg'), '{:.3f}')} | {_f(r.get('err_t'), '{:.4f}')} | "
                       f"{_f(r['time_s'] * 1e3, '{:.1f}')} | {_f(ratio, '{:.2f}x')} |")
    return out


def global_table(rows):
    out = ["| data | method | success rate | trusted (wrong and trusted) | poses | median time [s] | "
           "time / Open3D RANSAC | note |",
           "|---|---|---|---|---|---|---|---|"]
    by = defaultdict(list)
    for r in rows:
        by[r["data"]].append(r)
    for data, rs in by.items():
        ref = next((r["median_time_s"] for r in rs if r["method"] == "open3d FPFH+RANSAC"), None)
        for r in rs:
            if "success_rate" not in r:
                out.append(f"| {data} | {r['method']} | - | - | - | - | - | {r.get('error', '')} |")
                continue
            note = "source also scaled by a random factor in [0.05, 20]; the peers cannot estimate scale" \
                if r.get("unknown_scale") else (r.get("error") or "")
            ratio = r["median_time_s"] / ref if ref else None
            trust = f"{r['trusted_rate']:.0%} ({r['trusted_wrong']})" if "trusted_rate" in r else "not reported"
            out.append(f"| {data} | {r['method']} | {r['success_rate']:.0%} | {trust} | {r['poses']} | {r['median_time_s']:.3f} | "
                       f"{_f(ratio, '{:.2f}x')} | {note} |")
    return out


def simple_table(rows, cols):
    out = ["| " + " | ".join(c for c, _ in cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        out.append("| " + " | ".join(fn(r) for _, fn in cols) + " |")
    return out


def main(path: str) -> int:
    d = json.load(open(path))
    rows = d["rows"]
    parts = [f"Machine: {d['machine']['platform']}, Python {d['machine']['python']}, "
             f"{d['machine']['threads']} threads for every library. Command: `{d['command']}`.", ""]
    parts += ["### Fine registration (5 deg + 3 voxels off the reference)", ""] + fine_table(
        [r for r in rows if r["case"] == "fine"]) + [""]
    parts += ["### Global registration (random pose; success: err_r < 5 deg and err_t < 5 % of the extent)", ""] + \
        global_table([r for r in rows if r["case"] == "global"]) + [""]
    f = [r for r in rows if r["case"] == "filters"]
    if f:
        parts += ["### Filter chain", ""] + simple_table(f, [
            ("data", lambda r: r["data"]), ("method", lambda r: r["method"]),
            ("time [ms]", lambda r: _f(r["time_s"] * 1e3 if r.get("time_s") else None, "{:.1f}")),
            ("points out", lambda r: str(r.get("points_out"))), ("note", lambda r: r.get("error") or "")]) + [""]
    e = [r for r in rows if r["case"] == "eval"]
    if e:
        parts += ["### Trajectory evaluation", ""] + simple_table(e, [
            ("data", lambda r: r["data"]), ("method", lambda r: r["method"]),
            ("time [ms]", lambda r: _f(r["time_s"] * 1e3 if r.get("time_s") else None, "{:.1f}")),
            ("ATE RMSE [m]", lambda r: _f(r.get("ate_rmse_m"), "{:.6f}"))]) + [""]
    g = [r for r in rows if r["case"] == "georef"]
    if g:
        parts += ["### georef end to end", ""] + simple_table(g, [
            ("data", lambda r: r["data"]), ("time [s]", lambda r: _f(r.get("time_s"), "{:.2f}")),
            ("peak memory [MB]", lambda r: _f(r.get("peak_rss_mb"), "{:.0f}")),
            ("corrected RMSE [m]", lambda r: _f(r.get("corrected_rmse_m"), "{:.3f}")),
            ("improvement", lambda r: _f(r.get("improvement"), "{:.1f}x")), ("note", lambda r: r.get("error", ""))]) + [""]
    print("\n".join(parts))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else "bench/results/results.json"))
