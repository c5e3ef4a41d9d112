"""The 3D branch of `mapfuse map`: folders / globs of clouds and RGB-D folders (see cli/map.py)."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from mapfuse.cli.common import progress_disable, status
from mapfuse.core.errors import InputError


def _sequence(args, cfg):
    from mapfuse.mapping.sources.rgbd import is_rgbd_folder, rgbd_sequence
    from mapfuse.mapping.sources.scans import scan_sequence
    from mapfuse.mapping.sources.stereo_pairs import is_euroc_folder, stereo_sequence

    gap = cfg.scans3d.max_stamp_gap_factor
    left, right = getattr(args, "left", None), getattr(args, "right", None)
    calib, calib_right = getattr(args, "calib", None), getattr(args, "calib_right", None)
    if left or right or (args.scans and is_euroc_folder(Path(args.scans))):
        if args.intrinsics or args.depth_scale is not None:
            raise InputError("--intrinsics / --depth-scale are for RGB-D folders; stereo pairs take --calib")
        folder = None if left or right else args.scans
        if folder and args.times:
            raise InputError("--times is for image globs; a EuRoC folder's stamps come from cam0/data.csv")
        seq = stereo_sequence(left, right, calib, cfg.stereo3d, args.times, folder, calib_right, gap)
        return seq, "stereo pairs"
    if calib or calib_right:
        flag = "--calib" if calib else "--calib-right"
        raise InputError(f"{flag} is for stereo pairs (--left / --right or a EuRoC folder)")
    src = Path(args.scans)
    if is_rgbd_folder(src):
        if args.intrinsics:
            cfg.rgbd.fx, cfg.rgbd.fy, cfg.rgbd.cx, cfg.rgbd.cy = args.intrinsics
        if args.depth_scale is not None:
            cfg.rgbd.depth_scale = args.depth_scale
        if args.times:
            raise InputError("--times is for cloud sequences; RGB-D stamps come from associations.txt or the names")
        return rgbd_sequence(src, cfg.rgbd, gap), "RGB-D frames"
    if args.intrinsics or args.depth_scale is not None:
        raise InputError(f"{src}: --intrinsics / --depth-scale need an RGB-D folder (depth/ with images)")
    return scan_sequence(args.scans, args.times, cfg.scans3d), "clouds"


def _prior(path: str, stamps: np.ndarray, stamp_source: str, max_dt: float) -> np.ndarray:
    """One pose per scan: by index when the counts agree, else the prior's pose nearest each scan's stamp."""
    from mapfuse.io import read_trajectory

    traj = read_trajectory(path)
    if len(traj) == len(stamps):
        return traj.poses
    if stamp_source == "index":
        raise InputError(f"{path}: {len(traj)} poses for {len(stamps)} scans without stamps (the prior needs one "
                         "pose per scan, or scans with stamps to pair by time)")
    ts = traj.timestamps
    j = np.clip(np.searchsorted(ts, stamps), 1, len(ts) - 1)
    j = np.where(np.abs(ts[j - 1] - stamps) <= np.abs(ts[j] - stamps), j - 1, j)
    dt = np.abs(ts[j] - stamps)
    if np.any(dt > max_dt):
        i = int(np.flatnonzero(dt > max_dt)[0])
        raise InputError(f"{path}: no prior pose within {max_dt:g} s of scan {i} (stamp {stamps[i]:.6f}; "
                         f"nearest {dt[i]:.3g} s away)")
    return traj.poses[j]


def run_3d(args: argparse.Namespace, cfg, inputs: list) -> int:
    from tqdm import tqdm

    from mapfuse.io.outputs import OutputSet
    from mapfuse.mapping.config import to_dict
    from mapfuse.mapping.scan3d.mapper import map_scans
    from mapfuse.mapping.scan3d.outputs import write_results_3d

    if args.relations:
        raise InputError("--relations is the Freiburg metric of 2D laser logs; use --ground-truth for 3D sequences")
    if args.no_loops:
        cfg.loops3d.enabled = False
    if args.method:
        cfg.odometry3d.method = args.method
    seq, kind = _sequence(args, cfg)
    if args.max_scans:
        if args.max_scans < 2:
            raise InputError("--max-scans must be at least 2")
        seq = seq.subset(args.max_scans)
    prior = None
    if args.odometry_prior:
        prior = _prior(args.odometry_prior, seq.stamps, seq.stamp_source, cfg.scans3d.prior_max_dt)
    status(f"{args.scans or args.left}: {len(seq)} {kind}, stamps from {seq.stamp_source}")
    with tqdm(total=len(seq), desc="odometry", unit="scan", disable=progress_disable(args.no_progress)) as bar:
        result = map_scans(seq.clouds(), seq.stamps, cfg, prior, bar.update)
    extra = {}
    if args.ground_truth:
        extra.update(errors_against(result, args.ground_truth))
    voxel = float(cfg.map_voxel3d or result.odometry.voxel_size)
    source = str(args.scans) if args.scans else {"left": args.left, "right": args.right, "calib": args.calib}
    config = {"input": source, "kind": kind, "stamps": seq.stamp_source, "max_scans": args.max_scans,
              "odometry_prior": args.odometry_prior, **to_dict(cfg)}
    with OutputSet(args.output, inputs=inputs, overwrite=args.overwrite) as tmp:  # a whole set, or nothing
        metrics = write_results_3d(tmp, result, config, voxel, args.map_format, extra)
        if args.lod:
            write_map_viewer_3d(tmp / "viewer", result, voxel)
    t = metrics["time_per_scan"]
    print(f"{metrics['scans']} scans, {metrics['keyframes']} keyframes, {metrics['loops']['accepted']} loops "
          f"accepted of {metrics['loops']['candidates']}; {t['median_ms']:.1f} ms per scan (median)")
    if "ate" in extra:
        print(f"ATE {extra['ate']['ate']['rmse_m']:.4f} m RMSE (odometry only "
              f"{extra['ate_odometry']['ate']['rmse_m']:.4f} m)")
    status(f"wrote results to {args.output}")
    return 0


def write_map_viewer_3d(folder: Path, result, voxel: float) -> None:
    """The voxelised map (with its colours) as a level-of-detail octree and web page, with the trajectories."""
    from mapfuse.mapping.scan3d.mapper import map_cloud_3d
    from mapfuse.viewer import export_map_viewer

    tracks = {"mapfuse (optimised)": result.poses[:, :3, 3], "odometry": result.odometry_poses[:, :3, 3]}
    export_map_viewer(folder, map_cloud_3d(result, voxel), tracks, "mapfuse map", overwrite=True)


def errors_against(result, path: str) -> dict:
    """ATE (SE(3)-aligned) and frame-to-frame RPE of the optimised and the odometry-only trajectories."""
    from mapfuse.core.trajectory import Trajectory
    from mapfuse.eval import ate
    from mapfuse.eval.metrics import rpe
    from mapfuse.io import read_trajectory

    gt = read_trajectory(path)
    out = {}
    for key, poses in (("", result.poses), ("_odometry", result.odometry_poses)):
        est = Trajectory(result.stamps, poses)
        out["ate" + key] = ate(gt, est, align="se3").to_dict()
        out["rpe" + key] = rpe(gt, est, 1, "frames")
    return out
