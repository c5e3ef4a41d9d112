"""The level-of-detail build per tile, in parallel: one octree (Potree 2.0 and/or COPC) per grid tile and a
``tileset.json`` naming each tile's folder, bounds and point count.

Every point belongs to exactly one grid tile (half-open cells, as the tiled filter chain cuts them), so the
tiles' hierarchies together hold every input point once and need no halo: an octree's inner nodes are
voxel averages of its own points only, which is what a tileset viewer draws per tile (3D Tiles and
Potree's multi-cloud scenes load one hierarchy per tile the same way). Each tile is built by
``mapfuse.lod.output.write_lod`` on a worker, from its points read there (a tile index) or held there
(a tiled filter result), into a staging folder; the caller publishes the whole set.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapfuse.core.errors import InputError
from mapfuse.lod.config import LodConfig

TILESET_FILE = "tileset.json"
TILESET_FORMAT = "mapfuse-tileset 1"


@dataclass
class TiledLodResult:
    tileset: dict  # what tileset.json holds
    folders: list[Path]

    @property
    def points(self) -> int:
        return int(sum(t["points"] for t in self.tileset["tiles"]))


def tile_name(t) -> str:
    return f"tile_{t[0]}_{t[1]}"


def build_tile_lod(held, out_dir: str, formats: tuple[str, ...], lod_cfg: dict, name: str) -> dict | None:
    """One tile's octree into ``out_dir`` (on a worker); None for a tile without points."""
    from mapfuse.distributed.tiled import ORDER, _load, _sorted
    from mapfuse.lod.output import write_lod

    if len(held) == 0:
        return None
    cloud = _load(held)
    if ORDER in cloud.extra:  # the single-process order: the same octree whichever worker built it
        cloud = _sorted(cloud)
        cloud.extra.pop(ORDER)
    # overwrite: a retried task (its worker lost after the rename) finds its own earlier folder
    res = write_lod(cloud, out_dir, tuple(formats), LodConfig(**lod_cfg), overwrite=True, name=name)
    return res.to_dict()


def _read_and_build(index_dict: dict, grid, t, out_dir: str, formats, lod_cfg: dict, name: str) -> dict | None:
    from mapfuse.distributed.tiled import _read_core_points

    return build_tile_lod(_read_core_points(index_dict, grid, t), out_dir, formats, lod_cfg, name)


def tiled_lod(source, folder: str | Path, client, tile_size: float | None = None,
              formats: tuple[str, ...] = ("potree",), lod_config: LodConfig | None = None,
              name: str = "map") -> TiledLodResult:
    """One LOD hierarchy per tile of ``source`` into ``folder`` (an empty staging folder every worker can
    write) and ``folder/tileset.json``. ``source``: a TileIndex (workers read their tiles; needs
    ``tile_size``) or a :class:`~mapfuse.distributed.tiled.TiledResult` (its tiles as they are)."""
    from mapfuse.distributed.tiled import TiledResult, TileGrid
    from mapfuse.distributed.tiles import TileIndex

    cfg = (lod_config or LodConfig()).validate()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if isinstance(source, TileIndex):
        if tile_size is None:
            raise InputError("tiled LOD from a tile index needs a tile size")
        grid = TileGrid.covering(source.mins, source.maxs, tile_size)
        spec = source.to_dict()
        futs = {t: client.submit(_read_and_build, spec, grid, t, str(folder / tile_name(t)), formats, cfg.to_dict(),
                                 name, pure=False) for t in grid.tiles()}
        crs = source.crs_wkt
    elif isinstance(source, TiledResult):
        grid = source.grid
        futs = {t: client.submit(build_tile_lod, f, str(folder / tile_name(t)), formats, cfg.to_dict(), name,
                                 pure=False) for t, f in source.futures.items()}
        crs = None
    else:
        raise InputError(f"tiled LOD needs a tile index or a tiled result, got {type(source).__name__}")
    results = dict(zip(futs, client.gather(list(futs.values()))))
    tiles = []
    for t, r in results.items():
        if r is None:
            continue
        lo, hi = grid.core_box(t)
        tiles.append({"name": tile_name(t), "grid_index": list(t), "folder": tile_name(t),
                      "cell_min": [None if np.isinf(v) else float(v) for v in lo],
                      "cell_max": [None if np.isinf(v) else float(v) for v in hi],
                      "bounds_min": r["bounds_min"], "bounds_max": r["bounds_max"], "points": r["points"],
                      "nodes": r["nodes"], "depth": r["depth"], "spacing": r["spacing"],
                      "potree": f"{tile_name(t)}/metadata.json" if "potree" in formats else None,
                      "copc": f"{tile_name(t)}/{name}.copc.laz" if "copc" in formats else None})
    if not tiles:
        raise InputError("tiled LOD: every tile is empty")
    tileset = {"format": TILESET_FORMAT, "grid": {"origin": list(grid.origin), "tile_size": grid.size,
                                                  "shape": list(grid.shape)},
               "crs_wkt": crs, "formats": list(formats), "lod_config": cfg.to_dict(),
               "bounds_min": np.min([t["bounds_min"] for t in tiles], axis=0).tolist(),
               "bounds_max": np.max([t["bounds_max"] for t in tiles], axis=0).tolist(),
               "points": int(sum(t["points"] for t in tiles)), "tiles": tiles}
    (folder / TILESET_FILE).write_text(json.dumps(tileset, indent=1) + "\n")
    return TiledLodResult(tileset, [folder / t["folder"] for t in tiles])


__all__ = ["TiledLodResult", "tiled_lod", "build_tile_lod", "TILESET_FILE"]
