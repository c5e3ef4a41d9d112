"""Bench: ACES 2D mapping ablations: the odometry once (cached), then loop search + optimisation per variant.

Run from the repository root:
  PYTHONPATH=src python bench/diagnostics/mapping2d_ablation.py [--set loops2d.max_rmse=0.05 ...] [--variant NAME ...]
Each --set is a dotted MapConfig key; prints the relation error (all / short < 5 s / long) with and
without loops and the loop candidates' refusal reasons. The odometry is cached in --cache (pickle) keyed
by the odometry config, so variants of the loop / graph stages cost only their own time.
"""

from __future__ import annotations

import argparse
import collections
import hashlib
import json
import os
import pickle
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
DATA = Path(os.environ.get("MAPFUSE_DATA", REPO.parent / "shared" / "data")) / "laser2d_radish_freiburg_slam_eval"


def parse_value(v: str):
    try:
        return json.loads(v)
    except json.JSONDecodeError:
        return v


def nested(sets: list[str]) -> dict:
    out: dict = {}
    for s in sets:
        key, v = s.split("=", 1)
        d = out
        parts = key.split(".")
        for p in parts[:-1]:
            d = d.setdefault(p, {})
        d[parts[-1]] = parse_value(v)
    return out


def relation_split(stamps, poses, rel, short_s=5.0):
    from mapfuse.core.se2 import planar_to_se3
    from mapfuse.core.trajectory import Trajectory
    from mapfuse.eval.relations import relation_errors

    t, r = relation_errors(Trajectory(stamps, planar_to_se3(poses)), rel)
    short = rel[:, 1] - rel[:, 0] < short_s
    return {"all": (t.mean(), t.std(), r.mean(), r.std()), "short": (t[short].mean(), r[short].mean()),
            "long": (t[~short].mean(), r[~short].mean())}


def fmt(s) -> str:
    a = s["all"]
    return (f"all {a[0]:.4f} +- {a[1]:.4f} m {a[2]:.3f} +- {a[3]:.3f} deg | short {s['short'][0]:.4f} m "
            f"{s['short'][1]:.3f} deg | long {s['long'][0]:.4f} m {s['long'][1]:.3f} deg")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--log", default="aces")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--cache", default="/tmp/mapfuse_ablation_cache")
    ap.add_argument("--offset", type=float, default=None,
                    help="interpolate the odometry at the stamps shifted by this (s) before the odometry too")
    ap.add_argument("--save", help="write the (N, 3) loop-closed and odometry-only poses to this .npz")
    ap.add_argument("--beams", choices=["carmen", "span", "centred"], default="carmen",
                    help="beam angle convention: -90 + i deg (carmen), spanning -90..90 (span), -89.5 + i (centred)")
    args = ap.parse_args()
    if args.beams != "carmen":
        from mapfuse.mapping.sources import sequences

        def angles(self, kind=args.beams):
            n = self.ranges.shape[1]
            if kind == "span":
                return np.linspace(-np.pi / 2, np.pi / 2, n)
            step = np.pi / n
            return -np.pi / 2 + step / 2 + np.arange(n) * step

        sequences.LaserLog.beam_angles = property(angles)
    from mapfuse.eval.relations import read_relations
    from mapfuse.mapping.config import MapConfig, from_dict, to_dict
    from mapfuse.mapping.planar import mapper as mapper2d
    from mapfuse.mapping.planar.odometry import run_odometry2d
    from mapfuse.mapping.sources.sequences import read_carmen

    cfg = from_dict(MapConfig, nested(args.set))
    log_, at_stamp, offset_events = mapper2d.time_aligned_log(read_carmen(DATA / f"{args.log}.clf.bz2"), cfg)
    if args.offset is not None:
        import dataclasses

        from mapfuse.mapping.planar.scan_time_odometry import odometry_at_scan_stamps

        raw = read_carmen(DATA / f"{args.log}.clf.bz2")
        shifted, at_stamp = odometry_at_scan_stamps(dataclasses.replace(raw, stamps=raw.stamps + args.offset),
                                                    cfg.odometry2d.odometry_max_gap_s, return_mask=True)
        log_ = dataclasses.replace(log_, odometry=shifted)
    n_interp = int(at_stamp.sum())
    rel = read_relations(DATA / f"{args.log}.relations")
    key = hashlib.sha1((json.dumps(to_dict(cfg.odometry2d), sort_keys=True) + "prior-at-stamp-offset").encode()).hexdigest()[:12]
    cache = Path(args.cache) / f"{args.log}_{args.beams}_{key}_{args.offset}.pkl"
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    cached = cache.is_file()
    if cached:
        odo = pickle.loads(cache.read_bytes())
    else:
        odo = run_odometry2d(log_, cfg.odometry2d, None, at_stamp)
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_bytes(pickle.dumps(odo))
    t1 = time.perf_counter()
    res = mapper2d.map_from_odometry(log_, odo, cfg)
    t2 = time.perf_counter()
    reasons = collections.Counter(c.reason for c in res.loops)
    print(f"sets {args.set} load {load0:.1f} odometry {t1 - t0:.1f} s (cached: {cached}) "
          f"loops+graph {t2 - t1:.1f} s {dict(res.timings_s)}")
    print(f"  odometry at scan stamps: {n_interp} of {len(log_)} scans; events {odo.events} {offset_events}")
    print(f"  loops {reasons.get('accepted', 0)}/{len(res.loops)} {dict(reasons)}")
    print(f"  odometry   {fmt(relation_split(log_.stamps, res.odometry_poses, rel))}")
    print(f"  with loops {fmt(relation_split(log_.stamps, res.poses, rel))}")
    if args.save:
        np.savez(args.save, poses=res.poses, odometry=res.odometry_poses, stamps=log_.stamps)
    return 0


if __name__ == "__main__":
    sys.exit(main())
