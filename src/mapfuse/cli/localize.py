"""`mapfuse localize --map prior.ply SCANS -o OUT`: track a 2D laser log or a 3D scan sequence in a prior map.

SCANS is a CARMEN log (2D) or what `mapfuse map` reads in 3D: a folder or glob of clouds (KITTI .bin, PCD,
PLY, LAS/LAZ, NPY), an RGB-D folder (with --intrinsics and --depth-scale), a EuRoC mav0 folder, or stereo
pairs as --left GLOB --right GLOB --calib FILE. In 3D the first pose comes
from global registration against the whole map (refused when not trusted); --initial X Y Z QX QY QZ QW
(the sensor's pose in the map, as a TUM line) is one more start. Then each scan is tracked against the
fixed map; a failed registration is bridged by the constant-velocity prediction and counted.

Examples:
  mapfuse map aces.clf.bz2 -o out/aces --max-scans 1500
  mapfuse localize --map out/aces/map.ply aces.clf.bz2 --max-scans 1500 --initial 0 0 -1.5708 -o out/loc
  mapfuse localize --map out/aces/map.ply aces.clf.bz2 --initial 0.5 0.3 -1.4 --search-radius 1.5 -o out/loc
  mapfuse localize --map out/aces/map.ply aces.clf.bz2 -o out/loc   (first pose searched over the whole map)
  mapfuse map 'scans/*.pcd' -o out/lidar && mapfuse localize --map out/lidar/map.ply 'later/*.pcd' -o out/loc3d
  mapfuse localize --map out/lidar/map.ply later/ --initial 1.0 0.5 0 0 0 0.7071 0.7071 -o out/loc3d
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mapfuse.cli.common import (  # 0 / -1 ran on everything
    add_camera_inputs,
    load_yaml,
    nonnegative_float,
    positive_int,
    progress_disable,
    status,
    write_json,
)
from mapfuse.core.errors import InputError

LOCALIZE_3D_SECTIONS = ("odometry3d", "localize3d", "rgbd", "scans3d", "stereo3d")


def add_parser(sub) -> None:
    p = sub.add_parser("localize", help="track a 2D laser log or 3D scans in a fixed prior map (localisation "
                       "mode)", description=__doc__)
    p.add_argument("scans", nargs="?", help="a CARMEN log (.clf, optionally .gz / .bz2), a folder or glob of 3D "
                   "clouds, an RGB-D folder or a EuRoC mav0 folder (not given with --left / --right)")
    p.add_argument("--map", required=True, help="prior map cloud, e.g. map.ply of `mapfuse map` (2D: its x, y)")
    p.add_argument("--initial", nargs="+", type=float, metavar="V",
                   help="pose of the first scan in the map: X Y YAW (2D, yaw in rad) or X Y Z QX QY QZ QW (3D); "
                   "without it the first pose is searched over the whole map (an error when the map does not "
                   "say it unambiguously)")
    p.add_argument("--search-radius", type=nonnegative_float, default=0.0,
                   help="search the first pose this far around --initial (m) before tracking")
    p.add_argument("--max-scans", type=positive_int, help="localise only the first N scans (default: all)")
    p.add_argument("--config", help="YAML: 2D, Odometry2DConfig keys; 3D, sections " + ", ".join(LOCALIZE_3D_SECTIONS))
    g = p.add_argument_group("3D scans and RGB-D frames")
    g.add_argument("--times", help="one stamp per scan (default as `mapfuse map`: times.txt, numeric names, index)")
    add_camera_inputs(g, g)
    g.add_argument("--ground-truth", help="reference trajectory in the map frame (TUM/KITTI/EuRoC): report ATE "
                   "without alignment, the localisation's own error")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("-o", "--output", required=True, help="results folder")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier run in the output folder")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from mapfuse.cli.map import _is_log
    from mapfuse.io import read_cloud
    from mapfuse.io.outputs import OutputSet
    from mapfuse.mapping.config import from_dict
    from mapfuse.mapping.planar.config import Odometry2DConfig
    from mapfuse.mapping.planar.localize import localize_log
    from mapfuse.mapping.sources.sequences import read_carmen

    inputs = [args.scans, args.map, args.config, args.times, args.ground_truth, args.calib, args.calib_right]
    OutputSet(args.output, inputs=inputs, overwrite=args.overwrite).check()  # before any work
    if args.left or args.right:
        if args.scans:
            raise InputError(f"give SCANS ({args.scans}) or --left / --right stereo pairs, not both")
        return run_3d(args, inputs)
    if not args.scans:
        raise InputError("nothing to localise: give SCANS or --left / --right stereo pairs")
    if not _is_log(Path(args.scans)):
        return run_3d(args, inputs)
    for flag in ("times", "intrinsics", "depth_scale", "ground_truth", "calib", "calib_right"):
        if getattr(args, flag) is not None:
            raise InputError(f"--{flag.replace('_', '-')} is for 3D scan sequences; {args.scans} is a 2D laser log")
    if args.initial is not None and len(args.initial) != 3:
        raise InputError(f"--initial for a 2D log is X Y YAW, got {len(args.initial)} values")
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
    print(f"{len(log_)} scans localised, median inlier fraction {float(np.median(res.inlier_fraction)):.2f}, "
           f"{res.events['registration_failed']} failed; wrote {out}")
    return 0


def _write(out: Path, args, log_, res, cfg) -> None:
    import numpy as np

    from mapfuse.core.se2 import planar_to_se3
    from mapfuse.core.trajectory import Trajectory
    from mapfuse.io.trajectories import write_trajectory
    from mapfuse.mapping.config import to_dict
    from mapfuse.mapping.metrics import time_stats

    write_trajectory(out / "trajectory.tum", Trajectory(log_.stamps, planar_to_se3(res.poses)), "tum")
    metrics = {"scans": len(log_), "time_per_scan": time_stats(res.times_s), "events": res.events,
               "inlier_fraction": {"median": float(np.median(res.inlier_fraction)),
                                   "min": float(res.inlier_fraction.min())},
               "initial_search": res.initial_search}
    write_json(out / "metrics.json", metrics)
    write_json(out / "config.json", {"input": args.scans, "map": args.map, "initial": args.initial,
                                     "search_radius": args.search_radius, **to_dict(cfg)})


def _initial_3d(values: list[float] | None):
    import numpy as np

    from mapfuse.core import transforms as tf

    if values is None:
        return None
    if len(values) != 7:
        raise InputError(f"--initial for 3D scans is X Y Z QX QY QZ QW (a TUM line), got {len(values)} values")
    q = np.array(values[3:])
    if not 0.5 < np.linalg.norm(q) < 2.0:
        raise InputError(f"--initial: the quaternion {q.tolist()} is not near unit length")
    return tf.make_transform(tf.quat_to_matrix(q / np.linalg.norm(q), "xyzw"), values[:3])


def run_3d(args: argparse.Namespace, inputs: list) -> int:
    from tqdm import tqdm

    from mapfuse.cli.map_scans import _sequence
    from mapfuse.io import read_cloud
    from mapfuse.io.outputs import OutputSet
    from mapfuse.mapping.config import MapConfig, from_dict, to_dict
    from mapfuse.mapping.scan3d.config import Localize3DConfig
    from mapfuse.mapping.scan3d.localize import localize_scans
    from mapfuse.mapping.scan3d.outputs import write_localization_3d

    if args.search_radius:
        raise InputError("--search-radius is for 2D logs; in 3D the first pose is searched over the whole map")
    raw = load_yaml(args.config)
    unknown = sorted(set(raw) - set(LOCALIZE_3D_SECTIONS))
    if unknown:
        raise InputError(f"{args.config}: unknown section(s) {', '.join(unknown)} for 3D localisation; "
                         f"known: {', '.join(LOCALIZE_3D_SECTIONS)}")
    loc_cfg = from_dict(Localize3DConfig, raw.pop("localize3d", None))
    cfg = from_dict(MapConfig, raw)
    initial = _initial_3d(args.initial)
    seq, kind = _sequence(args, cfg)
    if args.max_scans:
        if args.max_scans < 1:
            raise InputError("--max-scans must be positive")
        seq = seq.subset(args.max_scans)
    prior = read_cloud(args.map)
    status(f"{args.scans or args.left}: {len(seq)} {kind}; prior map {args.map}: {len(prior)} points")
    with tqdm(total=len(seq), desc="localize", unit="scan", disable=progress_disable(args.no_progress)) as bar:
        res = localize_scans(seq.clouds(), prior.points, cfg.odometry3d, loc_cfg, initial, bar.update)
    extra = {}
    if args.ground_truth:
        from mapfuse.core.trajectory import Trajectory
        from mapfuse.eval import ate
        from mapfuse.io import read_trajectory

        # the map frame is the reference's: no alignment, the error is the localisation's own
        est = Trajectory(seq.stamps, res.poses)
        extra["ate"] = ate(read_trajectory(args.ground_truth), est, align="none").to_dict()
    source = str(args.scans) if args.scans else {"left": args.left, "right": args.right, "calib": args.calib}
    config = {"input": source, "map": args.map, "kind": kind, "stamps": seq.stamp_source, "initial": args.initial,
              "max_scans": args.max_scans, "odometry3d": to_dict(cfg)["odometry3d"], "localize3d": to_dict(loc_cfg)}
    with OutputSet(args.output, inputs=inputs, overwrite=args.overwrite) as tmp:  # a whole set, or nothing
        metrics = write_localization_3d(tmp, res, seq.stamps, prior.points, config, extra)
    print(f"{metrics['scans']} scans, {metrics['localised']} localised, {res.events['relocalisations']} "
           f"relocalisations; median map fitness {metrics['fitness']['median']:.2f}, "
           f"{metrics['time_per_scan']['median_ms']:.1f} ms per scan (median); wrote {args.output}")
    if "ate" in extra:
        print(f"ATE {extra['ate']['ate']['rmse_m']:.4f} m RMSE (no alignment)")
    return 0
