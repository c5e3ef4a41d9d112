"""Corner recovery in the planar mode on the ACES laser log: relation error (Freiburg metric, the
hand-verified aces.relations) of the wheel-odometry chain and of the chain corrected by the corner rule,
over 60 scans around each 90 deg corridor turn.

    PYTHONPATH=src python bench/diagnostics/vo_planar_corner.py [--data ../shared/data] [--collapse-ratio 0.7]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from mapfuse.eval.relations import read_relations, relation_errors
from mapfuse.mapping.sources.sequences import read_carmen
from mapfuse.vo.config import CornerConfig, PlanarCornerConfig
from mapfuse.vo.planar_corner import planar_corner_recovery


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(Path(__file__).resolve().parents[3] / "shared" / "data"))
    ap.add_argument("--collapse-ratio", type=float, default=PlanarCornerConfig().corner.collapse_ratio)
    ap.add_argument("--prior-sigma", type=float, default=PlanarCornerConfig().prior_translation_sigma_m)
    args = ap.parse_args()
    d = Path(args.data) / "laser2d_radish_freiburg_slam_eval"
    log = read_carmen(d / "aces.clf.bz2")
    rel = read_relations(d / "aces.relations")
    heading = np.unwrap(log.odometry[:, 2])
    turn_idx = np.flatnonzero(np.abs(heading[20:] - heading[:-20]) > np.radians(80))
    turns = [i for k, i in enumerate(turn_idx) if k == 0 or i - turn_idx[k - 1] > 100]
    cfg = PlanarCornerConfig(prior_translation_sigma_m=args.prior_sigma,
                             corner=CornerConfig(collapse_ratio=args.collapse_ratio))
    errs = {"odometry": ([], []), "corrected": ([], [])}
    flagged = used = scans = 0
    t0 = time.perf_counter()
    for t in turns:
        lo, hi = t - 10, t + 50
        res = planar_corner_recovery(log, lo, hi, cfg)
        flagged += int(res.decision.flagged.sum())
        used += res.decision.source.count("fallback")
        scans += hi - lo
        inside = (rel[:, 0] >= res.stamps[0]) & (rel[:, 1] <= res.stamps[-1])
        if not inside.any():  # a turn the hand-verified relations do not cover
            continue
        for name, corrected in (("odometry", False), ("corrected", True)):
            t_err, r_err = relation_errors(res.trajectory(corrected), rel[inside])
            errs[name][0].extend(t_err)
            errs[name][1].extend(r_err)
    seconds = time.perf_counter() - t0
    print(f"{len(turns)} turns, {scans} scans, {flagged} flagged, ICP motion used at {used}; "
          f"{len(errs['odometry'][0])} relations; {seconds:.1f} s (load {os.getloadavg()[0]:.1f})")
    for name, (t, r) in errs.items():
        print(f"  {name:9s} translation {100 * np.mean(t):.2f} cm, rotation {np.mean(r):.3f} deg")


if __name__ == "__main__":
    main()
