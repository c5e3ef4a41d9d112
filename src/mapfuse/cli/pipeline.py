"""`mapfuse pipeline RIG.yaml -o OUT`: the panoramic-camera thesis's filter chain over an RGB-D rig recording."""

from __future__ import annotations

import argparse

from mapfuse.cli.common import examples, load_yaml, progress_disable, status

PRESETS = ("thesis",)  # mapfuse.jobs.pipeline.PRESETS, named here to keep start-up light


def add_parser(sub) -> None:
    p = sub.add_parser(
        "pipeline", help="RGB-D rig frames through the thesis's depth, merge, temporal and plane-fitting filters",
        description=__doc__ + "\n\nThe rig YAML names each camera (depth and colour image globs, K, depth_scale, "
        "T_rig_camera) and the rig's poses; settings: `mapfuse defaults pipeline`.",
        epilog=examples("mapfuse pipeline rig.yaml --preset thesis -o out/",
                        "mapfuse obstacles --clouds 'out/frames/*.ply' --poses out/poses.tum -o levels/"))
    p.add_argument("rig", help="rig YAML (cameras, poses, optional config)")
    p.add_argument("--preset", choices=PRESETS, help="thesis: the thesis's values, its pass-through box included")
    p.add_argument("--config", help="YAML with RigPipelineConfig keys (over the rig file's config and the preset)")
    p.add_argument("--max-frames", type=int, help="process only the first N frames")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier mapfuse output set in the folder")
    p.add_argument("-o", "--output", required=True, help="output folder")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json

    from tqdm import tqdm

    from mapfuse.core.cloud import PointCloud
    from mapfuse.core.errors import InputError
    from mapfuse.filters.grid import voxel_grid
    from mapfuse.io import write_cloud, write_trajectory
    from mapfuse.io.jsonable import jsonable
    from mapfuse.io.outputs import OutputSet, check_output_folder
    from mapfuse.jobs.pipeline import RigPipeline, make_config, read_rig

    rig, file_config = read_rig(args.rig)
    inputs = [args.rig, args.config] + [f for c in rig.cameras for f in c.depth_files + (c.color_files or [])]
    check_output_folder(args.output, [f for f in inputs if f], args.overwrite)
    cfg = make_config(args.preset, {**file_config, **load_yaml(args.config)}, args.config or args.rig)
    n = len(rig.poses)
    if args.max_frames is not None:
        if args.max_frames < 1:
            raise InputError(f"--max-frames must be at least 1, got {args.max_frames}")
        n = min(n, args.max_frames)
    pipe, frames, world = RigPipeline(rig, cfg), [], []
    for i in tqdm(range(n), desc="frames", unit="frame", disable=progress_disable(n < 2)):
        r = pipe.frame(i)
        frames.append(r)
        world.append(r.p_filt.transformed(rig.poses.poses[i]))
    with OutputSet(args.output, inputs=[f for f in inputs if f], overwrite=args.overwrite) as tmp:
        (tmp / "frames").mkdir()
        for i, r in enumerate(frames):
            write_cloud(tmp / "frames" / f"{i:06d}.ply", r.p_filt)
        write_cloud(tmp / "map.ply", voxel_grid(PointCloud.concatenate(world), cfg.map_voxel_m))
        write_trajectory(tmp / "poses.tum", rig.poses.select(slice(0, n)), "tum")
        metrics = {"frames": n, "per_frame": [{"frame": i, "seconds": r.seconds, **r.stages}
                                              for i, r in enumerate(frames)],
                   "median_ms_per_frame": 1e3 * sorted(r.seconds for r in frames)[n // 2]}
        (tmp / "metrics.json").write_text(json.dumps(jsonable(metrics), indent=2) + "\n")
        (tmp / "config.json").write_text(json.dumps({"pipeline": cfg.to_dict(), "preset": args.preset,
                                                     "rig": str(args.rig)}, indent=2) + "\n")
    last = frames[-1].stages
    print(f"{n} frames: {last['merged']} merged -> {last['closest']} filtered -> {last['planes']} planes, "
          f"P_filt {last['p_filt']} / P_prior {last['p_prior']} points (last frame); "
          f"{metrics['median_ms_per_frame']:.0f} ms per frame (median)")
    status(f"wrote results to {args.output}")
    return 0
