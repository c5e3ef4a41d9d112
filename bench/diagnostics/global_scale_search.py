"""Unknown scale without sensor positions: the scale climb against every hypothesis, pose by pose.

    PYTHONPATH=src python bench/diagnostics/global_scale_search.py [--poses 20] [--pairs "bunny bun090->bun000,lidar"]

bench/suites/registration.py's pairs and poses (scales in [0.05, 20]) plus two side pairs 90 deg apart (bun090 / bun270 ->
bun000, low overlap), each pose solved with ``scale_search="all"`` (hypotheses nearest the prior first, stopping
at a decisive one) and ``"climb"`` in turn. Printed per pair and search: right (< 5 deg, < 5 % of the extent),
trusted, trusted and wrong, hypotheses evaluated (mean) and the median wall time of one call.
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
from suites.registration import DATA, bunny_pose, draw_scaled_pose, pairs  # noqa: E402

from mapfuse.core import transforms as tf
from mapfuse.io import read_cloud  # noqa: E402
from mapfuse.registration import register_global  # noqa: E402


def all_pairs() -> dict:
    b = DATA / "stanford_bunny_scans/data"
    T0 = tf.invert(bunny_pose("bun000.ply"))
    out = pairs()
    for name in ("bun090.ply", "bun270.ply"):
        out[f"bunny {name[:-4]}->bun000"] = (read_cloud(b / name).points, read_cloud(b / "bun000.ply").points,
                                            T0 @ bunny_pose(name), 0.002, 0.01)
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--poses", type=int, default=20)
    ap.add_argument("--pairs", default="", help="comma-separated pair names (default: all)")
    args = ap.parse_args()
    wanted = [p for p in args.pairs.split(",") if p]
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores, {args.poses} poses")
    rng = np.random.default_rng(2026)  # bench/suites/registration.py's generator, drawn for every pair in its order
    for name, (src, tgt, T_gt, _, _) in all_pairs().items():
        extent = float(np.linalg.norm(tgt.max(0) - tgt.min(0)))
        draws = [draw_scaled_pose(rng, extent) for _ in range(args.poses)]
        if wanted and name not in wanted:
            continue
        stats = {s: {"right": 0, "trusted": 0, "wrong": 0, "hyps": [], "wall": []} for s in ("all", "climb")}
        for P, s in draws:
            for search, st in stats.items():  # interleaved: both searches see the same pose in turn
                w0 = time.perf_counter()
                g = register_global(tf.apply(P, src) * s, tgt, scale_search=search)
                st["wall"].append(time.perf_counter() - w0)
                e = tf.transform_errors(g.T_target_source @ tf.make_transform(scale=s) @ P, T_gt)
                right = e["rotation_error_deg"] < 5.0 and e["translation_error"] < 0.05 * extent
                st["right"] += right
                st["trusted"] += g.trustworthy
                st["wrong"] += g.trustworthy and not right
                st["hyps"].append(len({h["scale_hypothesis"] for h in g.scale_hypotheses}))
        for search, st in stats.items():
            print(f"{name}, {search}: right {st['right']}/{len(draws)}, trusted {st['trusted']}, trusted and wrong "
                  f"{st['wrong']}, hypotheses {np.mean(st['hyps']):.1f}, median {np.median(st['wall']):.2f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
