"""`mapfuse obstacles`: stereo keyframes (or ready clouds, or a map with its keyframes) + poses ->
obstacle level maps for 2D planners (tiles + map_server YAML, stitched levels, GeoJSON, contours,
metrics.json, report.html)."""

from __future__ import annotations

import argparse
import glob

from mapfuse.cli.common import load_yaml, status
from mapfuse.errors import FileFormatError, InputError

EXAMPLES = """examples:
  mapfuse obstacles --left 'cam0/*.png' --right 'cam1/*.png' --calib cam0/sensor.yaml \\
      --calib-right cam1/sensor.yaml --poses cam0.tum --stripe -0.5 0.5 -o obstacles/
  mapfuse obstacles --clouds 'keyframes/*.ply' --poses keyframes.tum --up=-y -o obstacles/
  mapfuse obstacles --map map.ply --keyframes keyframes.tum -o obstacles/
  mapfuse obstacles ... --corrected-poses after_loop.tum   # loop closure: local rebuild
"""


def _glob(pattern: str) -> list[str]:
    files = sorted(glob.glob(pattern)) if any(ch in pattern for ch in "*?[") else [pattern]
    return files


def add_parser(sub) -> None:
    p = sub.add_parser("obstacles", help="keyframes + poses -> tiled obstacle level maps for 2D planners",
                       description=__doc__, epilog=EXAMPLES)
    src = p.add_argument_group("input: stereo keyframes (as `mapfuse stereo` takes them)")
    src.add_argument("--left", help="left image or glob")
    src.add_argument("--right", help="right image or glob (same order)")
    src.add_argument("--calib", help="EuRoC cam0 sensor.yaml, KITTI/ORB-SLAM yaml, or mapfuse calibration")
    src.add_argument("--calib-right", help="right camera sensor.yaml (EuRoC) when not beside the left one")
    rc = p.add_argument_group("input: ready clouds with poses, or a map with its keyframes")
    rc.add_argument("--clouds", help="glob of clouds, each in its keyframe's frame (ply, pcd, npy, ...)")
    rc.add_argument("--map", help="a map in the world frame (e.g. `mapfuse map` map.ply); cut per keyframe")
    rc.add_argument("--keyframes", help="with --map: TUM keyframe poses (e.g. keyframes.tum / trajectory.tum)")
    p.add_argument("--poses", help="TUM poses T_world_keyframe, one per image pair or cloud, in order")
    p.add_argument("--corrected-poses", help="TUM poses after a loop closure: the map is rebuilt from the "
                   "keyframes within rebuild_radius of the newest one")
    p.add_argument("--full-rebuild", action="store_true", help="with --corrected-poses: rebuild from every keyframe")
    cfg = p.add_argument_group("parameters (override the --config YAML; `mapfuse obstacles --dump-config`)")
    cfg.add_argument("--config", help="YAML with any ObstacleConfig keys")
    cfg.add_argument("--dump-config", action="store_true", help="print the default config as YAML and exit")
    cfg.add_argument("--level-spacing", type=float, help="d: altitude between levels [m]")
    cfg.add_argument("--resolution", type=float, help="R: pixels per metre")
    cfg.add_argument("--tile-size", type=int, help="D: tile side in pixels")
    cfg.add_argument("--up", help="world axis that points up: +z (EuRoC, ENU) or, written --up=-y, -y (KITTI camera world)")
    cfg.add_argument("--stripe", type=float, nargs=2, metavar=("LO", "HI"), help="camera-frame heights kept [m]")
    cfg.add_argument("--min-depth", type=float,
                     help="drop stereo points nearer than this [m] (default: the config's min_depth)")
    cfg.add_argument("--max-depth", type=float,
                     help="drop stereo points farther than this [m] (default: the config's max_depth)")
    cfg.add_argument("--scale", type=float, help="image scale factor before matching")
    cfg.add_argument("--voxel", type=float, help="voxel size of the keyframe cloud [m] (0: none)")
    cfg.add_argument("--crs", help="CRS of the poses' frame (e.g. EPSG:32632 after georef), written into the GeoJSON")
    p.add_argument("-o", "--output", help="results folder (written whole or not at all)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing results folder")
    p.set_defaults(func=run)


def _config(args: argparse.Namespace):
    from mapfuse.maps import ObstacleConfig

    return ObstacleConfig.from_dict(
        load_yaml(args.config), args.config or "ObstacleConfig", level_spacing=args.level_spacing, resolution=args.resolution,
        tile_size=args.tile_size, up=args.up, stripe=tuple(args.stripe) if args.stripe else None,
        min_depth=args.min_depth, max_depth=args.max_depth, scale=args.scale, voxel_size=args.voxel, crs=args.crs)


def _read_poses(path: str, n: int, what: str):
    from mapfuse.io import read_trajectory

    traj = read_trajectory(path, "tum")
    if len(traj) != n:
        raise InputError(f"{path}: {len(traj)} poses for {n} {what}")
    return traj


