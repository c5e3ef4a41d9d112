"""`mapfuse stereo LEFT RIGHT --calib FILE -o cloud.ply` and `mapfuse calibrate` (chessboard pairs)."""

from __future__ import annotations

import argparse
import glob

from mapfuse.cli.common import examples, finite_float, positive_float, progress_disable, ranged, status
from mapfuse.core.errors import FileFormatError, InputError


def _odd_block(text: str) -> int:
    value = ranged(int, 1, 51)(text)
    if value % 2 == 0:
        raise argparse.ArgumentTypeError(f"{value} must be odd (SGBM block sizes are odd)")
    return value


def add_parser(sub) -> None:
    p = sub.add_parser("stereo", help="stereo pair(s) -> point cloud (rectify, SGBM, reproject)", epilog=examples(
        "mapfuse stereo left.png right.png --calib KITTI04-12.yaml -o cloud.ply --max-depth 40",
        "mapfuse stereo 'cam0/*.png' 'cam1/*.png' --calib cam0/sensor.yaml --poses cam0.tum --voxel 0.05 -o map.ply"))
    p.add_argument("left", help="left image, or a glob of left images (with --right-glob and --poses)")
    p.add_argument("right", help="right image, or a glob of right images (same order)")
    p.add_argument("--calib", required=True, help="EuRoC cam0 sensor.yaml, KITTI/ORB-SLAM yaml, or mapfuse calibration")
    p.add_argument("--calib-right", help="right camera sensor.yaml (EuRoC) when not beside the left one")
    p.add_argument("--min-depth", type=positive_float, help="drop points nearer than this [m] (default: none dropped)")
    p.add_argument("--max-depth", type=positive_float, help="drop points farther than this [m] (default: none dropped)")
    p.add_argument("--scale", type=ranged(float, 0.0, 4.0, lo_open=True), default=1.0,
                   help="image scale factor before matching, in (0, 4] (default 1)")
    p.add_argument("--stripe", type=finite_float, nargs=2, metavar=("LO", "HI"), help="keep camera-frame heights (y) in [LO, HI] (default: every row)")
    p.add_argument("--block-size", type=_odd_block, default=5, help="SGBM block size, odd, 1..51 (default 5)")
    p.add_argument("--uniqueness", type=ranged(int, 0, 100), default=10,
                   help="SGBM uniqueness ratio in percent, 0..100 (default 10)")
    p.add_argument("--poses", help="with globs: TUM trajectory of the left camera, one pose per image, to fuse one map")
    p.add_argument("--voxel", type=positive_float, help="voxel size for the fused map (default: none)")
    p.add_argument("-o", "--output", required=True, help="point cloud to write (any cloud format)")
    p.add_argument("--disparity-out", help="write the (last) disparity as a PNG")
    p.set_defaults(func=run)

    c = sub.add_parser("calibrate", help="stereo calibration from chessboard pairs (Zhang's method)", epilog=examples(
        "mapfuse calibrate --left 'left*.jpg' --right 'right*.jpg' --pattern 9 6 --square 0.025 -o calib.yaml"))
    c.add_argument("--left", required=True, help="glob of left images")
    c.add_argument("--right", required=True, help="glob of right images (same order)")
    c.add_argument("--pattern", type=ranged(int, 2, 100), nargs=2, default=(9, 6), metavar=("COLS", "ROWS"), help="inner corners")
    c.add_argument("--square", type=positive_float, default=1.0, help="square size (the baseline's unit)")
    c.add_argument("-o", "--output", required=True, help="calibration YAML (read back by `mapfuse stereo`)")
    c.set_defaults(func=run_calibrate)


def _imread(path: str):
    import cv2

    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FileFormatError(f"{path}: cannot read image")
    return img


