"""`mapfuse filter IN OUT --config pipeline.yaml`: a YAML filter chain on a point cloud."""

from __future__ import annotations

import argparse

from mapfuse.cli.common import examples, load_yaml, status, write_json


def add_parser(sub) -> None:
    p = sub.add_parser("filter", help="run a YAML filter chain on a point cloud", epilog=examples(
        "mapfuse filter scan.pcd clean.ply --config filters.yaml --report steps.json"))
    p.add_argument("input", help="point cloud to filter (any cloud format)")
    p.add_argument("output", help="filtered cloud (any cloud format; not the input)")
    p.add_argument("--config", required=True, help="YAML with a 'filters' list (see mapfuse.filters.pipeline)")
    p.add_argument("--report", help="write per-filter points in/out and times as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mapfuse.filters.pipeline import FilterPipeline
    from mapfuse.io import read_cloud, write_cloud
    from mapfuse.io.outputs import check_output_file

    check_output_file(args.output, [args.input, args.config], "output")
    if args.report:
        check_output_file(args.report, [args.input, args.config, args.output], "--report")
    pipeline = FilterPipeline.from_dict(load_yaml(args.config), source=args.config)
    cloud = read_cloud(args.input)
    out, report = pipeline.run(cloud)
    for r in report:
        status(f"{r['filter']:20s} {r['points_in']:>9d} -> {r['points_out']:>9d} points  {r['time_s'] * 1e3:8.1f} ms")
    write_cloud(args.output, out)
    if args.report:
        write_json(args.report, {"steps": report})
    print(f"{len(cloud)} -> {len(out)} points written to {args.output}")
    return 0
