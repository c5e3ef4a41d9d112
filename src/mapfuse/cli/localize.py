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

from mapfuse.cli.common import (  # 0 / -1 ran on everything
    add_camera_inputs,
    bars,
    nonnegative_float,
    positive_int,
    status,
)
from mapfuse.jobs.localize import LOCALIZE_3D_SECTIONS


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
    from mapfuse.jobs.localize import LocalizeRequest, run_localize
    from mapfuse.mapping.sources.open import SequenceInputs

    seq = SequenceInputs(None, args.times, args.intrinsics, args.depth_scale, args.left, args.right, args.calib,
                         args.calib_right)
    req = LocalizeRequest(args.scans, args.map, args.output, config_file=args.config, initial=args.initial,
                          search_radius=args.search_radius, max_scans=args.max_scans, ground_truth=args.ground_truth,
                          overwrite=args.overwrite, sequence=seq)
    run = run_localize(req, bars(args.no_progress, "scan"), status)
    m = run.metrics
    if run.dimensions == 2:
        print(f"{m['scans']} scans localised, median inlier fraction {m['inlier_fraction']['median']:.2f}, "
              f"{run.events['registration_failed']} failed; wrote {args.output}")
        return 0
    print(f"{m['scans']} scans, {m['localised']} localised, {run.events['relocalisations']} "
          f"relocalisations; median map fitness {m['fitness']['median']:.2f}, "
          f"{m['time_per_scan']['median_ms']:.1f} ms per scan (median); wrote {args.output}")
    if "ate" in run.extra:
        print(f"ATE {run.extra['ate']['ate']['rmse_m']:.4f} m RMSE (no alignment)")
    return 0
