"""Tile geometry of a level map (thesis 3.3.7): map-plane metres to global pixels by

    x_px = R X + (D - 1) / 2,   y_px = R Y + (D - 1) / 2

so tile (0, 0) holds global pixels 0 .. D-1 with its centre on the origin, and tile (i, j) holds
pixels i D .. i D + D - 1 (columns) and j D .. j D + D - 1 (rows), its local origin at its centre
(i D / R, j D / R). Arrays are indexed [row = y, column = x] with y growing upwards; images are
flipped on writing so that north is up."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mapfuse.core.errors import InputError

_SUBPIXEL_BITS = 4  # fillConvexPoly's fixed-point fraction: 1/16 px vertex precision


@dataclass(frozen=True)
class TileGrid:
    resolution: float  # R, pixels per metre
    size: int  # D, pixels per tile side

    def __post_init__(self):
        if not (np.isfinite(self.resolution) and self.resolution > 0):
            raise InputError(f"resolution R must be positive, got {self.resolution}")
        if not (int(self.size) == self.size and self.size > 0):
            raise InputError(f"tile size D must be a positive integer, got {self.size}")

    @property
    def half(self) -> float:
        return (self.size - 1) / 2.0

    def to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) map-plane metres -> (N, 2) global pixel coordinates (float; pixel k's centre at k)."""
        return np.asarray(xy, float) * self.resolution + self.half

    def to_metres(self, px: np.ndarray) -> np.ndarray:
        return (np.asarray(px, float) - self.half) / self.resolution

    def key_of_pixels(self, px: np.ndarray) -> np.ndarray:
        """(N, 2) integer tile keys (i, j) of global pixel coordinates."""
        return np.floor((np.asarray(px, float) + 0.5) / self.size).astype(np.int64)

    def key_of(self, xy: np.ndarray) -> np.ndarray:
        return self.key_of_pixels(self.to_pixels(xy))

    def centre(self, key: tuple[int, int]) -> tuple[float, float]:
        """The tile's local origin in map-plane metres."""
        return key[0] * self.size / self.resolution, key[1] * self.size / self.resolution

    def lower_left(self, key: tuple[int, int]) -> tuple[float, float]:
        """Map-plane corner of the tile's lower-left pixel (the map_server YAML origin)."""
        return (key[0] - 0.5) * self.size / self.resolution, (key[1] - 0.5) * self.size / self.resolution

    def keys_of_bbox(self, px_min: np.ndarray, px_max: np.ndarray, limit: int | None = None) -> list[tuple[int, int]] | None:
        """Every tile a pixel bounding rectangle touches (the UAV obstacle-map thesis's corner tiles;
        all of them when the rectangle is wider than a tile); None when there are more than ``limit``."""
        (i0, j0), (i1, j1) = self.key_of_pixels(np.vstack([px_min, px_max]))
        if limit is not None and (int(i1) - int(i0) + 1) * (int(j1) - int(j0) + 1) > limit:
            return None
        return [(i, j) for j in range(j0, j1 + 1) for i in range(i0, i1 + 1)]


def stamp(counts: np.ndarray, key: tuple[int, int], grid: TileGrid, polygon_px: np.ndarray, sign: int) -> bool:
    """Add (sign +1) or remove (sign -1) one filled convex polygon, in global pixels, to a tile's
    per-pixel cover counts. Counting instead of painting makes removal exact: a keyframe's polygons
    taken out leave the pixels as if they had never been drawn. Returns whether any pixel changed."""
    D = grid.size
    local = polygon_px - np.array([key[0] * D, key[1] * D], float)
    lo = np.floor(local.min(axis=0) + 0.5).astype(int)
    hi = np.floor(local.max(axis=0) + 0.5).astype(int)
    c0, r0 = max(lo[0], 0), max(lo[1], 0)
    c1, r1 = min(hi[0], D - 1), min(hi[1], D - 1)
    if c0 > c1 or r0 > r1:
        return False
    window = np.zeros((r1 - r0 + 1, c1 - c0 + 1), np.uint8)
    fixed = np.round((local - [c0, r0]) * (1 << _SUBPIXEL_BITS)).astype(np.int32)
    cv2.fillConvexPoly(window, fixed, 1, lineType=cv2.LINE_8, shift=_SUBPIXEL_BITS)
    if not window.any():
        return False
    view = counts[r0:r1 + 1, c0:c1 + 1]
    if sign > 0:
        view += window
    else:
        if np.any(view[window.astype(bool)] == 0):
            raise InputError("removing a polygon that was never drawn (map and keyframe records disagree)")
        view -= window
    return True
