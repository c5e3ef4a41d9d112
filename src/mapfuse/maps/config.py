"""Typed config of the obstacle level maps (UAV obstacle-map thesis, chapter 3.3): every threshold of
the keyframe chain (stereo band, stripe, filter, region growing) and of the map (levels d, tiles R and D)."""

from __future__ import annotations

from dataclasses import asdict
from typing import Literal, Optional

from pydantic import Field

from mapfuse.core.errors import InputError
from mapfuse.core.typed_config import Int, NonNeg, Num, Pos, config_from_dict, typed_config

UP_AXES = ("+x", "-x", "+y", "-y", "+z", "-z")


@typed_config
class ObstacleConfig:
    """A branch of the one config tree (``obstacles:``): types and ranges checked when it is made, one line
    naming a bad key."""

    # stereo (thesis 3.3.1-3.3.2): SGBM uniqueness, depth band -> disparity band, image scale factor
    uniqueness_ratio: Int = Field(10, ge=0, le=100)
    block_size: Int = Field(5, ge=1, le=51)
    min_depth: Pos = 0.5
    max_depth: Pos = 8.0
    scale: Pos = Field(0.5, le=4)
    # camera-frame height band [lo, hi] (y points down), centred on the camera; None keeps every row
    stripe: Optional[tuple[Num, Num]] = None
    # filtering (3.3.3): voxel first so that every later stage sees a bounded number of points
    voxel_size: NonNeg = 0.05  # 0 disables
    radius_factor: Pos = 2.0  # outlier radius = factor x cloud resolution (mean NN distance)
    min_neighbors: Int = Field(3, ge=0)
    # region growing (3.3.4); a 3D hull needs 4 points
    neighbors: Int = Field(10, ge=3)
    smoothness_deg: Pos = Field(10.0, lt=90)
    curvature: Pos = 0.05
    min_cluster_points: Int = Field(20, ge=4)
    # altitude levels (3.3.6): the world axis that points up, level k = [ref + k d, ref + (k + 1) d)
    up: Literal["+x", "-x", "+y", "-y", "+z", "-z"] = "+z"
    reference_altitude: Num = 0.0
    level_spacing: Pos = 0.5  # d, metres
    # tiles (3.3.7): R pixels per metre, D x D pixels per tile, tile (0, 0) centred on the origin
    # R: 1000 px/m is 1 mm pixels, 50x finer than the 5 cm keyframe voxel: past that an obstacle spans more
    # than max_tiles_per_polygon tiles and is skipped (1e9 wrote 0 tiles)
    resolution: Pos = Field(20.0, le=1000)  # R
    tile_size: Int = Field(500, ge=1)  # D
    # obstacles are drawn grown by this many pixels so that rasterising never under-covers them
    inflate_px: NonNeg = 0.75
    max_tiles_per_polygon: Int = Field(16, ge=1)  # a larger polygon comes from a bad cloud or pose: skipped, counted
    max_levels_per_polygon: Int = Field(64, ge=1)  # likewise for its altitude span (64 levels: 32 m at d = 0.5 m)
    max_tile_jump: Int = Field(1000, ge=1)  # a keyframe this many tiles outside the explored range: skipped, counted
    # recorded poses (Vicon, VIO) matched to images by timestamp: an image whose bracketing poses lie further
    # apart than this is left out (200 Hz Vicon samples 5 ms apart, 10-20 Hz VIO 50-100 ms)
    pose_max_gap_s: Pos = 0.1
    rebuild_radius: Pos = 10.0  # loop closure: keyframes within this map-plane distance are re-added
    crs: Optional[str] = None  # CRS of the reference frame (from georef) written into the GeoJSON
    threads: Int = Field(2, ge=1)
    max_stitched_pixels: Int = Field(100_000_000, ge=1)  # a level larger than this is written as tiles only

    def __post_init__(self):
        if not self.min_depth < self.max_depth:
            raise InputError(f"ObstacleConfig: need min_depth < max_depth, got {self.min_depth}, {self.max_depth}")
        if self.stripe is not None and not self.stripe[0] < self.stripe[1]:
            raise InputError(f"ObstacleConfig: stripe must be [lo, hi] with lo < hi, got {list(self.stripe)}")

    def validate(self) -> ObstacleConfig:
        """Kept for callers of the first version: an ObstacleConfig is validated when it is made."""
        return self

    def to_dict(self) -> dict:
        d = asdict(self)
        if d["stripe"] is not None:
            d["stripe"] = list(d["stripe"])
        return d

    @classmethod
    def from_dict(cls, data: dict | None, source: str = "ObstacleConfig", **overrides) -> ObstacleConfig:
        """From a YAML mapping through the loader every branch uses, then non-None ``overrides`` (CLI flags)."""
        return config_from_dict(cls, data, source, overrides)
