"""A tile index over a reference survey cut into LAS/LAZ/COPC files, and readers that load only what
overlaps a query box.

The index holds, per tile, its header bounds, point count and whether it is COPC; one CRS for the
whole survey (a survey whose tiles disagree is refused: their coordinates cannot be mixed). A box
query opens only the tiles whose bounds touch the box; COPC tiles are queried through their octree
(``laspy.CopcReader``), plain LAS/LAZ tiles are streamed in chunks and filtered, so a query never
holds a whole tile in memory beyond one chunk plus the points it keeps.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import FileFormatError, InputError
from mapfuse.io.las import record_cloud  # colour depth guessed per chunk

TILE_SUFFIXES = (".las", ".laz")
INDEX_VERSION = 1


@dataclass
class TileInfo:
    path: str  # relative to the index's root folder
    mins: list[float]
    maxs: list[float]
    point_count: int
    copc: bool
    point_format: int

    def overlaps(self, lo: np.ndarray, hi: np.ndarray) -> bool:
        return bool(np.all(np.asarray(self.mins) <= hi) and np.all(np.asarray(self.maxs) >= lo))


@dataclass
class TileIndex:
    root: str  # folder the tile paths are relative to (absolute)
    crs_wkt: str | None
    tiles: list[TileInfo] = field(default_factory=list)

    @property
    def mins(self) -> np.ndarray:
        return np.min([t.mins for t in self.tiles], axis=0)

    @property
    def maxs(self) -> np.ndarray:
        return np.max([t.maxs for t in self.tiles], axis=0)

    @property
    def point_count(self) -> int:
        return int(sum(t.point_count for t in self.tiles))

    def tile_path(self, tile: TileInfo) -> Path:
        return Path(self.root) / tile.path

    def overlapping(self, lo, hi) -> list[TileInfo]:
        lo, hi = _box(lo, hi)
        return [t for t in self.tiles if t.overlaps(lo, hi)]

    def read_box(self, lo, hi, chunk_size: int = 1_000_000) -> tuple[PointCloud, list[str]]:
        """The points of every tile inside the box [lo, hi] (z may be +-inf), and the tiles read."""
        lo, hi = _box(lo, hi)
        used = self.overlapping(lo, hi)
        parts = [read_tile_box(self.tile_path(t), lo, hi, t.copc, chunk_size) for t in used]
        parts = [p for p in parts if len(p)]
        if not parts:
            raise InputError(f"no reference points inside the box {lo.tolist()} .. {hi.tolist()}")
        return PointCloud.concatenate(parts), [t.path for t in used]

    def to_dict(self) -> dict:
        return {"version": INDEX_VERSION, "root": self.root, "crs_wkt": self.crs_wkt,
                "bounds": {"mins": self.mins.tolist(), "maxs": self.maxs.tolist()},
                "point_count": self.point_count, "tiles": [asdict(t) for t in self.tiles]}

    @classmethod
    def from_dict(cls, data: dict, source: str = "index") -> TileIndex:
        try:
            if data.get("version") != INDEX_VERSION:
                raise InputError(f"{source}: unsupported tile index version {data.get('version')!r}")
            return cls(data["root"], data["crs_wkt"], [TileInfo(**t) for t in data["tiles"]])
        except (KeyError, TypeError, AttributeError) as exc:
            raise InputError(f"{source}: not a mapfuse tile index ({exc})") from None


def _box(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    lo = np.asarray(lo, float).ravel()
    hi = np.asarray(hi, float).ravel()
    if lo.shape != (3,) or hi.shape != (3,) or np.any(lo > hi):
        raise InputError(f"a query box needs 3-D corners with lo <= hi, got {lo.tolist()} .. {hi.tolist()}")
    return lo, hi


def tile_crs(path: Path):
    """The tile's CRS (pyproj) from its header VLRs, else from a ``<file>.wkt`` or ``<stem>.wkt`` sidecar."""
    import laspy
    from pyproj import CRS

    with laspy.open(str(path)) as reader:
        try:
            crs = reader.header.parse_crs()
        except Exception as exc:  # noqa: BLE001 - laspy raises several kinds on malformed GeoTIFF keys
            raise FileFormatError(f"{path}: unreadable CRS in the header ({exc})") from None
    if crs is not None:
        return crs
    for side in (path.with_name(path.name + ".wkt"), path.with_suffix(".wkt")):
        if side.is_file():
            try:
                return CRS.from_wkt(side.read_text())
            except Exception as exc:  # noqa: BLE001 - pyproj's CRSError and parser errors
                raise FileFormatError(f"{side}: not a WKT CRS ({exc})") from None
    return None


