"""`mapfuse index`: a tile index (bounds, point counts, CRS) over a folder of LAS/LAZ/COPC tiles."""

from __future__ import annotations

import argparse

from mapfuse.cli.common import write_json


def add_parser(sub) -> None:
    p = sub.add_parser("index", help="index a folder of LAS/LAZ/COPC tiles (bounds, point counts, one CRS)",
                       description="Index a reference survey cut into tiles, for `mapfuse batch georef --reference`.",
                       epilog="example: mapfuse index survey_tiles/ -o survey_index.json")
    p.add_argument("tiles", help="folder of .las/.laz/.copc.laz tiles sharing one CRS")
    p.add_argument("-o", "--output", required=True, help="index JSON to write")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mapfuse.distributed.tiles import build_index
    from mapfuse.io.outputs import check_output_file

    check_output_file(args.output, [args.tiles], "-o/--output")  # before the tiles are read
    index = build_index(args.tiles)
    write_json(args.output, index.to_dict())
    copc = sum(t.copc for t in index.tiles)
    print(f"indexed {len(index.tiles)} tiles ({copc} COPC), {index.point_count} points -> {args.output}")
    return 0
