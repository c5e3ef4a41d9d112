"""`mapfuse map SCANS -o OUT`: build a trajectory and a map from a sequence of scans.

SCANS is a CARMEN 2D laser log or a ROS bag with a LaserScan topic (2D), a folder or glob of 3D
clouds (KITTI .bin, PCD, PLY, LAS/LAZ, NPY; name order; stamps from times.txt / --times or numeric names), an RGB-D folder (depth/ + rgb/ or color/,
TUM associations.txt optional; needs --intrinsics and --depth-scale), or a EuRoC mav0 folder (cam0/ +
cam1/ stereo pairs with data.csv and sensor.yaml). Stereo pairs also come as --left GLOB --right GLOB
--calib FILE without SCANS. Clouds with colour (RGB-D, stereo, coloured PLY / LAS) give a coloured map.

Examples:
  mapfuse map ../shared/data/laser2d_radish_freiburg_slam_eval/aces.clf.bz2 -o out/aces \\
      --relations ../shared/data/laser2d_radish_freiburg_slam_eval/aces.relations
  mapfuse map intel.clf.bz2 -o out/intel --no-loops --max-scans 2000
  mapfuse map run.bag -o out/run                       (sensor_msgs/LaserScan + nav_msgs/Odometry)
  mapfuse map 'scans/*.pcd' --as-2d -o out/scans2d     (3D scans through the 2D mapper)
  mapfuse map 'kitti/00/velodyne/*.bin' -o out/kitti00 --times kitti/00/times.txt
  mapfuse map ../shared/data/rgbd_5frames_slambook2 -o out/rgbd --intrinsics 518 519 325.5 253.5 \\
      --depth-scale 1000
  mapfuse map ../shared/data/euroc_V1_01_micro/mav0 -o out/euroc --no-loops
  mapfuse map --left 'cam0/*.png' --right 'cam1/*.png' --calib KITTI04-12.yaml -o out/stereo --odometry-prior cam0.tum
"""

from __future__ import annotations

import argparse
import sys

from mapfuse.cli.common import (
    EXIT_UNRELIABLE,
    add_camera_inputs,
    bars,
    ranged,  # --max-scans: 0 was falsy and mapped every scan
    status,
)


def add_parser(sub) -> None:
    p = sub.add_parser("map", help="odometry, loop closure and pose-graph optimisation over a scan sequence",
                       description=__doc__)
    p.add_argument("scans", nargs="?", help="a CARMEN log (.clf, optionally .gz / .bz2), a folder or glob of 3D "
                   "clouds, an RGB-D folder or a EuRoC mav0 folder (not given with --left / --right)")
    p.add_argument("-o", "--output", required=True, help="results folder")
    p.add_argument("--config", help="YAML with MapConfig keys (odometry2d, loops2d, posegraph, map_voxel)")
    p.add_argument("--no-loops", action="store_true", help="odometry only")
    p.add_argument("--max-scans", type=ranged(int, 2), help="map only the first N scans")
    p.add_argument("--relations", help="Freiburg relations file: report the relation metric")
    p.add_argument("--ground-truth", help="reference trajectory (TUM/KITTI/EuRoC): report ATE")
    p.add_argument("--map-format", choices=("ply", "las", "laz", "pcd"), default="ply", help="format of OUTPUT/map.*")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    g = p.add_argument_group("3D scans and RGB-D frames")
    g.add_argument("--times", help="one stamp per scan (KITTI times.txt); default: times.txt in the folder, "
                   "numeric file names, else the index")
    g.add_argument("--method", choices=("fgicp", "gicp", "p2plane"), help="odometry registration (config: fgicp)")
    g.add_argument("--as-2d", action="store_true", help="project each scan's height band to a 2D scan (config "
                   "section projection2d: frame lidar or camera, band_min / band_max around the sensor) and map it "
                   "with the 2D mapper, as for a laser log")
    g.add_argument("--odometry-prior", help="a trajectory (TUM/KITTI/EuRoC) with one pose per scan whose increments "
                   "replace the constant-velocity prediction")
    add_camera_inputs(g, p.add_argument_group("stereo pairs (each through the `mapfuse stereo` front end; config "
                                              "section stereo3d)"))
    p.add_argument("--overwrite", action="store_true", help="replace an earlier run in the output folder")
    p.add_argument("--lod", action="store_true", help="also write OUTPUT/viewer: the map's octree and web page with "
                   "the optimised and odometry trajectories (`mapfuse view OUTPUT/viewer/lod`)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mapfuse.jobs.map import MapRequest, run_map
    from mapfuse.mapping.sources.open import SequenceInputs

    seq = SequenceInputs(None, getattr(args, "times", None), getattr(args, "intrinsics", None),
                         getattr(args, "depth_scale", None), getattr(args, "left", None), getattr(args, "right", None),
                         getattr(args, "calib", None), getattr(args, "calib_right", None))
    req = MapRequest(args.scans, args.output, config_file=args.config, no_loops=args.no_loops,
                     max_scans=args.max_scans, relations=args.relations, ground_truth=args.ground_truth,
                     map_format=args.map_format, lod=args.lod, overwrite=args.overwrite,
                     method=getattr(args, "method", None), odometry_prior=getattr(args, "odometry_prior", None),
                     as_2d=args.as_2d, sequence=seq)
    run = run_map(req, bars(args.no_progress, "scan"), status)
    metrics, extra = run.metrics, run.extra
    t = metrics["time_per_scan"]
    digits = 2 if "2D" in run.kind else 1
    print(f"{metrics['scans']} scans, {metrics['keyframes']} keyframes, {metrics['loops']['accepted']} loops "
          f"accepted of {metrics['loops']['candidates']}; {t['median_ms']:.{digits}f} ms per scan (median)")
    q = metrics.get("map_quality") or {}
    if q:
        print(f"map quality: conflict fraction {q['conflict_fraction']:.4f}, worst stretch "
              f"{q['worst_window_conflict_fraction']:.4f}" + (f"; WARNING: {q['warning']}" if q.get("poor") else ""))
    for name, r in extra.get("relations", {}).items():
        print(f"relations ({name}): translation {r['translation']['mean_m']:.4f} +- {r['translation']['std_m']:.4f} m, "
              f"rotation {r['rotation']['mean_deg']:.3f} +- {r['rotation']['std_deg']:.3f} deg")
    if "ate_odometry" in extra:
        print(f"ATE {extra['ate']['ate']['rmse_m']:.4f} m RMSE (odometry only "
              f"{extra['ate_odometry']['ate']['rmse_m']:.4f} m)")
    status(f"wrote results to {args.output}")
    if run.warning:
        # the results are written (to look at where it broke), but the map is not one to use
        print(f"mapfuse map: warning: {run.warning}; the results are written, the exit code says unreliable",
              file=sys.stderr)
        return EXIT_UNRELIABLE
    return 0