def run(args: argparse.Namespace) -> int:
    import yaml

    from mapfuse.maps import ObstacleMap
    from mapfuse.maps.export import prepare_output, write_outputs

    config = _config(args)
    if args.dump_config:
        print(yaml.safe_dump(config.to_dict(), sort_keys=False), end="")
        return 0
    if not args.output:
        raise InputError("-o/--output is required")
    prepare_output(args.output, args.overwrite)
    modes = [m for m, on in (("stereo", args.left or args.right), ("clouds", args.clouds), ("map", args.map)) if on]
    if len(modes) != 1:
        raise InputError("give exactly one input: --left/--right/--calib, --clouds with --poses, or --map with "
                         "--keyframes")
    omap = ObstacleMap(config)
    from tqdm import tqdm

    if modes[0] == "stereo":
        traj = _run_stereo(args, omap, tqdm)
    elif modes[0] == "clouds":
        traj = _run_clouds(args, omap, tqdm)
    else:
        traj = _run_map(args, omap, tqdm)
    extra = {"input": modes[0]}
    poses = traj.poses
    if args.corrected_poses:
        corrected = _read_poses(args.corrected_poses, len(traj), "keyframes")
        ids = [o.id for o in omap.outcomes]
        new = {kid: corrected.poses[i] for i, kid in enumerate(ids) if kid is not None}
        if args.full_rebuild:
            omap.rebuild_all(new)
            kept = list(omap.keyframes)
        else:
            kept = omap.rebuild_local(new)
        extra["rebuild"] = {"mode": "full" if args.full_rebuild else "local", "keyframes_re_added": len(kept),
                            "radius": None if args.full_rebuild else config.rebuild_radius}
        poses = corrected.poses
    metrics = write_outputs(omap, args.output, poses[:, :3, 3], extra, overwrite=args.overwrite)
    t = metrics["time_per_keyframe_ms"]["total_ms"]
    print(f"{metrics['keyframes']['mapped']}/{metrics['keyframes']['given']} keyframes, {metrics['polygons']} "
          f"polygons on {metrics['levels']['count']} levels, {metrics['tiles']['level_tiles']} tiles"
          + (f", {t['median']:.1f} ms per keyframe (median)" if t else "") + f" -> {args.output}")
    return 0


def _run_stereo(args, omap, tqdm):
    import cv2

    from mapfuse.sensors import read_calibration

    if not (args.left and args.right and args.calib and args.poses):
        raise InputError("stereo input needs --left, --right, --calib and --poses")
    calib = read_calibration(args.calib, args.calib_right)
    lefts, rights = _glob(args.left), _glob(args.right)
    if len(lefts) != len(rights) or not lefts:
        raise InputError(f"{len(lefts)} left and {len(rights)} right images")
    traj = _read_poses(args.poses, len(lefts), "image pairs")
    for i, (lp, rp) in enumerate(tqdm(list(zip(lefts, rights)), desc="keyframes", unit="kf",
                                      disable=len(lefts) < 2 or None)):
        left, right = cv2.imread(lp, cv2.IMREAD_UNCHANGED), cv2.imread(rp, cv2.IMREAD_UNCHANGED)
        for path, img in ((lp, left), (rp, right)):
            if img is None:
                raise FileFormatError(f"{path}: cannot read image")
        out = omap.add_stereo_keyframe(left, right, calib, traj.poses[i], traj.timestamps[i])
        if out.status != "mapped":
            status(f"{lp}: skipped ({out.reason})")
    return traj


def _run_clouds(args, omap, tqdm):
    from mapfuse.io import read_cloud

    if not args.poses:
        raise InputError("--clouds needs --poses (one TUM pose per cloud)")
    files = _glob(args.clouds)
    if not files:
        raise InputError(f"{args.clouds}: no cloud matches")
    traj = _read_poses(args.poses, len(files), "clouds")
    for i, f in enumerate(tqdm(files, desc="keyframes", unit="kf", disable=len(files) < 2 or None)):
        out = omap.add_keyframe(read_cloud(f), traj.poses[i], traj.timestamps[i])
        if out.status != "mapped":
            status(f"{f}: skipped ({out.reason})")
    return traj


def _run_map(args, omap, tqdm):
    """A fused world-frame map: each point goes to its nearest keyframe, in that keyframe's frame, so
    that pose corrections and local rebuilds work as for stereo keyframes."""
    import numpy as np
    from scipy.spatial import cKDTree

    from mapfuse import transforms as tf
    from mapfuse.io import read_cloud, read_trajectory

    if not args.keyframes:
        raise InputError("--map needs --keyframes (TUM keyframe poses)")
    cloud = read_cloud(args.map)
    traj = read_trajectory(args.keyframes, "tum")
    if len(cloud) == 0 or len(traj) == 0:
        raise InputError(f"{args.map}: {len(cloud)} points, {args.keyframes}: {len(traj)} keyframes")
    centre = traj.positions.mean(axis=0)
    _, owner = cKDTree(traj.positions - centre).query(cloud.points - centre)
    order = np.argsort(owner, kind="stable")
    bounds = np.searchsorted(owner[order], np.arange(len(traj) + 1))
    for i in tqdm(range(len(traj)), desc="keyframes", unit="kf", disable=len(traj) < 2 or None):
        pts = cloud.points[order[bounds[i]:bounds[i + 1]]]
        local = tf.apply(tf.invert(traj.poses[i]), pts)
        omap.add_keyframe(local, traj.poses[i], traj.timestamps[i])
    return traj
