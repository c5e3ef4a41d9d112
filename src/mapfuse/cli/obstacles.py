"""`mapfuse obstacles`: stereo keyframes (or ready clouds, or a map with its keyframes) + poses ->
obstacle level maps for 2D planners (tiles + map_server YAML, stitched levels, GeoJSON, contours,
metrics.json, report.html)."""

from __future__ import annotations

import argparse
import glob
from pathlib import Path

from mapfuse.cli.common import load_yaml, progress_disable, status
from mapfuse.core.errors import FileFormatError, InputError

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
    p.add_argument("--poses", help="TUM poses: one T_world_camera per image pair or cloud in order, or (stereo) a "
                   "recorded trajectory matched to the images by timestamp (names in ns/s or EuRoC data.csv)")
    p.add_argument("--poses-frame", choices=("auto", "camera", "body"), default="auto",
                   help="frame the stereo poses are in; body poses are moved to the left camera by the calibration's "
                   "T_BS (EuRoC) or --extrinsic; auto: body for a trajectory matched by timestamp with a EuRoC "
                   "calibration, camera otherwise")
    p.add_argument("--extrinsic", help="4x4 T_body_camera file (left camera) for body poses, instead of the T_BS")
    p.add_argument("--corrected-poses", help="TUM poses after a loop closure: the map is rebuilt from the "
                   "keyframes within rebuild_radius of the newest one")
    p.add_argument("--full-rebuild", action="store_true", help="with --corrected-poses: rebuild from every keyframe")
    cfg = p.add_argument_group("parameters (override the --config YAML; every setting: `mapfuse defaults obstacles`)")
    cfg.add_argument("--config", help="YAML with any ObstacleConfig keys")
    cfg.add_argument("--level-spacing", type=float, help="d: altitude between levels [m] (default: the config's level_spacing, 0.5)")
    cfg.add_argument("--resolution", type=float, help="R: pixels per metre (default: the config's resolution, 20.0)")
    cfg.add_argument("--tile-size", type=int, help="D: tile side in pixels (default: the config's tile_size, 500)")
    cfg.add_argument("--up", help="world axis that points up: +z (EuRoC, ENU) or, written --up=-y, -y (KITTI camera world) "
                     "(default: the config's up, +z)")
    cfg.add_argument("--stripe", type=float, nargs=2, metavar=("LO", "HI"), help="camera-frame heights kept [m] (default: the config's stripe, None: all)")
    cfg.add_argument("--min-depth", type=float, help="nearest depth kept [m] (default: the config's min_depth, 0.5)")
    cfg.add_argument("--max-depth", type=float, help="farthest depth kept [m] (default: the config's max_depth, 8.0)")
    cfg.add_argument("--scale", type=float, help="image scale factor before matching (default: the config's scale, 0.5)")
    cfg.add_argument("--voxel", type=float, help="voxel size of the keyframe cloud [m] (0: none; default: the config's voxel_size, 0.05)")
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


def _image_stamps(files: list[str]):
    """Seconds per image: from EuRoC's data.csv beside the image folder, else from the names (an integer name
    of 16+ digits is nanoseconds, as EuRoC and ROS write them; another number is seconds); None if neither."""
    import numpy as np

    csv = Path(files[0]).parent.parent / "data.csv"
    if csv.is_file():
        rows = {}
        for line in csv.read_text().splitlines():
            if line and not line.startswith("#") and "," in line:
                ns, name = line.split(",", 1)
                rows[name.strip()] = ns.strip()
        if all(Path(f).name in rows for f in files):
            return np.array([int(rows[Path(f).name]) for f in files]) * 1e-9
    stems = [Path(f).stem for f in files]
    try:
        return np.array([int(s) * 1e-9 if s.isdigit() and len(s) >= 16 else float(s) for s in stems])
    except ValueError:
        return None


