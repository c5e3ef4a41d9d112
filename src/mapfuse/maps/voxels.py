"""A plain 3D occupancy voxel grid (occupied voxels only, no ray casting), stored as dense chunks
keyed by integer chunk index: the 3D baseline the level maps are compared with in bench/obstacles."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mapfuse.core.errors import InputError


@dataclass
class VoxelOccupancy:
    voxel_size: float
    chunk: int = 32  # voxels per chunk side
    chunks: dict[tuple[int, int, int], np.ndarray] = field(default_factory=dict)

    def __post_init__(self):
        if not (np.isfinite(self.voxel_size) and self.voxel_size > 0) or self.chunk < 1:
            raise InputError(f"voxel_size must be positive and chunk >= 1, got {self.voxel_size}, {self.chunk}")

    def _split(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ijk = np.floor(np.asarray(points, float) / self.voxel_size).astype(np.int64)
        key = np.floor_divide(ijk, self.chunk)
        return key, ijk - key * self.chunk

    def update(self, points_world: np.ndarray) -> None:
        """Mark the voxels of (N, 3) world points occupied; work grows with the points, not the map."""
        p = np.asarray(points_world, float).reshape(-1, 3)
        p = p[np.all(np.isfinite(p), axis=1)]
        if not len(p):
            return
        key, local = self._split(p)
        uniq, inv = np.unique(key, axis=0, return_inverse=True)
        inv = inv.ravel()
        order = np.argsort(inv, kind="stable")
        bounds = np.searchsorted(inv[order], np.arange(len(uniq) + 1))
        c = self.chunk
        for g, k in enumerate(map(tuple, uniq.tolist())):
            arr = self.chunks.get(k)
            if arr is None:
                arr = self.chunks[k] = np.zeros((c, c, c), bool)
            sel = local[order[bounds[g]:bounds[g + 1]]]
            arr[sel[:, 0], sel[:, 1], sel[:, 2]] = True

    def occupied(self, points_world: np.ndarray) -> np.ndarray:
        key, local = self._split(np.asarray(points_world, float).reshape(-1, 3))
        out = np.zeros(len(key), bool)
        if not len(key):
            return out
        uniq, inv = np.unique(key, axis=0, return_inverse=True)
        inv = inv.ravel()
        for g, k in enumerate(map(tuple, uniq.tolist())):
            arr = self.chunks.get(k)
            if arr is not None:
                m = inv == g
                out[m] = arr[local[m, 0], local[m, 1], local[m, 2]]
        return out

    def memory_bytes(self) -> int:
        return sum(a.nbytes for a in self.chunks.values())

    def voxels(self) -> int:
        return int(sum(a.sum() for a in self.chunks.values()))
