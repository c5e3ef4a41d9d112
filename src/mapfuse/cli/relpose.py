"""`mapfuse relpose A B --calib CALIB`: relative pose of two images (R, t direction, inliers); with
--right-a (A's stereo partner) the metric translation."""

from __future__ import annotations

import argparse

from mapfuse.cli.common import status, write_json


def add_parser(sub) -> None:
    p = sub.add_parser("relpose", help="relative pose between two images (T_b_a: camera a -> camera b)")
    p.add_argument("image_a", help="first image (camera a)")
    p.add_argument("image_b", help="second image (camera b)")
    p.add_argument("--calib", required=True, help="calibration (KITTI calib.txt, EuRoC / KITTI / mapfuse yaml)")
    p.add_argument("--right-a", help="the right image of A's stereo pair: metric translation by stereo + PnP")
    p.add_argument("-o", "--output", help="write the result as JSON to this file")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from mapfuse.vo.images import load_calibration, read_image
    from mapfuse.vo.relpose import relpose_pair, relpose_stereo

    from mapfuse.io.outputs import check_output_file

    if args.output:
        check_output_file(args.output, [args.image_a, args.image_b, args.right_a, args.calib], "-o/--output")
    calib = load_calibration(args.calib, monocular=not args.right_a)
    a, b = read_image(args.image_a, grey=True), read_image(args.image_b, grey=True)
    if args.right_a:
        res = relpose_stereo(a, read_image(args.right_a, grey=True), b, calib)
    else:
        res = relpose_pair(a, b, calib)
    d = res.to_dict()
    np.set_printoptions(precision=6, suppress=True)
    print(f"model {d['model']}: {d['inliers']} inliers of {d['matches']} matches")
    print(f"rotation {d['rotation_deg']:.4f} deg, rotation vector [deg] {np.round(d['rotation_vector_deg'], 4).tolist()}")
    if d["rotation_sigma_deg"] is not None:
        print(f"rotation sigma about x, y, z [deg] {np.round(d['rotation_sigma_deg'], 4).tolist()} (first order)")
    print(f"translation direction {np.round(d['translation_direction'], 5).tolist()}")
    if res.metric:
        print(f"translation [m] {np.round(d['translation_m'], 4).tolist()} (|t| = {np.linalg.norm(d['translation_m']):.4f} m)")
    print("T_b_a:")
    print(np.array(d["T_b_a"]))
    if args.output:
        write_json(args.output, d)
        status(f"wrote {args.output}")
    return 0
