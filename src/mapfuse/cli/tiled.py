"""`mapfuse tiled filter|lod`: the filter chain and the level-of-detail build per tile, in parallel on Dask."""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from mapfuse.cli.batch import add_cluster_arguments
from mapfuse.cli.common import examples, load_yaml, ranged, status, write_json
from mapfuse.core.errors import InputError

WORK_DIR = ".tiled-work"  # the tiles between filter steps, inside the output set's staging folder


def add_parser(sub) -> None:
    p = sub.add_parser("tiled", help="filter chain / LOD build per tile in parallel (large clouds, tile indexes)",
                       description="Cut a cloud (or a survey's tile index from `mapfuse index`) into square tiles "
                       "and run the filter chain or the LOD build per tile on Dask workers. The workers write "
                       "into the output folder's staging folder beside it: with --scheduler it must lie on a file "
                       "system every worker sees.")
    tsub = p.add_subparsers(dest="tiled_command", metavar="STEP", required=True)
    f = tsub.add_parser("filter", help="the YAML filter chain per tile with halos (= the single-process result)",
                        epilog=examples("mapfuse tiled filter survey_index.json --config chain.yaml -o clean/ "
                                        "--tile-size 600 --halo 30",
                                        "mapfuse tiled filter big.las --config chain.yaml -o clean/ --lod potree"))
    _common(f)
    f.add_argument("--config", required=True, help="YAML with a 'filters' list (tileable steps only)")
    f.add_argument("--halo", type=ranged(float, lo=0.0), required=True,
                   help="overlap margin read from the neighbour tiles (>= voxel size and radius)")
    f.add_argument("--lod", nargs="+", choices=("potree", "copc"),
                   help="also build each filtered tile's octree into OUT/lod/ (tileset.json)")
    f.add_argument("--format", default="las", choices=("las", "laz", "ply", "pcd", "npy"),
                   help="format of the filtered tile files")
    f.set_defaults(func=run_filter)
    lod = tsub.add_parser("lod", help="one LOD octree per tile in parallel and a tileset.json",
                          epilog=examples("mapfuse tiled lod survey_index.json -o survey_lod/ --tile-size 600 "
                                          "--format potree copc"))
    _common(lod)
    lod.add_argument("--format", nargs="+", choices=("potree", "copc"), default=["potree"], help="default potree")
    lod.set_defaults(func=run_lod)


def _common(p) -> None:
    from mapfuse.cli.lod import add_lod_options

    p.add_argument("source", help="tile index JSON (`mapfuse index`; workers read their tiles) or a cloud file")
    p.add_argument("-o", "--output", required=True, help="output folder (a whole output set)")
    p.add_argument("--tile-size", type=ranged(float, lo=0.0, lo_open=True), required=True,
                   help="x/y edge of a tile, in the cloud's units")
    add_cluster_arguments(p)
    add_lod_options(p)


def _source(path: str):
    """A tile index (read by the workers) or a whole cloud (read here, scattered by tile)."""
    from mapfuse.distributed.tiles import load_index
    from mapfuse.io import read_cloud

    if Path(path).suffix.lower() == ".json":
        return load_index(path)
    return read_cloud(path)


def _cluster(args):
    from mapfuse.distributed.cluster import ClusterConfig, dask_client

    return dask_client(ClusterConfig(scheduler=args.scheduler, workers=args.workers, memory_limit=args.memory_limit))


def run_filter(args: argparse.Namespace) -> int:
    from mapfuse.cli.lod import lod_config_from_args
    from mapfuse.distributed.tiled import TiledConfig, check_pipeline, tiled_filter
    from mapfuse.distributed.tiled_lod import tiled_lod
    from mapfuse.filters.pipeline import FilterPipeline
    from mapfuse.io.outputs import OutputSet

    pipeline = FilterPipeline.from_dict(load_yaml(args.config), source=args.config)
    cfg = TiledConfig(tile_size=args.tile_size, halo=args.halo)
    check_pipeline(pipeline, cfg)  # before a cluster starts
    lod_cfg = lod_config_from_args(args) if args.lod else None
    out_set = OutputSet(args.output, inputs=[args.source, args.config], overwrite=args.overwrite).check()
    source = _source(args.source)
    with _cluster(args) as client, out_set as folder:
        res = tiled_filter(source, pipeline, cfg, client, workdir=folder / WORK_DIR)
        try:
            files = res.write(client, folder / "tiles", args.format)
            if args.lod:
                lod = tiled_lod(res, folder / "lod", client, formats=tuple(args.lod), lod_config=lod_cfg)
        finally:
            res.cleanup()
        write_json(folder / "report.json", {"source": args.source, "tiled": cfg.to_dict(),
                                            "grid": {"origin": list(res.grid.origin), "shape": list(res.grid.shape)},
                                            "steps": res.report, "files": sorted(f.name for f in files)})
    for r in res.report:
        status(f"{r['filter']:20s} -> {r['points_out']:>10d} points")
    extra = f", LOD of {len(lod.folders)} tiles in {Path(args.output) / 'lod'}" if args.lod else ""
    print(f"{res.report[-1]['points_out']} points in {len(files)} tiles ({res.grid.shape[0]} x {res.grid.shape[1]} "
          f"grid) written to {Path(args.output) / 'tiles'}{extra}")
    return 0


def run_lod(args: argparse.Namespace) -> int:
    from mapfuse.cli.lod import lod_config_from_args
    from mapfuse.distributed.tiled import TiledConfig, tiled_filter
    from mapfuse.distributed.tiled_lod import tiled_lod
    from mapfuse.distributed.tiles import TileIndex
    from mapfuse.filters.pipeline import FilterPipeline
    from mapfuse.io.outputs import OutputSet

    lod_cfg = lod_config_from_args(args)
    out_set = OutputSet(args.output, inputs=[args.source], overwrite=args.overwrite).check()
    source = _source(args.source)
    with _cluster(args) as client, out_set as folder:
        if isinstance(source, TileIndex):
            res = tiled_lod(source, folder, client, tile_size=args.tile_size, formats=tuple(args.format),
                            lod_config=lod_cfg)
        else:  # a cloud file: cut into tiles here (an empty chain), each tile's octree built where it lies
            if len(source) == 0:
                raise InputError(f"{args.source}: no points")
            cut = tiled_filter(source, FilterPipeline([]), TiledConfig(args.tile_size, 0.0), client)
            res = tiled_lod(cut, folder, client, formats=tuple(args.format), lod_config=lod_cfg)
        shutil.rmtree(folder / WORK_DIR, ignore_errors=True)
    t = res.tileset
    print(f"{t['points']} points in {len(t['tiles'])} tile octrees ({', '.join(args.format)}) -> "
          f"{Path(args.output) / 'tileset.json'}")
    return 0
