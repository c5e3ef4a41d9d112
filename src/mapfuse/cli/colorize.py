"""`mapfuse colorize CLOUD --images GLOB --calib FILE --poses TUM -o OUT`: colour a LiDAR cloud from camera images."""

from __future__ import annotations

import argparse

from mapfuse.cli.common import examples, positive_float, status

CHOICES = ("frontal", "closest", "first")  # mapfuse.sensors.colorize.CHOICES, named here to keep start-up light


def add_parser(sub) -> None:
    p = sub.add_parser(
        "colorize", help="colour a cloud from posed camera images (occlusion-aware, the best camera per point)",
        description=__doc__ + "\n\nEach image's pose is T_world_camera (TUM, one per image in name order); a "
        "point takes its colour from the camera that sees it unoccluded and best (--choose).",
        epilog=examples("mapfuse colorize map.ply --images 'cam0/*.png' --calib cam0/sensor.yaml --poses cam0.tum "
                        "-o coloured.ply",
                        "mapfuse colorize scan.las --images 'fisheye/*.png' --calib cam.yaml --poses cams.tum "
                        "--model fisheye --distortion 0.05 -0.01 0.002 0 --mask hood.png -o out.ply"))
    p.add_argument("cloud", help="the cloud to colour (any cloud format), in the poses' world frame")
    p.add_argument("--images", required=True, help="glob of the colour images, in the order of --poses")
    p.add_argument("--calib", required=True, help="camera calibration (any format `mapfuse vo` reads; its K)")
    p.add_argument("--poses", required=True, help="TUM file: T_world_camera per image")
    p.add_argument("--model", choices=("pinhole", "fisheye"), default="pinhole", help="camera model")
    p.add_argument("--distortion", type=float, nargs="+", help="distortion coefficients (pinhole: OpenCV's "
                   "k1 k2 p1 p2 [k3]; fisheye: k1 k2 k3 k4; default: the calibration's, none for fisheye)")
    p.add_argument("--choose", choices=CHOICES, default="frontal", help="which camera colours a point several "
                   "see: the ray nearest its optical axis, the closest camera, or the first image")
    p.add_argument("--min-sharpness", type=positive_float, help="leave out images whose variance of the Laplacian "
                   "is below this (motion blur; default: keep every image)")
    p.add_argument("--mask", help="grey image of the camera's size: zero where no colour may be taken (a vehicle's hood)")
    p.add_argument("--depth-tolerance", type=positive_float, default=0.05,
                   help="relative range within which a point counts as the nearest in its pixel")
    p.add_argument("-o", "--output", required=True, help="coloured cloud to write (ply, pcd, las, ...)")
    p.add_argument("--report", help="write the per-camera report (sharpness, used, points coloured) as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import glob

    import cv2
    import numpy as np

    from mapfuse.cli.common import write_json
    from mapfuse.core import transforms as tf
    from mapfuse.core.errors import FileFormatError, InputError
    from mapfuse.io import read_cloud, read_trajectory, write_cloud
    from mapfuse.io.outputs import check_output_file
    from mapfuse.sensors.colorize import ColorCamera, colorize_cameras
    from mapfuse.vo.images import load_calibration

    files = sorted(glob.glob(args.images))
    if not files:
        raise InputError(f"--images {args.images!r}: no image matches")
    inputs = [args.cloud, args.calib, args.poses, args.mask, *files]
    check_output_file(args.output, [f for f in inputs if f])
    if args.report:
        check_output_file(args.report, [f for f in inputs if f])
    poses = read_trajectory(args.poses, "tum")
    if len(poses) != len(files):
        raise InputError(f"{args.poses}: {len(poses)} poses for {len(files)} images")
    left = load_calibration(args.calib, monocular=True).left
    K = np.asarray(left.K, float)
    dist = np.asarray(args.distortion, float) if args.distortion else (
        None if args.model == "fisheye" else left.dist)
    mask = None
    if args.mask:
        mask = cv2.imread(args.mask, cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise FileFormatError(f"{args.mask}: cannot read the mask image")
    cams = []
    for f, T in zip(files, poses.poses):
        img = cv2.imread(f, cv2.IMREAD_COLOR)
        if img is None:
            raise FileFormatError(f"{f}: cannot read the image")
        cams.append(ColorCamera(img[:, :, ::-1], K, tf.invert(T), args.model, dist, mask))
    cloud = read_cloud(args.cloud)
    out, source, report = colorize_cameras(cloud, cams, args.choose, args.depth_tolerance, args.min_sharpness)
    write_cloud(args.output, out)
    for entry, f in zip(report["cameras"], files):
        entry["image"] = f
    if args.report:
        write_json(args.report, report)
    used = sum(c["used"] for c in report["cameras"])
    print(f"{len(out) - report['uncoloured']} of {len(out)} points coloured from {used} of {len(cams)} images "
          f"({args.choose}); wrote {args.output}")
    if report["uncoloured"]:
        status(f"{report['uncoloured']} points seen by no camera keep colour 0")
    return 0