def _stereo_poses(args: argparse.Namespace, lefts: list[str], max_gap: float):
    """The left camera's T_world_camera per image pair and the pairs that have one: the poses in order when there
    is one per pair, else a recorded trajectory interpolated at the images' timestamps; body poses (Vicon, VIO)
    are moved to the camera by T_body_camera (the EuRoC calibration's T_BS, or --extrinsic)."""
    import numpy as np

    from mapfuse.core.trajectory import Trajectory
    from mapfuse.eval import interpolate_poses
    from mapfuse.io import read_trajectory, read_transform

    traj = read_trajectory(args.poses, "tum")
    by_stamp = len(traj) != len(lefts)
    if by_stamp:
        stamps = _image_stamps(lefts)
        if stamps is None:
            raise InputError(f"{args.poses}: {len(traj)} poses for {len(lefts)} image pairs, and the images carry no "
                             "timestamps (name them by time or keep EuRoC's data.csv) to match them by")
        poses, inside = interpolate_poses(traj, stamps, max_gap)
        if not inside.any():
            raise InputError(f"{args.poses}: no image pair lies within the trajectory's time span "
                             f"({traj.timestamps[0]:.3f}-{traj.timestamps[-1]:.3f} s; images "
                             f"{stamps.min():.3f}-{stamps.max():.3f} s)")
        if not inside.all():
            status(f"{int((~inside).sum())} of {len(lefts)} image pairs have no pose within {max_gap:g} s: left out")
        kept = np.flatnonzero(inside)
        traj = Trajectory(stamps[kept], poses)
    else:
        kept = np.arange(len(lefts))
    T_body_camera = _body_to_camera(args, by_stamp, read_transform)
    if T_body_camera is not None:
        status("poses are body poses: moved to the left camera by " +
               (args.extrinsic if args.extrinsic else "the calibration's T_BS"))
        traj = Trajectory(traj.timestamps, traj.poses @ T_body_camera)
    return traj, kept


def _body_to_camera(args: argparse.Namespace, by_stamp: bool, read_transform):
    """T_body_camera when the poses are body poses, else None (see --poses-frame)."""
    from mapfuse.core.errors import MapfuseError
    from mapfuse.sensors.calibration import read_euroc_camera

    try:
        T_BS = read_euroc_camera(args.calib)[1]
    except MapfuseError:  # not a EuRoC sensor.yaml: no extrinsic in it
        T_BS = None
    body = args.poses_frame == "body" or (args.poses_frame == "auto" and by_stamp and
                                          (T_BS is not None or args.extrinsic))
    if not body:
        return None
    if args.extrinsic:
        return read_transform(args.extrinsic)
    if T_BS is None:
        raise InputError(f"--poses-frame body: {args.calib} has no body-to-camera extrinsic (T_BS); give --extrinsic")
    return T_BS


def _input_files(args: argparse.Namespace) -> list[str]:
    """Every file the run reads: the output folder may not hold or replace any of them."""
    files = [args.calib, args.calib_right, args.map, args.keyframes, args.poses, args.corrected_poses, args.config,
             args.extrinsic]
    for pattern in (args.left, args.right, args.clouds):
        if pattern:
            files += _glob(pattern)
    return [f for f in files if f]


def run(args: argparse.Namespace) -> int:

    from mapfuse.maps import ObstacleMap
    from mapfuse.maps.export import prepare_output, write_outputs

    config = _config(args)
    if not args.output:
        raise InputError("-o/--output is required")
    inputs = _input_files(args)
    prepare_output(args.output, args.overwrite, inputs)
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
    metrics = write_outputs(omap, args.output, poses[:, :3, 3], extra, overwrite=args.overwrite, inputs=inputs)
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
    traj, kept = _stereo_poses(args, lefts, omap.config.pose_max_gap_s)
    lefts, rights = [lefts[i] for i in kept], [rights[i] for i in kept]
    for i, (lp, rp) in enumerate(tqdm(list(zip(lefts, rights)), desc="keyframes", unit="kf",
                                      disable=progress_disable(len(lefts) < 2))):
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
    for i, f in enumerate(tqdm(files, desc="keyframes", unit="kf", disable=progress_disable(len(files) < 2))):
        out = omap.add_keyframe(read_cloud(f), traj.poses[i], traj.timestamps[i])
        if out.status != "mapped":
            status(f"{f}: skipped ({out.reason})")
    return traj


def _run_map(args, omap, tqdm):
    """A fused world-frame map: each point goes to its nearest keyframe, in that keyframe's frame, so
    that pose corrections and local rebuilds work as for stereo keyframes."""
    import numpy as np
    from scipy.spatial import cKDTree

    from mapfuse.core import transforms as tf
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
    for i in tqdm(range(len(traj)), desc="keyframes", unit="kf", disable=progress_disable(len(traj) < 2)):
        pts = cloud.points[order[bounds[i]:bounds[i + 1]]]
        local = tf.apply(tf.invert(traj.poses[i]), pts)
        omap.add_keyframe(local, traj.poses[i], traj.timestamps[i])
    return traj
