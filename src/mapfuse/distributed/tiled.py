"""The filter chain run per tile in parallel, with halos, giving the single-process result point for point.

The cloud is cut into a grid of square tiles in x/y. A tile *holds* the points of its cell; each step of
the chain is one Dask task per tile that sees its own points plus its neighbours' points within ``halo``
of its cell, and decides only for the points it owns. Why the result equals the untiled chain:

- pass-through is per point;
- voxel grid: the grid corner is the whole cloud's (a reduction over the tiles before the step), a voxel
  belongs to the tile that holds its centre cell, and a halo >= the voxel size holds all its points.
  Points are summed in the same order as in one process (every point carries its position in the
  untiled order), so the voxel means are bitwise equal;
- radius outlier removal with an explicit radius <= halo sees every neighbour that counts;
- statistical outlier removal: each tile checks that the k-th neighbour of every point it owns lies
  inside its halo (else a clear error asks for a larger one), the global mean and deviation of the
  neighbour distances are combined from per-tile moments, then every tile applies the same threshold.

Filters that look at the whole cloud at once (keep_closest, clusters, plane_fitting) are refused.
Memory per task: one tile and its 8 neighbours (their points are sent whole and cut to the halo on the
worker). Between steps a tile's result either stays in the workers' memory (the default: the workers
together hold the whole cloud) or, with a ``workdir``, is written to one file per tile and step and the
scheduler holds only its path and count (:class:`SpilledTile`): a worker then holds at most the tiles of
the tasks it runs, so its memory is bounded by the tile size whatever the cloud's size. A ``workdir``
must be visible to every worker (a shared file system on a remote cluster); see BENCHMARKS.md.
"""

from __future__ import annotations

import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import InputError
from mapfuse.filters.grid import pass_through, voxel_grid
from mapfuse.filters.outliers import radius_outlier_removal
from mapfuse.filters.pipeline import FilterPipeline, FilterStep
from mapfuse.geometry.neighbors import NeighborIndex

ORDER = "_untiled_order"  # extra field: the point's position in the single-process order (lexicographic rows)
CORE = "_core"
TILEABLE = ("pass_through", "voxel", "radius_outlier", "statistical_outlier")


@dataclass
class TiledConfig:
    tile_size: float  # x/y edge of a tile, in cloud units
    halo: float  # overlap margin read from the neighbours; must cover the chain's reach (checked per step)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class TileGrid:
    origin: tuple[float, float]
    size: float
    shape: tuple[int, int]

    @classmethod
    def covering(cls, mins, maxs, size: float) -> TileGrid:
        if not size > 0:
            raise InputError(f"tile size must be positive, got {size}")
        n = np.maximum(np.ceil((np.asarray(maxs[:2]) - mins[:2]) / size).astype(int), 1)
        return cls((float(mins[0]), float(mins[1])), float(size), (int(n[0]), int(n[1])))

    def cell_of(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) tile indices; points beyond the grid belong to its border tiles."""
        ij = np.floor((points[:, :2] - np.asarray(self.origin)) / self.size).astype(np.int64)
        return np.clip(ij, 0, np.asarray(self.shape) - 1)

    def tiles(self) -> list[tuple[int, int]]:
        return [(i, j) for i in range(self.shape[0]) for j in range(self.shape[1])]

    def neighbours(self, t: tuple[int, int]) -> list[tuple[int, int]]:
        return [(i, j) for i in range(t[0] - 1, t[0] + 2) for j in range(t[1] - 1, t[1] + 2)
                if 0 <= i < self.shape[0] and 0 <= j < self.shape[1]]

    def core_box(self, t: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """The tile's cell; border tiles reach to infinity, as ``cell_of`` clips."""
        lo = np.asarray(self.origin) + np.asarray(t) * self.size
        hi = lo + self.size
        lo = np.where(np.asarray(t) == 0, -np.inf, lo)
        hi = np.where(np.asarray(t) == np.asarray(self.shape) - 1, np.inf, hi)
        return lo, hi