def _is_copc(header) -> bool:
    return any(getattr(v, "user_id", "") == "copc" for v in header.vlrs)


def build_index(folder: str | Path) -> TileIndex:
    """Index every LAS/LAZ/COPC file in ``folder`` (not recursive); one CRS for all or an InputError."""
    import laspy

    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder of tiles")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in TILE_SUFFIXES and p.is_file())
    if not files:
        raise InputError(f"{folder}: no .las/.laz/.copc.laz tiles in it")
    tiles, crss = [], []
    for f in files:
        try:
            with laspy.open(str(f)) as reader:
                h = reader.header
                tiles.append(TileInfo(f.name, [float(v) for v in h.mins], [float(v) for v in h.maxs],
                                      int(h.point_count), _is_copc(h), int(h.point_format.id)))
        except (laspy.errors.LaspyException, OSError, ValueError) as exc:
            raise FileFormatError(f"{f}: not a readable LAS/LAZ tile ({exc})") from None
        crss.append(tile_crs(f))
    first = crss[0]
    for f, crs in zip(files[1:], crss[1:]):
        same = (crs is None and first is None) or (crs is not None and first is not None and crs.equals(first))
        if not same:
            raise InputError(f"tiles use different CRSs: {files[0].name} has {_crs_name(first)}, "
                             f"{f.name} has {_crs_name(crs)}")
    return TileIndex(str(folder.resolve()), first.to_wkt() if first is not None else None, tiles)


def _crs_name(crs) -> str:
    if crs is None:
        return "no CRS"
    epsg = crs.to_epsg()
    return f"EPSG:{epsg}" if epsg else crs.name


def load_index(path: str | Path) -> TileIndex:
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: no such tile index") from None
    except json.JSONDecodeError as exc:
        raise FileFormatError(f"{path}: not JSON ({exc})") from None
    return TileIndex.from_dict(data, str(path))


def _inside(cloud: PointCloud, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.all((cloud.points >= lo) & (cloud.points <= hi), axis=1)


def read_tile_box(path: str | Path, lo, hi, copc: bool | None = None, chunk_size: int = 1_000_000,
                  return_index: bool = False, stats: dict | None = None):
    """Points of one tile inside [lo, hi], file order kept: COPC through its octree, else chunk by chunk.

    With ``return_index`` also each point's position in the file (LAS/LAZ) or in the octree query (COPC).
    ``stats`` (a dict) receives ``points_decoded``: the points read before the exact cut to the box (a
    COPC query decodes only the octree nodes touching the box; a plain tile, all of its points)."""
    import laspy

    lo, hi = _box(lo, hi)
    path = Path(path)
    parts, index = [], []
    try:
        if copc is None:
            with laspy.open(str(path)) as r:
                copc = _is_copc(r.header)
        if copc:
            with laspy.CopcReader.open(str(path)) as r:
                # the octree returns whole nodes touching the box: cut them to the box exactly
                rec = r.query(laspy.copc.Bounds(lo[:2], hi[:2]) if np.isinf(lo[2]) or np.isinf(hi[2])
                              else laspy.copc.Bounds(lo, hi))
                cloud = record_cloud(rec, set(rec.point_format.dimension_names))
                keep = np.nonzero(_inside(cloud, lo, hi))[0]
                parts, index = [cloud.select(keep)], [keep]
                decoded = len(cloud)
        else:
            with laspy.open(str(path)) as r:
                dims = set(r.header.point_format.dimension_names)
                start = 0
                for chunk in r.chunk_iterator(chunk_size):
                    c = record_cloud(chunk, dims)
                    keep = np.nonzero(_inside(c, lo, hi))[0]
                    parts.append(c.select(keep))
                    index.append(keep + start)
                    start += len(c)
                decoded = start
    except (laspy.errors.LaspyException, OSError) as exc:
        raise FileFormatError(f"{path}: cannot read tile ({exc})") from None
    if stats is not None:
        stats["points_decoded"] = stats.get("points_decoded", 0) + int(decoded)
    keep_parts = [i for i, p in enumerate(parts) if len(p)] or list(range(min(1, len(parts))))
    cloud = PointCloud.concatenate([parts[i] for i in keep_parts]) if keep_parts else PointCloud(np.empty((0, 3)))
    if not return_index:
        return cloud
    idx = np.concatenate([index[i] for i in keep_parts]) if keep_parts else np.empty(0, np.int64)
    return cloud, idx


__all__ = ["TileIndex", "TileInfo", "build_index", "load_index", "read_tile_box", "tile_crs"]
