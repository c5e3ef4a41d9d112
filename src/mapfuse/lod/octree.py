"""Out-of-core octree build after the digital-twin study (section III-D; docs/references.md) and Schuetz et al. 2023.

Leaves hold the input points; a node is split when it passes the point budget; every inner node holds
the voxel averages (on a 128^3 grid over its cube) of all input points below it, computed bottom-up
with weights so they equal the brute-force mean of the voxel's input points; each inner node also gets
a coarse gap-fill list (a 32^3 grid) that viewers draw as large splats when few nodes are shown.

Out of core (PotreeConverter 2.0's scheme): pass 1 bounds, pass 2 counts points on a 128^3 counting
grid, the grid is cut into partitions of at most ``chunk_points`` (octree nodes, so contiguous morton
ranges), pass 3 streams points into one temporary file per partition, then each partition is sorted and
built in memory and the nodes above the partitions are reduced from the partitions' roots.
Nodes go to sinks (Potree / COPC writers) as soon as they are finished; nothing keeps all points.
"""

from __future__ import annotations

import logging
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from mapfuse.core.errors import InputError
from mapfuse.lod import kernels
from mapfuse.lod.config import CODE_DEPTH, LodConfig
from mapfuse.lod.records import RECORD, take
from mapfuse.lod.source import RecordSource

log = logging.getLogger(__name__)

Progress = Callable[[str, int], None]  # (stage, points just handled); ('start', total) first


@dataclass
class Cube:
    """The octree's root cube; a node (level, prefix) spans a sub-cube of edge ``size / 2^level``."""

    origin: np.ndarray
    size: float

    @property
    def inv_cell(self) -> float:
        return float(2 ** CODE_DEPTH) / self.size

    def node_box(self, level: int, prefix: int) -> tuple[np.ndarray, np.ndarray]:
        ijk = node_ijk(level, prefix)
        edge = self.size / 2 ** level
        lo = self.origin + ijk * edge
        return lo, lo + edge


@dataclass
class Node:
    level: int
    prefix: int  # morton prefix: the node's cell code at its level
    count: int
    leaf: bool
    child_mask: int = 0
    gapfill: np.ndarray | None = None  # RECORD rows at gap-cell centres, inner nodes only
    gap_cell: float = 0.0  # edge of a gap-fill cell

    @property
    def name(self) -> str:
        """Potree's node name: 'r' then one child digit (x<<2 | y<<1 | z) per level."""
        digits = [(self.prefix >> (3 * k)) & 7 for k in range(self.level - 1, -1, -1)]
        return "r" + "".join(str(d) for d in digits)


def node_ijk(level: int, prefix: int) -> np.ndarray:
    return kernels.decode_codes(np.array([prefix], dtype=np.int64))[0]


class Sink:
    """Receives finished nodes; ``close`` gets every node once the tree is complete."""

    crs_wkt = ""  # the input's coordinate reference system (WKT), set before ``begin``; "" when it has none

    def begin(self, cube: Cube, bounds_lo: np.ndarray, bounds_hi: np.ndarray, spacing: float, count: int) -> None:
        pass

    def node(self, node: Node, records: np.ndarray) -> None:
        raise NotImplementedError

    def close(self, nodes: list[Node]) -> None:
        pass

    def abort(self) -> None:
        pass


@dataclass
class BuildResult:
    points: int
    dropped_nonfinite: int
    nodes: int
    leaves: int
    depth: int
    stored_points: int  # input points plus the inner nodes' voxel averages
    partitions: int
    seconds: float
    bounds_min: list[float]
    bounds_max: list[float]
    cube_origin: list[float]
    cube_size: float
    spacing: float
    config: dict = field(default_factory=dict)
    level_points: list[int] = field(default_factory=list)

    def to_dict(self) -> dict:
        from dataclasses import asdict

        return asdict(self)


def make_cube(lo: np.ndarray, hi: np.ndarray, cfg: LodConfig) -> Cube:
    span = float(np.max(hi - lo))
    # a hair larger than the span so the maximum point still falls inside the last cell
    size = max(span * (1.0 + 1e-9), cfg.min_cube_size)
    return Cube(np.asarray(lo, dtype=np.float64), size)


def _codes(rec: np.ndarray, cube: Cube) -> np.ndarray:
    o = cube.origin
    return kernels.morton_codes(rec["x"], rec["y"], rec["z"], o[0], o[1], o[2], cube.inv_cell)