def check_pipeline(pipeline: FilterPipeline, cfg: TiledConfig) -> None:
    if not 0 <= cfg.halo <= cfg.tile_size:
        raise InputError(f"halo must lie in [0, tile size {cfg.tile_size}], got {cfg.halo}")
    for i, step in enumerate(pipeline.steps):
        where = f"filters[{i}] ({step.name})"
        if step.name not in TILEABLE:
            raise InputError(f"{where} looks at the whole cloud at once and cannot run per tile; "
                             f"tileable: {', '.join(TILEABLE)}")
        if step.name == "voxel" and step.params.get("size", 0) > cfg.halo:
            raise InputError(f"{where}: voxel size {step.params['size']} exceeds the halo {cfg.halo}")
        if step.name == "radius_outlier":
            r = step.params.get("radius")
            if r is None:
                raise InputError(f"{where}: give an explicit radius in tiled mode (the default is a whole-cloud "
                                 "statistic)")
            if r > cfg.halo:
                raise InputError(f"{where}: radius {r} exceeds the halo {cfg.halo}")


# ------------------------------------------------------------------------- per-tile tasks (run on workers)
def _with_order(cloud: PointCloud, order: np.ndarray) -> PointCloud:
    out = PointCloud(cloud.points, colors=cloud.colors, normals=cloud.normals, intensity=cloud.intensity,
                     labels=cloud.labels, timestamps=cloud.timestamps)
    order = np.asarray(order, np.int64)
    out.extra[ORDER] = order[:, None] if order.ndim == 1 else order  # (N, columns), N may be 0
    return out


def _sorted(cloud: PointCloud) -> PointCloud:
    o = cloud.extra[ORDER]
    return cloud.select(np.lexsort(o.T[::-1]))


def _gather(grid: TileGrid, t, halo: float, held: list) -> PointCloud:
    """The tile's own points and its neighbours' within the halo, in the untiled order; CORE marks its own."""
    lo, hi = grid.core_box(t)
    parts = []
    for h in held:
        if len(h) == 0:
            continue
        c = _load(h)  # one neighbour at a time: only its part inside the halo is kept
        xy = c.points[:, :2]
        near = np.all((xy >= lo - halo) & (xy <= hi + halo), axis=1)
        part = c.select(near)
        part.extra[CORE] = np.all(grid.cell_of(part.points) == np.asarray(t), axis=1)
        parts.append(part)
    parts = [p for p in parts if len(p)]
    if not parts:
        return _empty()
    return _sorted(PointCloud.concatenate(parts))


def _empty(order_columns: int = 1) -> PointCloud:
    c = PointCloud(np.empty((0, 3)))
    c.extra[ORDER] = np.empty((0, order_columns), np.int64)
    return c


def _strip(cloud: PointCloud) -> PointCloud:
    cloud.extra.pop(CORE, None)
    return cloud


@dataclass(frozen=True)
class SpilledTile:
    """A tile's points between two steps, in a file on the shared work folder; only this goes through Dask."""

    path: str | None  # None: the tile holds no points
    count: int
    mins: tuple[float, float, float] = (np.inf, np.inf, np.inf)  # the voxel step's grid corner without a read

    def __len__(self) -> int:
        return self.count


def _load(held) -> PointCloud:
    if not isinstance(held, SpilledTile):
        return held
    if held.path is None:
        return _empty()
    return _read_tile_file(held.path)


# The attributes a tile file may hold; read back without pickle, so a work folder on a shared file system
# cannot make a worker run code.
_TILE_FIELDS = ("points", "colors", "normals", "covariances", "intensity", "labels", "timestamps")


def _read_tile_file(path: str) -> PointCloud:
    with np.load(path, allow_pickle=False) as z:
        kwargs = {k: z[k] for k in _TILE_FIELDS if k in z.files}
        extra = {k[len("extra."):]: z[k] for k in z.files if k.startswith("extra.")}
    return PointCloud(extra=extra, **kwargs)


def _write_tile_file(fh, cloud: PointCloud) -> None:
    arrays = {k: getattr(cloud, k) for k in _TILE_FIELDS if getattr(cloud, k) is not None}
    arrays.update({f"extra.{k}": v for k, v in cloud.extra.items()})
    np.savez(fh, **arrays)


def _spill(cloud: PointCloud, path: str | None):
    """``cloud`` itself (in-memory mode, ``path`` None) or its file and count."""
    if path is None:
        return cloud
    if len(cloud) == 0:
        return SpilledTile(None, 0)
    from mapfuse.io.atomic import atomic_path

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:  # a retried task rewrites it whole
        _write_tile_file(fh, cloud)
    return SpilledTile(str(path), len(cloud), tuple(float(v) for v in cloud.points.min(axis=0)))


