"""Voxel-hashed local map (2D or 3D): a bounded number of points per voxel, far voxels forgotten.

Everything is vectorised numpy over the points of one insertion (no loop per point); the nearest
neighbour structure is rebuilt only when the map changes (at keyframes).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

_OFFSET = np.int64(1 << 20)  # voxel indices within +-1e6 voxels fit 21 bits per axis


def voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """One int64 key per point: the voxel's integer indices packed 21 bits per axis."""
    idx = np.floor(points / voxel_size).astype(np.int64) + _OFFSET
    key = idx[:, 0]
    for d in range(1, points.shape[1]):
        key = (key << np.int64(21)) | idx[:, d]
    return key


class VoxelHashMap:
    """Points (and optional per-point normals) in the map frame, at most ``max_points_per_voxel`` each."""

    def __init__(self, dim: int, voxel_size: float, max_points_per_voxel: int, max_distance: float):
        self.dim = dim
        self.voxel_size = float(voxel_size)
        self.max_points_per_voxel = int(max_points_per_voxel)
        self.max_distance = float(max_distance)
        self.points = np.empty((0, dim))
        self.normals = np.empty((0, dim))
        self.keys = np.empty(0, dtype=np.int64)
        self._tree: cKDTree | None = None
        self._sorted_keys: np.ndarray | None = None  # self.keys sorted, kept across insertions

    def __len__(self) -> int:
        return len(self.points)

    @property
    def tree(self) -> cKDTree:
        if self._tree is None:
            self._tree = cKDTree(self.points)
        return self._tree

    def add(self, points: np.ndarray, normals: np.ndarray | None = None) -> int:
        """Insert points; those landing in a full voxel are dropped (the first ones win). Returns how many stayed."""
        if len(points) == 0:
            return 0
        if normals is None:
            normals = np.zeros_like(points)
        keys = voxel_keys(points, self.voxel_size)
        order = np.argsort(keys, kind="stable")
        sk = keys[order]
        first = np.r_[True, sk[1:] != sk[:-1]]
        start = np.maximum.accumulate(np.where(first, np.arange(len(sk)), 0))
        rank = np.arange(len(sk)) - start  # position of each new point inside its voxel
        if len(self.keys):
            if self._sorted_keys is None:
                self._sorted_keys = np.sort(self.keys)
            existing = (np.searchsorted(self._sorted_keys, sk, "right")
                        - np.searchsorted(self._sorted_keys, sk, "left"))
        else:
            existing = 0
        stays = rank + existing < self.max_points_per_voxel
        keep = order[stays]
        if len(keep):
            self.points = np.vstack([self.points, points[keep]])
            self.normals = np.vstack([self.normals, normals[keep]])
            self.keys = np.concatenate([self.keys, keys[keep]])
            # two sorted runs: the stable (merge) sort joins them in linear time, no full re-sort per insertion
            old = self._sorted_keys if self._sorted_keys is not None else np.empty(0, np.int64)
            self._sorted_keys = np.sort(np.concatenate([old, sk[stays]]), kind="stable")
            self._tree = None
        return len(keep)

    def forget_far(self, origin: np.ndarray) -> int:
        """Drop the points farther than ``max_distance`` from ``origin``; returns how many went."""
        if not len(self.points):
            return 0
        keep = np.sum((self.points - origin[: self.dim]) ** 2, axis=1) <= self.max_distance ** 2
        dropped = int(len(keep) - keep.sum())
        if dropped:
            self.points, self.normals, self.keys = self.points[keep], self.normals[keep], self.keys[keep]
            self._tree = None
            self._sorted_keys = None
        return dropped
