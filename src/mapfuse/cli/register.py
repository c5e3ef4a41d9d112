"""`mapfuse register SOURCE TARGET`: fine registration, or global + fine with --global."""

from __future__ import annotations

import argparse

from mapfuse.cli.common import (
    examples,
    finite_float,
    nonnegative_float,
    positive_float,
    positive_int,
    ranged,
    status,
    write_json,
)
from mapfuse.core.choices import CLOUD_FORMATS
from mapfuse.core.choices import REGISTRATION_METHODS as METHODS
from mapfuse.core.choices import ROBUST_KERNELS as KERNELS
from mapfuse.core.errors import DegenerateGeometryError, RegistrationError

# beyond 1e9 units (a million km in metres) the neighbour search's squared radii overflow
MAX_DISTANCE = ranged(float, 0.0, 1e9, lo_open=True)


def add_parser(sub) -> None:
    p = sub.add_parser("register", help="register SOURCE onto TARGET (T_target_source)", epilog=examples(
                           "mapfuse register source.ply target.ply --init guess.txt -o result.json",
                           "mapfuse register scan.pcd map.pcd --global --method gicp --output-cloud aligned.ply",
                           "mapfuse register mono_map.ply lidar.ply --global --scale"),
                       description="Estimate T_target_source, which maps SOURCE points into the TARGET frame.")
    p.add_argument("source", help="cloud to move (any cloud format)")
    p.add_argument("target", help="cloud that stays (any cloud format)")
    p.add_argument("--method", choices=METHODS, default="gicp", help="fine registration method")
    p.add_argument("--scale", action="store_true", help="estimate a similarity (Sim(3)) instead of SE(3)")
    p.add_argument("--global", dest="use_global", action="store_true",
                   help="no initial guess needed: global feature registration, then fine")
    p.add_argument("--init", help="initial guess: text file with a 4x4 (or 3x4) T_target_source")
    p.add_argument("--voxel", type=nonnegative_float, help="voxel size for downsampling (target units); 0 disables")
    p.add_argument("--max-distance", type=MAX_DISTANCE, help="maximum correspondence distance, (0, 1e9] "
                   "(default: from the voxel size)")
    p.add_argument("--max-iterations", type=positive_int, help="ICP iterations at most (default: 50, and up to 150 more while the cost still falls)")
    p.add_argument("--kernel", choices=KERNELS, help="robust kernel (default: none; cauchy with --global)")
    p.add_argument("--kernel-scale", type=positive_float, help="robust kernel width (default: from the data)")
    p.add_argument("--pyramid", type=positive_int, help="coarse-to-fine voxel pyramid levels (default: 1; 3 with --global)")
    for who in ("source", "target"):
        p.add_argument(f"--{who}-viewpoint", type=finite_float, nargs=3, metavar=("X", "Y", "Z"),
                       help=f"sensor position in the {who} cloud's frame (a single scan); orients normals and, "
                            "with --global, rejects alignments that put points where a sensor saw empty space")
    p.add_argument("--format", choices=CLOUD_FORMATS, help="input format when the extension does not tell")
    p.add_argument("--output-cloud", help="write the transformed source here")
    p.add_argument("-o", "--output", help="write the result as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from mapfuse.core import transforms as tf
    from mapfuse.io import read_cloud, read_transform, write_cloud
    from mapfuse.io.outputs import check_output_file
    from mapfuse.registration import FineConfig, GlobalConfig, register, register_coarse_to_fine

    inputs = [args.source, args.target, args.init]
    if args.output_cloud:
        check_output_file(args.output_cloud, inputs, "--output-cloud")
    if args.output:
        check_output_file(args.output, inputs + [args.output_cloud], "-o/--output")
    src = read_cloud(args.source, args.format)
    tgt = read_cloud(args.target, args.format)
    status(f"source {len(src)} points, target {len(tgt)} points")
    init = read_transform(args.init) if args.init else None
    fine = FineConfig(method=args.method, with_scale=args.scale, voxel_size=args.voxel,
                      max_correspondence_distance=args.max_distance, max_iterations=args.max_iterations,
                      kernel=args.kernel, kernel_scale=args.kernel_scale, pyramid_levels=args.pyramid,
                      source_viewpoint=args.source_viewpoint, target_viewpoint=args.target_viewpoint)
    refusal = None  # the error to exit with, raised only after the result file is written
    if args.use_global:
        res = register_coarse_to_fine(src, tgt, init=init, with_scale=args.scale, global_config=GlobalConfig(
            source_viewpoint=args.source_viewpoint, target_viewpoint=args.target_viewpoint),
                                      fine_config=fine)
        out = res.to_dict()
        fine_res = res.fine_result
        trusted = res.trustworthy
        if not trusted:
            refusal = RegistrationError(f"registration unreliable: {res.reason}")
        if res.global_result is not None:
            status(f"global: consensus {res.global_result.consensus}, fitness {res.global_result.fitness:.3f}, "
                   f"{res.global_result.time_s:.2f} s; chosen start: {res.chosen}")
    else:
        fine_res = register(src, tgt, init=init, config=fine)
        out = fine_res.to_dict()
        # a cost that stopped falling (the lowest-cost pose returned) is an answer, not a refusal
        trusted = (fine_res.converged or fine_res.stopped_improving) and not fine_res.degenerate
        if fine_res.stopped_improving:
            status(f"note: {fine_res.reason}")
        if fine_res.degenerate:
            refusal = DegenerateGeometryError(
                f"registration unreliable: the geometry leaves {len(fine_res.degenerate_directions)} "
                "direction(s) unconstrained (a plane or a line?)")
        elif not fine_res.converged and not fine_res.stopped_improving:
            refusal = RegistrationError(f"registration did not converge within {fine_res.iterations} iterations")
    # flatten the headline fields so every result file has them at the top level
    headline = fine_res.to_dict()
    for key in ("T_target_source", "scale", "rotation", "translation", "fitness", "inlier_rmse", "iterations",
                "converged", "covariance", "covariance_about", "covariance_point", "std"):
        out.setdefault(key, headline[key])
    out["converged"] = bool(fine_res.converged)
    out["trusted"] = bool(trusted)
    out["time_s"] = float(out.get("time_per_stage_s", {}).get("total_s", headline["time_s"]))
    T = np.asarray(out["T_target_source"])
    s, R, t = tf.sim3_decompose(T)
    ang = np.degrees(np.linalg.norm(tf.so3_log(R)))
    print(f"T_target_source ({fine_res.method}{', with scale' if args.scale else ''}): "
          f"rotation {ang:.3f} deg, translation [{t[0]:.4f} {t[1]:.4f} {t[2]:.4f}], scale {s:.6f}")
    sd = fine_res.standard_deviations
    print(f"fitness {fine_res.fitness:.3f}, inlier rmse {fine_res.inlier_rmse:.4g}, "
          f"{fine_res.iterations} iterations, converged: {fine_res.reason}, {out['time_s']:.3f} s; "
          f"std about the source centroid: {np.max(sd['rotation_deg']):.3g} deg, {np.max(sd['translation_m']):.3g} m")
    # written refused or not (the flags and the exit code say which), except when the geometry leaves
    # directions free: the pose is then arbitrary along them and no file should carry it
    if args.output and not fine_res.degenerate:
        write_json(args.output, out)
    if refusal is not None:
        raise refusal
    if args.output_cloud:
        write_cloud(args.output_cloud, src.transformed(T))
    return 0