def voxel_average(rec: np.ndarray, codes: np.ndarray, level_bits: int, cube: Cube) -> tuple[np.ndarray, np.ndarray]:
    """Weighted voxel means of morton-sorted records on the grid of ``level_bits`` levels below the root."""
    shift = 3 * (CODE_DEPTH - level_bits)
    o = cube.origin
    code, pos, col, cat, w = kernels.voxel_reduce(
        codes, shift, rec["x"], rec["y"], rec["z"], rec["red"], rec["green"], rec["blue"], rec["intensity"],
        rec["classification"], rec["label"], rec["weight"], o[0], o[1], o[2])
    out = np.zeros(len(code), dtype=RECORD)
    out["x"], out["y"], out["z"] = pos.T
    out["red"], out["green"], out["blue"] = np.round(col[:, :3]).T
    out["intensity"] = np.round(col[:, 3])
    out["classification"], out["label"] = cat.T
    out["weight"] = np.minimum(w, np.iinfo(np.uint32).max)
    return out, code


class OctreeBuilder:
    def __init__(self, cfg: LodConfig, sinks: list[Sink], progress: Progress | None = None,
                 workdir: str | Path | None = None) -> None:
        self.cfg = cfg.validate()
        self.sinks = sinks
        self.progress = progress or (lambda stage, n: None)
        self.workdir = workdir
        self.nodes: list[Node] = []

    # ------------------------------------------------------------ tree pieces
    def _emit(self, node: Node, rec: np.ndarray) -> None:
        for s in self.sinks:
            s.node(node, rec)
        # the sinks have written the gap-fill cells; the node table kept for close() stays small
        self.nodes.append(replace(node, gapfill=None))

    def _inner(self, level: int, prefix: int, ups: list[tuple[int, np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
        """Reduce children (child index, records, codes), given in child order, into an inner node.

        No voxel of the node's grid spans two children, so each child is reduced on its own and the
        results concatenated: the children's (large) records are never copied together.
        """
        parts = [voxel_average(r, k, level + self.cfg.voxel_grid_bits, self.cube) for _, r, k in ups]
        avg = np.concatenate([p[0] for p in parts]) if len(parts) > 1 else parts[0][0]
        avg_codes = np.concatenate([p[1] for p in parts]) if len(parts) > 1 else parts[0][1]
        gap, gap_codes = voxel_average(avg, avg_codes, level + self.cfg.gapfill_grid_bits, self.cube)
        # gap-fill cells are drawn as cubes, so they sit at the cell centres rather than the means
        cell = self.cube.size / 2 ** (level + self.cfg.gapfill_grid_bits)
        ijk = kernels.decode_codes(gap_codes) >> (CODE_DEPTH - level - self.cfg.gapfill_grid_bits)
        centres = self.cube.origin + (ijk + 0.5) * cell
        gap["x"], gap["y"], gap["z"] = centres.T
        mask = 0
        for child, _, _ in ups:
            mask |= 1 << child
        self._emit(Node(level, prefix, len(avg), False, mask, gap, cell), avg)
        return avg, avg_codes

    def _subtree(self, level: int, prefix: int, rec: np.ndarray, codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Build the subtree of morton-sorted records below node (level, prefix); returns what goes up."""
        n = len(rec)
        if n <= self.cfg.node_budget or level >= self.cfg.max_level or codes[0] == codes[-1]:
            self._emit(Node(level, prefix, n, True), rec)
            self.progress("build", n)
            return rec, codes
        shift = 3 * (CODE_DEPTH - level - 1)
        # the end of the last child is the end of the node: (prefix + 1) << shift can pass 2^63
        edges = np.append(np.searchsorted(codes, ((prefix << 3) + np.arange(8, dtype=np.int64)) << shift), n)
        ups = []
        for c in range(8):
            s, e = edges[c], edges[c + 1]
            if e > s:
                r, k = self._subtree(level + 1, (prefix << 3) | c, rec[s:e], codes[s:e])
                ups.append((c, r, k))
        return self._inner(level, prefix, ups)

    # ------------------------------------------------------------ out of core
    def _plan(self, counts_cum: np.ndarray, level: int, prefix: int, bits: int) -> dict | None:
        lo, hi = prefix << 3 * (bits - level), (prefix + 1) << 3 * (bits - level)
        n = int(counts_cum[hi] - counts_cum[lo])
        if n == 0:
            return None
        if n <= self.cfg.chunk_points or level == bits:
            return {"level": level, "prefix": prefix, "count": n, "cells": (lo, hi)}
        kids = [(c, self._plan(counts_cum, level + 1, (prefix << 3) | c, bits)) for c in range(8)]
        return {"level": level, "prefix": prefix, "count": n, "children": [(c, k) for c, k in kids if k]}

    def build(self, source: RecordSource) -> BuildResult:
        t0 = time.perf_counter()
        b = source.bounds()
        self.cube = cube = make_cube(b.lo, b.hi, self.cfg)
        spacing = cube.size / 2 ** self.cfg.voxel_grid_bits
        self.progress("start", b.count)
        for s in self.sinks:
            s.crs_wkt = source.crs_wkt
            s.begin(cube, b.lo, b.hi, spacing, b.count)
        tmp = Path(tempfile.mkdtemp(prefix="mapfuse-lod-", dir=self.workdir))
        try:
            partitions = self._build(source, b.count, tmp)
            for s in self.sinks:
                s.close(self.nodes)
        except BaseException:
            for s in self.sinks:
                s.abort()
            raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        levels = np.zeros(max(n.level for n in self.nodes) + 1, dtype=np.int64)
        for n in self.nodes:
            levels[n.level] += n.count
        leaves = [n for n in self.nodes if n.leaf]
        if sum(n.count for n in leaves) != b.count:
            raise RuntimeError(f"internal: leaves hold {sum(n.count for n in leaves)} of {b.count} points")
        return BuildResult(
            points=b.count, dropped_nonfinite=b.dropped, nodes=len(self.nodes), leaves=len(leaves),
            depth=int(len(levels) - 1), stored_points=int(levels.sum()), partitions=partitions,
            seconds=time.perf_counter() - t0, bounds_min=b.lo.tolist(), bounds_max=b.hi.tolist(),
            cube_origin=cube.origin.tolist(), cube_size=cube.size, spacing=spacing,
            config=self.cfg.to_dict(), level_points=levels.tolist())

    def _build(self, source: RecordSource, total: int, tmp: Path) -> int:
        cube, bits = self.cube, self.cfg.count_grid_bits
        if total <= self.cfg.chunk_points:
            # one partition: keep it in memory, no temporary files
            rec = np.concatenate(list(source.chunks()))
            self.progress("partition", len(rec))
            self._partition(0, 0, rec)
            return 1
        shift = 3 * (CODE_DEPTH - bits)
        counts = np.zeros(8 ** bits, dtype=np.int64)
        for rec in source.chunks():
            counts += np.bincount(_codes(rec, cube) >> shift, minlength=8 ** bits)
            self.progress("count", len(rec))
        cum = np.concatenate([[0], np.cumsum(counts)])
        del counts
        plan = self._plan(cum, 0, 0, bits)
        parts: list[dict] = []

        def collect(p):
            if "cells" in p:
                parts.append(p)
            else:
                for _, k in p["children"]:
                    collect(k)

        collect(plan)
        cell_part = np.zeros(8 ** bits, dtype=np.int32)
        for i, p in enumerate(parts):
            cell_part[p["cells"][0]:p["cells"][1]] = i
            p["file"] = tmp / f"part{i:05d}.bin"
        log.info("%d points in %d partitions", total, len(parts))
        handles = {}
        try:
            for rec in source.chunks():
                order, edges = kernels.group_order(cell_part[_codes(rec, cube) >> shift], len(parts))
                grouped = take(rec, order)
                for i in np.flatnonzero(np.diff(edges)):
                    fh = handles.get(i) or handles.setdefault(i, open(parts[i]["file"], "ab"))
                    grouped[edges[i]:edges[i + 1]].tofile(fh)
                self.progress("partition", len(rec))
        finally:
            for fh in handles.values():
                fh.close()
        del cell_part

        def run(p) -> tuple[np.ndarray, np.ndarray]:
            if "cells" in p:
                rec = np.fromfile(p["file"], dtype=RECORD)
                p["file"].unlink()
                return self._partition(p["level"], p["prefix"], rec)
            ups = [(c, *run(k)) for c, k in p["children"]]
            return self._inner(p["level"], p["prefix"], ups)

        run(plan)
        return len(parts)

    def _partition(self, level: int, prefix: int, rec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        codes = _codes(rec, self.cube)
        order = np.argsort(codes)
        return self._subtree(level, prefix, take(rec, order), codes[order])


def build_octree(data, sinks: list[Sink], cfg: LodConfig | None = None, progress: Progress | None = None,
                 workdir: str | Path | None = None) -> tuple[BuildResult, list[Node]]:
    """Build the LOD octree of a cloud file, PointCloud or RECORD array into the given sinks."""
    from mapfuse.lod.source import open_source

    cfg = (cfg or LodConfig()).validate()
    builder = OctreeBuilder(cfg, sinks, progress, workdir)
    result = builder.build(open_source(data, cfg.read_points))
    return result, builder.nodes
