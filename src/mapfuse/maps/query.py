"""Planner queries answered from the tiles as they are (no rebuild): is a point free, and the
occupancy of a 2D window at an altitude."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapfuse.core.errors import InputError
from mapfuse.maps.obstacles import ObstacleMap


def occupied(omap: ObstacleMap, points_world: np.ndarray) -> np.ndarray:
    """(N,) bool: the point's level has an obstacle drawn at the point's pixel."""
    p = omap.to_map(points_world)
    out = np.zeros(len(p), bool)
    finite = np.all(np.isfinite(p), axis=1)
    if not finite.any():
        return out
    p = p[finite]
    idx = np.flatnonzero(finite)
    level = omap.levels.level_of(p[:, 2])
    gpx = np.floor(omap.grid.to_pixels(p[:, :2]) + 0.5).astype(np.int64)  # nearest pixel centre
    D = omap.grid.size
    keys = np.floor_divide(gpx, D)
    local = gpx - keys * D
    groups = np.column_stack([level, keys])
    uniq, inv = np.unique(groups, axis=0, return_inverse=True)
    inv = inv.ravel()
    for g, (k, i, j) in enumerate(uniq):
        tile = omap.levels.levels.get(int(k), {}).get((int(i), int(j)))
        if tile is None:
            continue
        m = inv == g
        out[idx[m]] = tile[local[m, 1], local[m, 0]] > 0
    return out


def explored(omap: ObstacleMap, points_world: np.ndarray) -> np.ndarray:
    """(N,) bool: the point's tile was reached by a keyframe or an obstacle."""
    p = omap.to_map(points_world)
    uniq, inv = np.unique(omap.grid.key_of(p[:, :2]), axis=0, return_inverse=True)
    known = np.array([(int(i), int(j)) in omap.levels.explored for i, j in uniq], bool)  # one per tile
    return known[inv.ravel()]


def is_free(omap: ObstacleMap, x: float, y: float, z: float, unknown_is_free: bool = False) -> bool:
    """World point (x, y, z) free of obstacles. A tile no keyframe has reached is unknown: not free
    unless ``unknown_is_free``."""
    pt = np.array([[x, y, z]], float)
    if not np.all(np.isfinite(pt)):
        raise InputError(f"query point ({x}, {y}, {z}) is not finite")
    if not unknown_is_free and not explored(omap, pt)[0]:
        return False
    return not bool(occupied(omap, pt)[0])


@dataclass
class Window:
    """Occupancy of a map-plane window at one altitude: image[row, col] with row 0 at y_min."""

    occupancy: np.ndarray  # bool (rows, cols)
    origin: tuple[float, float]  # map-plane corner of pixel (0, 0)
    resolution: float  # metres per pixel
    level: int

    @property
    def occupied_fraction(self) -> float:
        return float(self.occupancy.mean()) if self.occupancy.size else 0.0


def window_occupancy(omap: ObstacleMap, x_min: float, y_min: float, x_max: float, y_max: float,
                     altitude: float) -> Window:
    """Occupied pixels of the level containing ``altitude`` inside [x_min, x_max] x [y_min, y_max]
    (map-plane metres: world x, y for up '+z'), copied from the tiles that cover it."""
    vals = np.array([x_min, y_min, x_max, y_max, altitude], float)
    if not np.all(np.isfinite(vals)) or x_max <= x_min or y_max <= y_min:
        raise InputError(f"window needs finite x_min < x_max, y_min < y_max and altitude, got {vals.tolist()}")
    g = omap.grid
    lo = np.floor(g.to_pixels([[x_min, y_min]])[0] + 0.5).astype(np.int64)
    hi = np.floor(g.to_pixels([[x_max, y_max]])[0] + 0.5).astype(np.int64)
    if float(hi[0] - lo[0] + 1) * float(hi[1] - lo[1] + 1) > 1e9:
        raise InputError("window larger than 1e9 pixels; query smaller windows")
    k = int(omap.levels.level_of(altitude))
    out = np.zeros((hi[1] - lo[1] + 1, hi[0] - lo[0] + 1), bool)
    D = g.size
    tiles = omap.levels.levels.get(k, {})
    for j in range(lo[1] // D, hi[1] // D + 1):
        for i in range(lo[0] // D, hi[0] // D + 1):
            tile = tiles.get((i, j))
            if tile is None:
                continue
            c0, c1 = max(lo[0], i * D), min(hi[0], i * D + D - 1)
            r0, r1 = max(lo[1], j * D), min(hi[1], j * D + D - 1)
            out[r0 - lo[1]:r1 - lo[1] + 1, c0 - lo[0]:c1 - lo[0] + 1] = \
                tile[r0 - j * D:r1 - j * D + 1, c0 - i * D:c1 - i * D + 1] > 0
    origin = tuple(float(v) for v in g.to_metres(lo - 0.5))
    return Window(out, origin, 1.0 / g.resolution, k)