def tile_min(held) -> np.ndarray:
    if isinstance(held, SpilledTile):
        return np.asarray(held.mins, float)
    return held.points.min(axis=0) if len(held) else np.full(3, np.inf)


def tile_step(grid: TileGrid, t, halo: float, step: FilterStep, held: list, context: dict | None = None,
              out_path: str | None = None):
    """One filter step for tile ``t``: the points it owns afterwards (voxels: those whose cell it holds),
    or with ``out_path`` their file (:class:`SpilledTile`)."""
    return _spill(_tile_step(grid, t, halo, step, held, context or {}), out_path)


def _tile_step(grid: TileGrid, t, halo: float, step: FilterStep, held: list, ctx: dict) -> PointCloud:
    cloud = _gather(grid, t, halo, held)
    if len(cloud) == 0:
        return cloud
    p = step.params
    if step.name == "pass_through":
        own = cloud.select(cloud.extra[CORE])
        return _strip(pass_through(own, p.get("axis", "z"), p.get("min"), p.get("max")))
    if step.name == "voxel":
        size, lo = float(p["size"]), np.asarray(ctx["origin"], float)
        ijk = np.floor((cloud.points - lo) / size).astype(np.int64)
        cells = np.unique(ijk, axis=0)  # the row order voxel_grid gives its voxels (lexicographic cells)
        vox = voxel_grid(PointCloud(cloud.points, colors=cloud.colors, normals=cloud.normals,
                                    intensity=cloud.intensity, labels=cloud.labels, timestamps=cloud.timestamps),
                         size, origin=lo)
        centres = lo + (cells + 0.5) * size
        mine = np.all(grid.cell_of(centres) == np.asarray(t), axis=1)
        return _with_order(vox.select(mine), cells[mine])
    if step.name == "radius_outlier":
        kept = radius_outlier_removal(cloud, p["radius"], p.get("min_neighbors", 2))
        return _strip(kept.select(kept.extra[CORE]))
    if step.name == "statistical_outlier":
        own = cloud.select(cloud.extra[CORE])
        md = _load_distances(ctx["mean_distance"])
        return _strip(own.select(md <= ctx["threshold"]))
    raise InputError(f"{step.name} cannot run per tile")


def tile_neighbour_distances(grid: TileGrid, t, halo: float, k: int, held: list, out_path: str | None = None):
    """Mean distance to the k nearest neighbours of each point the tile owns (statistical outliers); with
    ``out_path`` written there (its path returned) and only their moments go to the client."""
    d = _neighbour_distances(grid, t, halo, k, held)
    if out_path is None:
        return d
    Path(out_path).parent.mkdir(parents=True, exist_ok=True)
    np.save(out_path, d)
    return out_path


def _load_distances(d) -> np.ndarray:
    return np.load(d) if isinstance(d, str) else d


def distance_moments(d) -> tuple[int, float, float]:
    """Count, mean and sum of squared deviations of one tile's distances (combined on the client)."""
    d = _load_distances(d)
    if len(d) == 0:
        return 0, 0.0, 0.0
    m = float(d.mean())
    return len(d), m, float(((d - m) ** 2).sum())


def _neighbour_distances(grid: TileGrid, t, halo: float, k: int, held: list) -> np.ndarray:
    cloud = _gather(grid, t, halo, held)
    core = cloud.extra[CORE] if len(cloud) else np.zeros(0, bool)
    if not core.any():
        return np.empty(0)
    if len(cloud) <= k:
        raise InputError(f"statistical outlier removal: tile {t} and its halo hold only {len(cloud)} points (k={k})")
    _, d2 = NeighborIndex(cloud.points).knn(cloud.points[core], k + 1)
    d = np.sqrt(d2)
    lo, hi = grid.core_box(t)
    xy = cloud.points[core, :2]
    room = np.minimum(xy - (lo - halo), (hi + halo) - xy).min(axis=1)  # distance to the halo's outer edge
    short = d[:, -1] > room
    if short.any():
        raise InputError(f"statistical outlier removal (k={k}): the halo {halo} is too small in tile {t}: "
                         f"a point's {k}-th neighbour lies {float((d[:, -1] - room)[short].max()):.3g} beyond it")
    return d[:, 1:].mean(axis=1)