def run(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from mapfuse.core.cloud import PointCloud
    from mapfuse.filters import voxel_grid
    from mapfuse.io import read_trajectory, write_cloud
    from mapfuse.io.outputs import check_output_file
    from mapfuse.sensors import SGBMConfig, read_calibration, stereo_to_cloud

    lefts = sorted(glob.glob(args.left)) if any(ch in args.left for ch in "*?[") else [args.left]
    rights = sorted(glob.glob(args.right)) if any(ch in args.right for ch in "*?[") else [args.right]
    inputs = [args.calib, args.calib_right, args.poses, *lefts, *rights]
    check_output_file(args.output, inputs, "-o/--output")  # before anything is read
    if args.disparity_out:
        check_output_file(args.disparity_out, inputs + [args.output], "--disparity-out")
        if not cv2.haveImageWriter(args.disparity_out):  # before any work: the cloud would be written first
            raise InputError(f"--disparity-out {args.disparity_out}: not an image format OpenCV writes "
                             "(use .png)")
    if args.min_depth is not None and args.max_depth is not None and args.min_depth >= args.max_depth:
        raise InputError(f"--min-depth {args.min_depth} must be below --max-depth {args.max_depth}")
    if args.stripe and not args.stripe[0] < args.stripe[1]:
        raise InputError(f"--stripe {args.stripe[0]} {args.stripe[1]}: LO must be below HI")
    if len(lefts) != len(rights) or not lefts:
        raise InputError(f"{len(lefts)} left and {len(rights)} right images")
    calib = read_calibration(args.calib, args.calib_right)
    cfg = SGBMConfig(block_size=args.block_size, uniqueness_ratio=args.uniqueness)
    poses = None
    if len(lefts) > 1:
        if not args.poses:
            raise InputError("several pairs need --poses (one left-camera pose per pair) to fuse one map")
        poses = read_trajectory(args.poses)
        if len(poses) != len(lefts):
            raise InputError(f"{len(poses)} poses for {len(lefts)} image pairs")
    clouds = []
    disp = None
    from tqdm import tqdm

    pairs = tqdm(list(zip(lefts, rights)), desc="stereo pairs", unit="pair", disable=progress_disable(len(lefts) < 2))
    for i, (lp, rp) in enumerate(pairs):
        cloud, disp = stereo_to_cloud(_imread(lp), _imread(rp), calib, cfg, args.min_depth, args.max_depth,
                                      args.scale, tuple(args.stripe) if args.stripe else None)
        clouds.append(cloud.transformed(poses.poses[i]) if poses is not None else cloud)
        if len(lefts) == 1:
            status(f"{lp}: {len(cloud)} points")
    out = PointCloud.concatenate(clouds) if len(clouds) > 1 else clouds[0]
    if args.voxel:
        out = voxel_grid(out, args.voxel)
    write_cloud(args.output, out)
    if args.disparity_out:
        d = np.nan_to_num(disp, nan=0.0)
        from mapfuse.io.atomic import atomic_path

        with atomic_path(args.disparity_out) as tmp:
            if not cv2.imwrite(str(tmp), (255.0 * d / max(float(d.max()), 1e-9)).astype(np.uint8)):
                raise InputError(f"--disparity-out {args.disparity_out}: OpenCV cannot write this image format")
    print(f"{len(out)} points written to {args.output}")
    return 0


def run_calibrate(args: argparse.Namespace) -> int:
    from mapfuse.io.outputs import check_output_file
    from mapfuse.sensors import calibrate_stereo_chessboard, write_calibration

    lefts, rights = sorted(glob.glob(args.left)), sorted(glob.glob(args.right))
    check_output_file(args.output, lefts + rights, "-o/--output")
    calib = calibrate_stereo_chessboard(lefts, rights, tuple(args.pattern), args.square)
    write_calibration(args.output, calib)
    for path, rms in zip(lefts, calib.per_pair_rms_px):
        status(f"{path}: {rms:.3f} px")
    print(f"stereo RMS {calib.rms_px:.3f} px over {len(calib.per_pair_rms_px)} pairs, baseline {calib.baseline:.4f}")
    return 0
