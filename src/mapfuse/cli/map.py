"""`mapfuse map SCANS -o OUT`: build a trajectory and a map from a sequence of scans.

SCANS is a CARMEN 2D laser log, a folder or glob of 3D clouds (KITTI .bin, PCD, PLY, LAS/LAZ, NPY; name
order; stamps from times.txt / --times or numeric names), an RGB-D folder (depth/ + rgb/ or color/,
TUM associations.txt optional; needs --intrinsics and --depth-scale), or a EuRoC mav0 folder (cam0/ +
cam1/ stereo pairs with data.csv and sensor.yaml). Stereo pairs also come as --left GLOB --right GLOB
--calib FILE without SCANS. Clouds with colour (RGB-D, stereo, coloured PLY / LAS) give a coloured map.

Examples:
  mapfuse map ../shared/data/laser2d_radish_freiburg_slam_eval/aces.clf.bz2 -o out/aces \\
      --relations ../shared/data/laser2d_radish_freiburg_slam_eval/aces.relations
  mapfuse map intel.clf.bz2 -o out/intel --no-loops --max-scans 2000
  mapfuse map 'kitti/00/velodyne/*.bin' -o out/kitti00 --times kitti/00/times.txt
  mapfuse map ../shared/data/rgbd_5frames_slambook2 -o out/rgbd --intrinsics 518 519 325.5 253.5 \\
      --depth-scale 1000
  mapfuse map ../shared/data/euroc_V1_01_micro/mav0 -o out/euroc --no-loops
  mapfuse map --left 'cam0/*.png' --right 'cam1/*.png' --calib KITTI04-12.yaml -o out/stereo --odometry-prior cam0.tum
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mapfuse.cli.common import (
    EXIT_UNRELIABLE,
    add_camera_inputs,
    load_yaml,
    progress_disable,
    ranged,  # --max-scans: 0 was falsy and mapped every scan
    status,
)
from mapfuse.core.errors import InputError

LOG_SUFFIXES = (".clf", ".log", ".carmen")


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
    g.add_argument("--odometry-prior", help="a trajectory (TUM/KITTI/EuRoC) with one pose per scan whose increments "
                   "replace the constant-velocity prediction")
    add_camera_inputs(g, p.add_argument_group("stereo pairs (each through the `mapfuse stereo` front end; config "
                                              "section stereo3d)"))
    p.add_argument("--overwrite", action="store_true", help="replace an earlier run in the output folder")
    p.add_argument("--lod", action="store_true", help="also write OUTPUT/viewer: the map's octree and web page with "
                   "the optimised and odometry trajectories (`mapfuse view OUTPUT/viewer/lod`)")
    p.set_defaults(func=run)


def _is_log(path: Path) -> bool:
    name = path.name.lower()
    for comp in (".bz2", ".gz"):
        if name.endswith(comp):
            name = name[: -len(comp)]
    return path.is_file() and name.endswith(LOG_SUFFIXES)


def run(args: argparse.Namespace) -> int:
    from mapfuse.io.outputs import OutputSet
    from mapfuse.mapping.config import MapConfig, from_dict, to_dict

    inputs = [args.scans, args.config, args.relations, args.ground_truth, getattr(args, "times", None),
              getattr(args, "odometry_prior", None), getattr(args, "calib", None), getattr(args, "calib_right", None)]
    OutputSet(args.output, inputs=inputs, overwrite=args.overwrite).check()  # before any work
    cfg = from_dict(MapConfig, load_yaml(args.config))
    if args.no_loops:
        cfg.loops2d.enabled = False
    if getattr(args, "left", None) or getattr(args, "right", None):
        if args.scans:
            raise InputError(f"give SCANS ({args.scans}) or --left / --right stereo pairs, not both")
        from mapfuse.cli.map_scans import run_3d

        return run_3d(args, cfg, inputs)
    if not args.scans:
        raise InputError("nothing to map: give SCANS or --left / --right stereo pairs")
    src = Path(args.scans)
    if not _is_log(src):
        if not src.exists() and not any(ch in args.scans for ch in "*?["):
            raise InputError(f"{src}: no such file or folder")
        if src.is_file():
            raise InputError(f"{src}: a single file is neither a CARMEN log (.clf[.gz|.bz2]) nor a sequence; "
                             "give a folder or a glob of clouds")
        from mapfuse.cli.map_scans import run_3d

        return run_3d(args, cfg, inputs)
    from mapfuse.mapping.planar.mapper import map_laser_log
    from mapfuse.mapping.planar.outputs import write_results_2d
    from mapfuse.mapping.sources.sequences import read_carmen

    if getattr(args, "calib", None) or getattr(args, "calib_right", None):
        raise InputError("--calib is for stereo pairs; a 2D laser log needs none")
    log_ = read_carmen(src)
    if args.max_scans:
        if args.max_scans < 2:
            raise InputError("--max-scans must be at least 2")
        log_ = log_.subset(slice(0, args.max_scans))
    status(f"{src.name}: {len(log_)} {log_.kind} scans, {log_.beams} beams")
    from tqdm import tqdm

    with tqdm(total=len(log_), desc="odometry", unit="scan", disable=progress_disable(args.no_progress)) as bar:
        result = map_laser_log(log_, cfg, bar.update)
    extra = {}
    if args.relations:
        extra["relations"] = relations_for(result, args.relations, log_.odometry)
    if args.ground_truth:
        extra["ate"] = ate_for(result, args.ground_truth)
    config = {"input": str(src), "max_scans": args.max_scans, **to_dict(cfg)}
    with OutputSet(args.output, inputs=inputs, overwrite=args.overwrite) as tmp:  # a whole set, or nothing
        metrics = write_results_2d(tmp, result, log_, config, args.map_format, extra)
        if args.lod:
            write_map_viewer(tmp / "viewer", result, cfg)
    t = metrics["time_per_scan"]
    print(f"{metrics['scans']} scans, {metrics['keyframes']} keyframes, {metrics['loops']['accepted']} loops "
          f"accepted of {metrics['loops']['candidates']}; {t['median_ms']:.2f} ms per scan (median)")
    q = metrics.get("map_quality") or {}
    if q:
        print(f"map quality: conflict fraction {q['conflict_fraction']:.4f}, worst stretch "
              f"{q['worst_window_conflict_fraction']:.4f}" + (f"; WARNING: {q['warning']}" if q.get("poor") else ""))
    for name, r in extra.get("relations", {}).items():
        print(f"relations ({name}): translation {r['translation']['mean_m']:.4f} +- {r['translation']['std_m']:.4f} m, "
              f"rotation {r['rotation']['mean_deg']:.3f} +- {r['rotation']['std_deg']:.3f} deg")
    status(f"wrote results to {args.output}")
    if q.get("poor"):
        # the results are written (to look at where it broke), but the map is not one to use
        print(f"mapfuse map: warning: {q['warning']}; the results are written, the exit code says unreliable",
              file=sys.stderr)
        return EXIT_UNRELIABLE
    return 0


def relations_for(result, path: str, wheel_odometry=None) -> dict:
    from mapfuse.core.se2 import planar_to_se3
    from mapfuse.core.trajectory import Trajectory
    from mapfuse.eval.relations import read_relations, relation_metric

    rel = read_relations(path)
    out = {}
    if wheel_odometry is not None:
        out["wheel_odometry"] = relation_metric(Trajectory(result.stamps, planar_to_se3(wheel_odometry)), rel).to_dict()
    out["odometry_only"] = relation_metric(Trajectory(result.stamps, planar_to_se3(result.odometry_poses)), rel).to_dict()
    if result.optimization is not None:
        out["loop_closure"] = relation_metric(Trajectory(result.stamps, planar_to_se3(result.poses)), rel).to_dict()
    return out


def ate_for(result, path: str) -> dict:
    import numpy as np

    from mapfuse.core.se2 import planar_to_se3
    from mapfuse.core.trajectory import Trajectory
    from mapfuse.eval import ate
    from mapfuse.io import read_trajectory

    est = Trajectory(result.stamps, planar_to_se3(result.poses))
    if not np.any(np.diff(result.stamps) < 0):
        return {**ate(read_trajectory(path), est, align="se3").to_dict(), "association": "time"}
    # the log's stamps step back (host clock jitter): a reference with one pose per scan pairs by index;
    # any other pairs by time with the scans in stamp order (a stable sort: jittered neighbours swap)
    gt = read_trajectory(path, ordered_stamps=False)
    if len(gt) == len(est):
        return {**ate(gt, est, align="se3", assoc="index").to_dict(), "association": "index"}
    try:
        gt.check_monotonic()
    except InputError as exc:
        raise InputError(f"{path}: {exc}; with stamps out of order the ground truth needs one pose per scan "
                         f"({len(est)}, paired by index)") from None
    order = np.argsort(result.stamps, kind="stable")
    return {**ate(gt, est.select(order), align="se3").to_dict(), "association": "time (scans in stamp order)"}


def write_map_viewer(folder: Path, result, cfg) -> None:
    """The voxelised map as a level-of-detail octree with the trajectories, inside the output set."""
    import numpy as np

    from mapfuse.mapping.planar.outputs import map_cloud_2d
    from mapfuse.viewer import export_map_viewer

    def positions(xy_yaw: np.ndarray) -> np.ndarray:  # planar poses on the map's z = 0 plane
        return np.column_stack([xy_yaw[:, 0], xy_yaw[:, 1], np.zeros(len(xy_yaw))])

    cloud = map_cloud_2d(result, cfg.map_voxel)
    tracks = {"mapfuse (optimised)": positions(result.poses), "odometry": positions(result.odometry_poses)}
    export_map_viewer(folder, cloud, tracks, "mapfuse map", overwrite=True)
