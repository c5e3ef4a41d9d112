"""Global registration with the scanners' positions and an unknown scale: success over random poses.

    PYTHONPATH=src python bench/suites/global_viewpoints_scale.py [--poses 20] [--pairs "bunny top2->bun000,lidar"]
    PYTHONPATH=/path/to/other/src python bench/suites/global_viewpoints_scale.py ...   # the same for another checkout

The poses and scales are those of bench/suites/registration.py's global case (same generator, same draws per pair), so the
rows match its "mapfuse (unknown scale, viewpoints)" rows; success as there (rotation < 5 deg, translation
< 5 % of the target's extent). Also printed: trusted, trusted and wrong, the largest scale error of a
trusted answer (issue 10 item 7: within 1 %), and the median wall and process CPU time of one call.
``--evidence`` prints, per pose, the GlobalEvidence the trust checks read (how the thresholds were measured);
``--only 24,26`` runs just those poses of the ``--poses`` draws (numbered as in the full run).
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
from suites.registration import VIEWPOINTS, draw_scaled_pose, pairs  # noqa: E402

from mapfuse.core import transforms as tf
from mapfuse.registration import register_global  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--poses", type=int, default=20)
    ap.add_argument("--pairs", default=",".join(VIEWPOINTS), help="comma-separated names of bench/suites/registration.py's pairs")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a GlobalConfig override for ablations, e.g. --set verify_full_hypotheses=9")
    ap.add_argument("--verbose", action="store_true", help="one line per pose that is not a success")
    ap.add_argument("--only", default="", help="comma-separated pose indices to run (diagnosis)")
    ap.add_argument("--evidence", action="store_true",
                    help="one line per pose with the trust checks' evidence (GlobalEvidence) and whether it is right")
    args = ap.parse_args()
    overrides = {k: eval(v) for k, v in (a.split("=", 1) for a in args.set)}  # noqa: S307 (numbers from the command line)
    wanted = args.pairs.split(",")
    seen = []
    if args.evidence:  # the evidence the trust checks read, recorded as they read it
        from mapfuse.registration import global_search as global_

        def recording(checks, evidence, cfg, _first=global_.first_failure):
            seen.append(evidence)
            return _first(checks, evidence, cfg)
        global_.first_failure = recording
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores, {args.poses} poses")
    rng = np.random.default_rng(2026)  # bench/suites/registration.py's generator: drawn for every pair in its order
    for name, (src, tgt, T_gt, _, _) in pairs().items():
        extent = float(np.linalg.norm(tgt.max(0) - tgt.min(0)))
        draws = []
        for _ in range(args.poses):
            draws.append(draw_scaled_pose(rng, extent))
        if name not in wanted or name not in VIEWPOINTS:
            continue
        vs, vt = VIEWPOINTS[name]
        ok = trusted = wrong = 0
        walls, cpus, scale_errors = [], [], []
        indices = [int(i) for i in args.only.split(",")] if args.only else list(range(len(draws)))
        draws = [draws[i] for i in indices]
        for index, (P, s) in zip(indices, draws):
            S = tf.make_transform(scale=s)
            w0, c0 = time.perf_counter(), time.process_time()
            g = register_global(tf.apply(P, src) * s, tgt, source_viewpoint=tuple(tf.apply(S @ P, np.array([vs]))[0]),
                                target_viewpoint=vt, **overrides)
            walls.append(time.perf_counter() - w0)
            cpus.append(time.process_time() - c0)
            e = tf.transform_errors(g.T_target_source @ S @ P, T_gt)
            right = e["rotation_error_deg"] < 5.0 and e["translation_error"] < 0.05 * extent
            ok += right
            if args.verbose and not right:
                print(f"  pose {index}: {e['rotation_error_deg']:.1f} deg, trusted {g.trustworthy}: {g.reason}")
            if args.evidence and seen:
                ev = seen[-1]
                fields = " ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in vars(ev).items()
                                  if k not in ("oriented", "full_graph", "scale"))
                print(f"  pose {index} {'RIGHT' if right else 'WRONG'} trusted={g.trustworthy} "
                      f"rot={e['rotation_error_deg']:.1f} scale_err={e['scale_error']:.3f} {fields}", flush=True)
            trusted += g.trustworthy
            wrong += g.trustworthy and not right
            if g.trustworthy:
                scale_errors.append(e["scale_error"])
        n = len(draws)
        print(f"{name}: success {ok}/{n}, trusted {trusted}/{n}, trusted and wrong {wrong}, largest trusted scale "
              f"error {max(scale_errors, default=0.0):.4f}; median {np.median(walls):.2f} s (cpu {np.median(cpus):.2f} s)",
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
