"""`mapfuse localize --map prior.ply LOG -o OUT`: track a 2D laser log in a prior map.

Examples:
  mapfuse map aces.clf.bz2 -o out/aces --max-scans 1500
  mapfuse localize --map out/aces/map.ply aces.clf.bz2 --max-scans 1500 --initial 0 0 -1.5708 -o out/loc
  mapfuse localize --map out/aces/map.ply aces.clf.bz2 --initial 0.5 0.3 -1.4 --search-radius 1.5 -o out/loc
  mapfuse localize --map out/aces/map.ply aces.clf.bz2 -o out/loc   (first pose searched over the whole map)
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mapfuse.cli.common import load_yaml, status, write_json
from mapfuse.errors import InputError


def add_parser(sub) -> None:
    p = sub.add_parser("localize", help="track a 2D laser log in a prior map (the thesis's localisation mode)",
                       description=__doc__)
    p.add_argument("scans", help="a CARMEN log (.clf, optionally .gz / .bz2)")
    p.add_argument("--map", required=True, help="prior map cloud (its x, y are used), e.g. map.ply of `mapfuse map`")
    p.add_argument("--initial", nargs=3, type=float, metavar=("X", "Y", "YAW"),
                   help="pose of the first scan in the map (yaw in rad); without it the first pose is searched "
                   "over the whole map (an error when the map does not say it unambiguously)")
    p.add_argument("--search-radius", type=float, default=0.0,
                   help="search the first pose this far around --initial (m) before tracking")
    p.add_argument("--max-scans", type=int, help="localise only the first N scans (default: all)")
    p.add_argument("--config", help="YAML with Odometry2DConfig keys")
    p.add_argument("-o", "--output", required=True, help="results folder")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier run in the output folder")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from mapfuse.io import read_cloud
    from mapfuse.io.outputs import OutputSet
    from mapfuse.mapping.config import Odometry2DConfig, from_dict
    from mapfuse.mapping.localize2d import localize_log
    from mapfuse.mapping.sequences import read_carmen

    inputs = [args.scans, args.map, args.config]
    OutputSet(args.output, inputs=inputs, overwrite=args.overwrite).check()  # before any work
    cfg = from_dict(Odometry2DConfig, load_yaml(args.config))
    log_ = read_carmen(args.scans)
    if args.max_scans:
        if args.max_scans < 1:
            raise InputError("--max-scans must be positive")
        log_ = log_.subset(slice(0, args.max_scans))
    prior = read_cloud(args.map)
    if args.initial is None and args.search_radius:
        raise InputError("--search-radius searches around --initial; without --initial the whole map is searched")
    res = localize_log(log_, prior.points[:, :2], cfg, None if args.initial is None else np.array(args.initial),
                       args.search_radius)
    out = Path(args.output)
    with OutputSet(out, inputs=inputs, overwrite=args.overwrite) as tmp:
        _write(tmp, args, log_, res, cfg)
    status(f"{len(log_)} scans localised, median inlier fraction {float(np.median(res.inlier_fraction)):.2f}, "
           f"{res.events['registration_failed']} failed; wrote {out}")
    return 0


def _write(out: Path, args, log_, res, cfg) -> None:
    import numpy as np

    from mapfuse.io.trajectories import write_trajectory
    from mapfuse.mapping.config import to_dict
    from mapfuse.mapping.outputs import time_stats
    from mapfuse.mapping.planar_icp import planar_to_se3
    from mapfuse.trajectory import Trajectory

    write_trajectory(out / "trajectory.tum", Trajectory(log_.stamps, planar_to_se3(res.poses)), "tum")
    metrics = {"scans": len(log_), "time_per_scan": time_stats(res.times_s), "events": res.events,
               "inlier_fraction": {"median": float(np.median(res.inlier_fraction)),
                                   "min": float(res.inlier_fraction.min())},
               "initial_search": res.initial_search}
    write_json(out / "metrics.json", metrics)
    write_json(out / "config.json", {"input": args.scans, "map": args.map, "initial": args.initial,
                                     "search_radius": args.search_radius, **to_dict(cfg)})
