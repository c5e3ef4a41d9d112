"""`mapfuse lod`: build the level-of-detail octree of a map as Potree 2.0 and/or COPC."""

from __future__ import annotations

import argparse
from pathlib import Path

from mapfuse.cli.common import load_yaml, progress_disable, status

EXAMPLES = """examples:
  mapfuse lod fused_map.ply -o map_lod                      # Potree 2.0 folder
  mapfuse lod tile.las -o tile_lod --format copc            # tile_lod/tile.copc.laz
  mapfuse lod big.laz -o big_lod --format potree copc --budget 50000
"""


def add_parser(sub) -> None:
    p = sub.add_parser("lod", help="build the level-of-detail octree of a map (Potree 2.0 / COPC)",
                       epilog=EXAMPLES)
    p.add_argument("map", help="point cloud (las/laz/npy streamed; ply/pcd/xyz/... read whole)")
    p.add_argument("-o", "--output", required=True, help="output folder (must not exist unless --overwrite)")
    p.add_argument("--format", nargs="+", choices=("potree", "copc"), default=["potree"], help="default potree")
    add_lod_options(p)
    p.set_defaults(func=run)


def add_lod_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--budget", type=int, help="points per node before it is split (default 20000)")
    p.add_argument("--lod-config", help="YAML file with LodConfig keys; flags override it")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")


def lod_config_from_args(args: argparse.Namespace):
    from mapfuse.lod import LodConfig

    return LodConfig.from_dict(load_yaml(args.lod_config), args.lod_config or "LodConfig", node_budget=args.budget)


class ProgressBars:
    """One tqdm bar per build stage on stderr."""

    NAMES = {"count": "counting", "partition": "partitioning", "build": "building nodes"}

    def __init__(self, total: int | None = None) -> None:
        self.total, self.stage, self.bar = total, None, None

    def __call__(self, stage: str, n: int) -> None:
        from tqdm import tqdm

        if stage == "start":
            self.total = n
            return
        if stage != self.stage:
            self.close()
            self.stage = stage
            self.bar = tqdm(total=self.total, desc=self.NAMES.get(stage, stage), unit="pt", unit_scale=True,
                            leave=False, mininterval=0.5, disable=progress_disable())
        self.bar.update(n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def build(map_path, out, formats, cfg, overwrite: bool, extra_files: dict[str, str] | None = None):
    from mapfuse.lod.output import write_lod

    bars = ProgressBars()
    try:
        return write_lod(map_path, out, tuple(formats), cfg, bars, overwrite, name=Path(str(map_path)).stem or "map",
                         extra_files=extra_files)
    finally:
        bars.close()


def run(args: argparse.Namespace) -> int:
    cfg = lod_config_from_args(args)
    res = build(args.map, args.output, args.format, cfg, args.overwrite)
    print(f"{res.points} points ({res.dropped_nonfinite} non-finite left out) -> {res.nodes} nodes, "
           f"{res.leaves} leaves, depth {res.depth}, in {res.seconds:.1f} s "
           f"({res.points / max(res.seconds, 1e-9) / 1e6:.2f} M points/s); wrote {args.output}")
    return 0