# ------------------------------------------------------------------------- the driver (runs on the client)
@dataclass
class TiledResult:
    grid: TileGrid
    futures: dict  # tile -> future of the points it holds after the chain (or of its SpilledTile)
    report: list[dict]
    workdir: Path | None = None  # the tiles' files between steps (spilled mode); ``cleanup`` removes it

    def gather(self, client) -> PointCloud:
        """The whole filtered cloud in the single-process order (small clouds; large ones: ``write``)."""
        held = [_load(c) for c in client.gather(list(self.futures.values())) if len(c)]
        if not held:
            raise InputError("the tiled filter chain removed every point")
        out = _sorted(PointCloud.concatenate(held))
        out.extra.pop(ORDER)
        return out

    def write(self, client, outdir: str | Path, fmt: str = "ply") -> list[Path]:
        """One file per non-empty tile, each written atomically on the worker that holds it."""
        outdir = Path(outdir)
        futs = [client.submit(_write_tile, f, str(outdir / f"tile_{t[0]}_{t[1]}.{fmt}"), pure=False)
                for t, f in self.futures.items()]
        return [Path(p) for p in client.gather(futs) if p]

    def cleanup(self) -> None:
        """Drop the futures and the spilled tiles' work folder."""
        self.futures = {}
        if self.workdir is not None:
            shutil.rmtree(self.workdir, ignore_errors=True)


def _write_tile(held, path: str) -> str | None:
    from mapfuse.io import write_cloud
    from mapfuse.io.atomic import atomic_path

    if len(held) == 0:
        return None
    cloud = _sorted(_load(held))
    cloud.extra.pop(ORDER)
    with atomic_path(path) as tmp:
        write_cloud(tmp, cloud, Path(path).suffix.lstrip("."))
    return path


def _initial_tiles(client, cloud: PointCloud, grid: TileGrid) -> dict:
    cells = grid.cell_of(cloud.points)
    out = {}
    for t in grid.tiles():
        idx = np.nonzero(np.all(cells == np.asarray(t), axis=1))[0]
        out[t] = client.scatter(_with_order(cloud.select(idx), idx), hash=False)
    return out


def _read_core(index_dict: dict, grid: TileGrid, t, out_path: str | None = None):
    """The points of grid tile ``t`` read from the survey's files on the worker; order = (file, point)."""
    return _spill(_read_core_points(index_dict, grid, t), out_path)


def _read_core_points(index_dict: dict, grid: TileGrid, t) -> PointCloud:
    from mapfuse.distributed.tiles import TileIndex, read_tile_box

    index = TileIndex.from_dict(index_dict)
    lo, hi = grid.core_box(t)
    box_lo, box_hi = np.r_[lo, -np.inf], np.r_[hi, np.inf]
    parts = []
    for number, tile in enumerate(index.tiles):
        if not tile.overlaps(box_lo, box_hi):
            continue
        cloud, idx = read_tile_box(index.tile_path(tile), box_lo, box_hi, tile.copc, return_index=True)
        mine = np.all(grid.cell_of(cloud.points) == np.asarray(t), axis=1)  # half-open cells: one owner per point
        if mine.any():
            parts.append(_with_order(cloud.select(mine), np.column_stack([np.full(mine.sum(), number), idx[mine]])))
    return PointCloud.concatenate(parts) if parts else _empty(2)


def _combined_moments(parts: list[tuple[int, float, float]]) -> tuple[float, float]:
    """Mean and (population) standard deviation over all parts from per-part moments (Chan et al.)."""
    n, mean, m2 = 0, 0.0, 0.0
    for nb, mb, m2b in parts:
        if nb == 0:
            continue
        delta = mb - mean
        tot = n + nb
        mean += delta * nb / tot
        m2 += m2b + delta * delta * n * nb / tot
        n = tot
    if n == 0:
        raise InputError("statistical outlier removal on an empty cloud")
    return mean, float(np.sqrt(m2 / n))


def tiled_filter(cloud, pipeline: FilterPipeline, cfg: TiledConfig, client, workdir: str | Path | None = None
                 ) -> TiledResult:
    """Run ``pipeline`` over ``cloud`` cut into tiles of ``cfg.tile_size`` with ``cfg.halo``, on ``client``.

    ``cloud`` is a PointCloud (scattered from here) or a TileIndex: then every worker reads its own tile's
    points from the survey files and this process never holds the cloud. The untiled equivalent of an
    index is its files read one after the other, in index order. With ``workdir`` (a folder every worker
    can write; it must not exist yet or be empty) each step's tiles go through files there instead of the
    workers' memory; ``TiledResult.cleanup`` removes it."""
    check_pipeline(pipeline, cfg)
    work = _workdir(workdir)
    try:
        grid, held, report = _run_chain(cloud, pipeline, cfg, client, work)
    except BaseException:
        if work is not None:  # nothing half-written stays behind
            shutil.rmtree(work, ignore_errors=True)
        raise
    return TiledResult(grid, held, report, work)


