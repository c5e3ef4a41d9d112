"""The evidence behind the scale climb (global_._climb): unknown scale, both scanner positions.

    PYTHONPATH=src python bench/diagnostics/scale_climb.py scores [--poses 20] [--pairs "bunny top2->bun000"]
    PYTHONPATH=src python bench/diagnostics/scale_climb.py starts [--poses 8] [--pairs "bunny top2->bun000,lidar"] [--starts=-1,0,2,6,8]

``scores``: every scale hypothesis evaluated (``scale_search="all"``), per pose the best candidate's
min(fitness, coverage) of each hypothesis in log-scale order, and which hypothesis the answer came from.
``starts``: the climb started at a forced hypothesis index instead of the prior's (-1: the prior's), the
right / trusted / trusted-wrong counts and how many hypotheses it evaluated. The poses are bench/suites/registration.py's.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # bench/: harness, peers, suites
from harness import pin_threads  # noqa: E402

pin_threads()

import numpy as np  # noqa: E402
from suites.registration import VIEWPOINTS, draw_scaled_pose, pairs  # noqa: E402

import mapfuse.registration.global_search as G  # noqa: E402
from mapfuse.core import transforms as tf
from mapfuse.registration import register_global  # noqa: E402


def poses(wanted: list[str], n: int):
    """(name, src, tgt, T_gt, extent, draws) of bench/suites/registration.py's pairs in ``wanted``, with its draws."""
    rng = np.random.default_rng(2026)  # bench/suites/registration.py's generator: drawn for every pair in its order
    for name, (src, tgt, T_gt, _, _) in pairs().items():
        extent = float(np.linalg.norm(tgt.max(0) - tgt.min(0)))
        draws = [draw_scaled_pose(rng, extent) for _ in range(n)]
        if name in wanted and name in VIEWPOINTS:
            yield name, src, tgt, T_gt, extent, draws


def solve(name, src, tgt, T_gt, extent, P, s, **overrides):
    vs, vt = VIEWPOINTS[name]
    S = tf.make_transform(scale=s)
    g = register_global(tf.apply(P, src) * s, tgt, source_viewpoint=tuple(tf.apply(S @ P, np.array([vs]))[0]),
                        target_viewpoint=vt, **overrides)
    e = tf.transform_errors(g.T_target_source @ S @ P, T_gt)
    return g, e["rotation_error_deg"] < 5.0 and e["translation_error"] < 0.05 * extent


def scores(args) -> None:
    seen = {}
    to_verify, verify = G._to_verify, G.verify

    def recording_to_verify(pool, *a, **k):
        seen["best"] = {}
        for c in pool:
            seen["best"][c.hypothesis] = max(seen["best"].get(c.hypothesis, 0.0), min(c.fitness, c.coverage))
        return to_verify(pool, *a, **k)

    def recording_verify(chosen, *a, **k):
        out = verify(chosen, *a, **k)
        seen["winner"] = out.candidate.hypothesis
        return out
    G._to_verify, G.verify = recording_to_verify, recording_verify
    for name, src, tgt, T_gt, extent, draws in poses(args.pairs.split(","), args.poses):
        for i, (P, s) in enumerate(draws):
            g, right = solve(name, src, tgt, T_gt, extent, P, s, scale_search="all")
            hyps = sorted(seen["best"])
            print(f"{name} pose {i} {'RIGHT' if right else 'WRONG'} trusted={g.trustworthy} "
                  f"winner={hyps.index(seen['winner'])} scores={[round(seen['best'][h], 2) for h in hyps]}", flush=True)


def starts(args) -> None:
    forced = {}
    visited: list[int] = []
    climb = G._climb

    def forced_climb(evaluate, n, start, *rest):
        def counted(k):
            visited.append(k)
            return evaluate(k)
        return climb(counted, n, start if forced["start"] < 0 else forced["start"], *rest)
    G._climb = forced_climb
    for name, src, tgt, T_gt, extent, draws in poses(args.pairs.split(","), args.poses):
        for start in (int(x) for x in args.starts.split(",")):
            forced["start"] = start
            right = trusted = wrong = 0
            counts = []
            for P, s in draws:
                visited.clear()
                g, ok = solve(name, src, tgt, T_gt, extent, P, s)
                right += ok
                trusted += g.trustworthy
                wrong += g.trustworthy and not ok
                counts.append(len(visited))
            print(f"{name} start {start}: right {right}/{len(draws)}, trusted {trusted}, trusted and wrong {wrong}, "
                  f"hypotheses evaluated {np.mean(counts):.1f}", flush=True)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("what", choices=["scores", "starts"])
    ap.add_argument("--poses", type=int, default=None)
    ap.add_argument("--pairs", default=None)
    ap.add_argument("--starts", default="0,2,-1,6,8")
    args = ap.parse_args()
    args.poses = args.poses or (20 if args.what == "scores" else 8)
    args.pairs = args.pairs or ("bunny top2->bun000" if args.what == "scores" else "bunny top2->bun000,lidar")
    (scores if args.what == "scores" else starts)(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
