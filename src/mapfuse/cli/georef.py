"""`mapfuse georef`: geo-reference a moving robot's map and trajectory against a reference map."""

from __future__ import annotations

import argparse
from dataclasses import fields
from pathlib import Path

from mapfuse.cli.common import examples, load_yaml, positive_float, status
from mapfuse.core.choices import REGISTRATION_METHODS as METHODS
from mapfuse.core.choices import TRAJECTORY_FORMATS
from mapfuse.core.errors import InputError


def add_parser(sub) -> None:
    p = sub.add_parser("georef", help="register a moving map to a geo-referenced one and geo-reference its trajectory",
                       epilog=examples(
                           "mapfuse georef --reference tile.las --moving drone.ply --trajectory drone.tum -o out/",
                           "mapfuse georef --reference ref.ply --crs EPSG:32633 --moving m.ply --trajectory t.tum "
                           "--ground-truth gt.tum --init guess.txt -o out/ --overwrite"))
    p.add_argument("--reference", required=True, help="geo-referenced map (any cloud format)")
    p.add_argument("--moving", help="the other robot's map, in its own frame (or --moving-images)")
    p.add_argument("--trajectory", help="the moving robot's trajectory, in the moving map's frame")
    p.add_argument("--moving-images", help="instead of --moving/--trajectory: the moving robot's camera images "
                   "(folder, glob or video); mapfuse vo makes its map and trajectory (needs --calib)")
    p.add_argument("--calib", help="calibration of --moving-images (any format `mapfuse vo` reads)")
    p.add_argument("--right-images", help="right images for --moving-images: stereo VO (metric)")
    p.add_argument("--ground-truth", help="ground-truth trajectory of the moving robot in the reference frame")
    p.add_argument("--trajectory-format", choices=TRAJECTORY_FORMATS, help="when the extension does not tell")
    p.add_argument("--init", help="rough T_reference_moving (4x4 similarity text file)")
    p.add_argument("--method", choices=METHODS, help="fine registration method (default gicp)")
    p.add_argument("--no-scale", action="store_true", help="the moving map is metric: estimate SE(3) only")
    p.add_argument("--units-per-metre", type=positive_float,
                   help="reference units per metre (default: from the reference's CRS, else 1); an override")
    p.add_argument("--crs", help="CRS of the reference when its file names none, e.g. EPSG:32633 (pyproj syntax)")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier run in the output folder")
    p.add_argument("--config", help="YAML file with GeorefConfig keys (`mapfuse defaults georef`); flags override it")
    p.add_argument("-o", "--output", required=True, help="output folder")
    p.add_argument("--lod", action="store_true", help="also write OUTPUT/viewer: the fused map's octree and web page")
    p.set_defaults(func=run)


def config_from_args(args: argparse.Namespace):
    from mapfuse.jobs.georef import GeorefConfig

    data = load_yaml(args.config)
    known = {f.name for f in fields(GeorefConfig)}
    for key in data:
        if key not in known:
            raise InputError(f"{args.config}: unknown key {key!r}; known: {', '.join(sorted(known))}")
    fine_method = (data.get("fine_config") or {}).get("method") if isinstance(data.get("fine_config"), dict) else None
    if "fine_method" in data and fine_method is not None and fine_method != data["fine_method"]:
        raise InputError(f"{args.config}: fine_method {data['fine_method']!r} and fine_config.method "
                         f"{fine_method!r} disagree; set one of them")
    # flags given on the command line override the file; unset flags leave the file's values
    if args.method is not None:
        data["fine_method"] = args.method
        if isinstance(data.get("fine_config"), dict) and "method" in data["fine_config"]:
            data["fine_config"] = {**data["fine_config"], "method": args.method}
    if args.no_scale:
        data["with_scale"] = False
    if args.units_per_metre is not None:
        data["units_per_metre"] = args.units_per_metre
    try:  # nested keys are checked here too: a bad one is named now, not after minutes of work
        return GeorefConfig(**data)
    except InputError as exc:
        raise InputError(f"{args.config}: {exc}" if args.config else str(exc)) from None