def _run_chain(cloud, pipeline: FilterPipeline, cfg: TiledConfig, client, work: Path | None):
    from mapfuse.distributed.tiles import TileIndex

    def spot(step: int, t, kind: str = "tile") -> str | None:
        return None if work is None else str(work / f"step_{step:02d}" / f"{kind}_{t[0]}_{t[1]}.npz")

    if isinstance(cloud, TileIndex):
        grid = TileGrid.covering(cloud.mins, cloud.maxs, cfg.tile_size)
        spec = cloud.to_dict()
        held = _settle(client, {t: client.submit(_read_core, spec, grid, t, spot(0, t), pure=False)
                                for t in grid.tiles()}, work)
    else:
        if len(cloud) == 0:
            raise InputError("tiled filtering of an empty cloud")
        grid = TileGrid.covering(cloud.points.min(axis=0), cloud.points.max(axis=0), cfg.tile_size)
        held = _initial_tiles(client, cloud, grid)
    report = []
    for i, step in enumerate(pipeline.steps):
        nb = {t: [held[n] for n in grid.neighbours(t)] for t in grid.tiles()}
        ctx = {t: {} for t in grid.tiles()}
        if step.name == "voxel":
            mins = client.gather([client.submit(tile_min, held[t], pure=False) for t in grid.tiles()])
            origin = np.min(mins, axis=0) - float(step.params["size"]) / 2.0
            ctx = {t: {"origin": origin} for t in grid.tiles()}
        if step.name == "statistical_outlier":
            k, ratio = int(step.params.get("k", 16)), float(step.params.get("std_ratio", 2.0))
            md = {t: client.submit(tile_neighbour_distances, grid, t, cfg.halo, k, nb[t],
                                   None if work is None else spot(i + 1, t, "distances")[:-4] + ".npy", pure=False)
                  for t in grid.tiles()}
            md = _settle(client, md, work)
            mean, std = _combined_moments(client.gather([client.submit(distance_moments, md[t], pure=False)
                                                         for t in grid.tiles()]))
            # the distances stay where they were computed (a future or a file) until the step reads them
            ctx = {t: {"mean_distance": md[t], "threshold": mean + ratio * std} for t in grid.tiles()}
        new = _settle(client, {t: client.submit(tile_step, grid, t, cfg.halo, step, nb[t], ctx[t], spot(i + 1, t),
                                                pure=False) for t in grid.tiles()}, work)
        counts = ([len(f) for f in new.values()] if work is not None
                  else client.gather([client.submit(len, f, pure=False) for f in new.values()]))
        held, nb, ctx = new, None, None
        if work is not None:  # the step before is read by nobody any more
            shutil.rmtree(work / f"step_{i:02d}", ignore_errors=True)
        report.append({"filter": step.name, "points_out": int(sum(counts))})
        if sum(counts) == 0:
            raise InputError(f"filters[{i}] ({step.name}) removed every point")
    return grid, held, report


def _settle(client, futures: dict, work: Path | None) -> dict:
    """Spilled mode: the tasks' small results (file paths) brought here, so that the next step depends on
    files, not on futures whose loss would make Dask recompute them from the step files already removed."""
    if work is None:
        return futures
    try:
        return dict(zip(futures, client.gather(list(futures.values()))))
    except BaseException:
        client.cancel(list(futures.values()))  # the others would go on reading a work folder about to go
        raise


def _workdir(workdir) -> Path | None:
    if workdir is None:
        return None
    work = Path(workdir)
    if work.exists() and (not work.is_dir() or any(work.iterdir())):
        raise InputError(f"{work}: the tiled work folder must be new or empty")
    work.mkdir(parents=True, exist_ok=True)
    return work.resolve()


__all__ = ["TiledConfig", "TileGrid", "TiledResult", "SpilledTile", "tiled_filter", "check_pipeline"]
