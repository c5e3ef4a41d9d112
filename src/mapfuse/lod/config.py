"""Typed settings of the level-of-detail octree build; every threshold the builder uses lives here."""

from __future__ import annotations

from dataclasses import asdict

from pydantic import Field

from mapfuse.core.errors import InputError
from mapfuse.core.typed_config import Int, Pos, config_from_dict, typed_config

# morton codes hold 21 bits per axis in one uint64
CODE_DEPTH = 21


@typed_config
class LodConfig:
    """A branch of the one config tree (``lod:``): types and ranges checked when it is made, one line
    naming a bad key."""

    # a node with more points than this is split (the digital-twin study's point budget)
    node_budget: Int = Field(20_000, ge=1)
    voxel_grid_bits: Int = Field(7, ge=1, le=10)  # inner nodes are voxel averages on a 2^7 = 128 grid over the node's cube
    gapfill_grid_bits: Int = Field(5, ge=1, le=10)  # the coarse gap-fill list: a 2^5 = 32 grid over the node's cube
    chunk_points: Int = Field(3_000_000, ge=1)  # out-of-core: the most points one in-memory partition should hold
    count_grid_bits: Int = Field(7, ge=1, le=8)  # out-of-core: counting grid of 2^7 cells per axis decides the partitions
    read_points: Int = Field(1_000_000, ge=1)  # points read from the input per step
    min_cube_size: Pos = 1e-3  # cube edge used when every point is identical (input units)

    def __post_init__(self):
        if self.gapfill_grid_bits > self.voxel_grid_bits:
            raise InputError(f"LodConfig: need gapfill_grid_bits ({self.gapfill_grid_bits}) <= voxel_grid_bits "
                             f"({self.voxel_grid_bits})")
        if self.chunk_points < self.node_budget:
            raise InputError(f"LodConfig: chunk_points ({self.chunk_points}) must be >= node_budget "
                             f"({self.node_budget})")

    def validate(self) -> LodConfig:
        """Kept for callers of the first version: a LodConfig is validated when it is made."""
        return self

    @classmethod
    def from_dict(cls, data: dict | None, source: str = "LodConfig", **overrides) -> LodConfig:
        """From a YAML mapping through the loader every branch uses, then non-None ``overrides`` (flags)."""
        return config_from_dict(cls, data, source, overrides)

    @property
    def max_level(self) -> int:
        """Deepest node level: its voxel grid must still fit in the morton code's bits."""
        return CODE_DEPTH - self.voxel_grid_bits

    def to_dict(self) -> dict:
        return asdict(self)