def run(args: argparse.Namespace) -> int:
    from mapfuse.io import read_cloud, read_trajectory, read_transform
    from mapfuse.io.outputs import OutputSet
    from mapfuse.jobs.geo_outputs import resolve_geo
    from mapfuse.jobs.georef import georeference, write_outputs

    inputs = [args.reference, args.moving, args.trajectory, args.ground_truth, args.init, args.config,
              args.moving_images, args.right_images, args.calib]
    OutputSet(args.output, inputs=inputs, overwrite=args.overwrite).check()  # before any work
    cfg = config_from_args(args)
    geo = resolve_geo(args.reference, args.crs)
    if geo is not None and args.units_per_metre is None and "units_per_metre" not in load_yaml(args.config):
        cfg.units_per_metre = geo.units_per_metre
    ref = read_cloud(args.reference)
    vo = None
    if args.moving_images:
        vo = moving_from_images(args)
        mov, traj = vo.map, vo.trajectory
    elif not (args.moving and args.trajectory):
        raise InputError("give --moving and --trajectory, or --moving-images with --calib")
    else:
        mov = read_cloud(args.moving)
        traj = read_trajectory(args.trajectory, args.trajectory_format)
    gt = read_trajectory(args.ground_truth, args.trajectory_format) if args.ground_truth else None
    init = read_transform(args.init) if args.init else None
    status(f"reference {len(ref)} points, moving {len(mov)} points, trajectory {len(traj)} poses")
    res = georeference(ref, mov, traj, gt, init, cfg)
    if geo is not None:
        res.metrics["crs"] = geo.describe()
    extras = []
    if vo is not None:  # inside the output set: a failed run leaves nothing behind, a kill no half of it
        extras.append(lambda tmp: write_vo_folder(args, vo, tmp / "vo"))
    if args.lod:
        extras.append(lambda tmp: write_viewer(tmp / "viewer", ref, res, gt))
    written = write_outputs(res, ref, mov, args.output, gt, {"command": vars_for_config(args)},
                            overwrite=args.overwrite, inputs=inputs, geo=geo, extra_writers=extras)
    print_summary(res.metrics)
    status(f"wrote {len(written)} files to {args.output}")
    return 0


def write_viewer(folder: Path, ref, res, gt) -> None:
    """OUTPUT/viewer: the fused map's LOD octree with the georeferenced (and ground-truth) trajectory."""
    from mapfuse.cli.lod import ProgressBars
    from mapfuse.jobs.georef import fused_map
    from mapfuse.viewer import export_map_viewer

    tracks = {"moving (georeferenced)": res.trajectory.positions}
    if gt is not None:
        tracks["ground truth"] = gt.positions
    bars = ProgressBars()
    try:
        export_map_viewer(folder, fused_map(ref, res.moving_georeferenced), tracks,
                          "mapfuse georef: fused map", overwrite=True, progress=bars)
    finally:
        bars.close()
    status(f"map viewer in OUTPUT/{folder.name}/ (`mapfuse view OUTPUT/{folder.name}/lod`, or any static web server)")


def moving_from_images(args: argparse.Namespace):
    """Run the VO on the moving robot's images: its sparse map and camera trajectory, in its own frame."""
    from mapfuse.vo.images import load_calibration
    from mapfuse.vo.pipeline import run_vo

    if args.moving or args.trajectory:
        raise InputError("--moving-images replaces --moving and --trajectory; give one or the other")
    if not args.calib:
        raise InputError("--moving-images needs --calib")
    vo = run_vo(args.moving_images, load_calibration(args.calib, monocular=not args.right_images),
                args.right_images)
    status(f"VO: {len(vo.trajectory)} of {len(vo.frames)} frames posed, {len(vo.map)} map points")
    return vo


def write_vo_folder(args: argparse.Namespace, vo, folder: Path) -> None:
    from mapfuse.vo.output import write_vo_files

    write_vo_files(vo, folder, {"moving_images": args.moving_images, "calib": args.calib,
                                  "right_images": args.right_images})


def vars_for_config(args: argparse.Namespace) -> dict:
    return {k: v for k, v in vars(args).items() if k != "func"}


def print_summary(metrics: dict) -> None:
    from mapfuse.synthetic.demo import paper_table

    reg = metrics["registration"]
    print(f"T_reference_moving: scale {metrics['scale']:.6f}, fitness {reg['fitness']:.3f}, "
          f"inlier rmse {reg['inlier_rmse']:.4f} m, consensus {reg['consensus']}, start: {reg['chosen_start']}")
    if "trajectory" in metrics:
        print(paper_table(metrics))
