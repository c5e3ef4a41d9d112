"""Voxel-hashed local map (2D or 3D): a bounded number of points per voxel, far voxels forgotten.

Everything is vectorised numpy over the points of one insertion (no loop per point); the nearest
neighbour structure is rebuilt only when the map changes (at keyframes).
"""

from __future__ import annotations

import numpy as np
from numba import njit
from scipy.spatial import cKDTree

from mapfuse.geometry.compiled import neighbour_covariance_into
from mapfuse.mapping.point_hash import PointHash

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
        self.last_kept: np.ndarray | None = None  # forget_far's mask over the points before it (None: all stayed)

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
        self.last_kept = None
        if not len(self.points):
            return 0
        keep = np.sum((self.points - origin[: self.dim]) ** 2, axis=1) <= self.max_distance ** 2
        dropped = int(len(keep) - keep.sum())
        if dropped:
            self.last_kept = keep
            self.points, self.normals, self.keys = self.points[keep], self.normals[keep], self.keys[keep]
            self._tree = None
            self._sorted_keys = None
        return dropped


@njit(cache=True, nogil=True)
def _neighbour_covariances(points, query, idx):
    """Covariance of each query point's neighbours ``idx`` about their mean, computed relative to the
    point (precision) and divided by their count, as the registration's compiled kernel does."""
    m, k = idx.shape
    out = np.empty((m, 3, 3))
    for a in range(m):
        q = query[a]
        neighbour_covariance_into(points, points[q, 0], points[q, 1], points[q, 2], idx[a], k, k, out, a)
    return out


def knn_covariances(points: np.ndarray, tree, query: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(m, 3, 3) covariances of the k nearest ``points`` of each query point (itself included) and the
    squared distance of each one's k-th neighbour."""
    idx, d2 = tree.knn(points[query], k)
    return _neighbour_covariances(points, query, idx), d2[:, -1]


class MapCovariances:
    """k-NN covariances of a 3D local map kept across insertions: only points whose k nearest neighbours
    can have changed are recomputed (a new point nearer than a point's k-th neighbour, or a forgotten
    neighbour: one within the k-th distance of the forgetting sphere), the same covariances as a full
    estimate at a fraction of its cost."""

    def __init__(self, k: int):
        self.k = int(k)
        self.covs = np.empty((0, 3, 3))
        self.kth_d2 = np.empty(0)
        self.recomputed = 0  # points recomputed at the last update (the rest reused)

    def reset(self) -> None:
        """Forget the cache: the next update estimates every point."""
        self.covs, self.kth_d2 = np.empty((0, 3, 3)), np.empty(0)

    def update(self, points: np.ndarray, tree, kept: np.ndarray | None, origin: np.ndarray,
               max_distance: float, new_tree_factory) -> np.ndarray:
        """``points``: the map after insertion and forgetting (centred as ``tree``'s, ``origin`` too); its
        first points are those of the last update, in order, then the new ones, ``kept`` the forgetting
        mask over old + new (None: none went). ``new_tree_factory(pts)`` builds a k-d tree."""
        n_old = len(self.covs)
        n_total = len(points) if kept is None else len(kept)
        covs = np.concatenate([self.covs, np.zeros((n_total - n_old, 3, 3))])
        kth = np.concatenate([self.kth_d2, np.full(n_total - n_old, np.inf)])
        is_new = np.arange(n_total) >= n_old
        if kept is not None:
            covs, kth, is_new = covs[kept], kth[kept], is_new[kept]
        dirty = is_new.copy()
        old = np.flatnonzero(~is_new)
        if len(old) and is_new.any():
            near_tree = new_tree_factory(points[is_new])
            _, d2 = near_tree.nearest(points[old], float(np.sqrt(kth[old].max())))
            dirty[old[d2 <= kth[old]]] = True
        if kept is not None and len(old):
            r = np.sqrt(np.sum((points[old] - origin) ** 2, axis=1))
            dirty[old[r + np.sqrt(kth[old]) >= max_distance]] = True
        q = np.flatnonzero(dirty)
        if len(q):
            covs[q], kth[q] = knn_covariances(points, tree, q, self.k)
        self.covs, self.kth_d2, self.recomputed = covs, kth, len(q)
        return covs


class MapNormals:
    """k-NN normals of a 3D local map kept across insertions, searched in a voxel hash of the map's own
    cells (point_hash.PointHash, cell = the map voxel): a point's k nearest come from its 27 cells, and
    they change only when a new point lands nearer than its k-th neighbour or a forgotten point was one of
    them; only those points are recomputed, the same normals as a full estimate. With ``refresh`` off a
    point's normal is estimated once, when it enters the map (from the map with its keyframe in it)."""

    def __init__(self, k: int, refresh: bool = True):
        self.k = int(k)
        self.refresh = bool(refresh)
        self.normals = np.empty((0, 3))
        self.kth_d2 = np.empty(0)
        self.recomputed = 0  # points recomputed at the last update (the rest reused)

    def reset(self) -> None:
        self.normals, self.kth_d2 = np.empty((0, 3)), np.empty(0)

    def update(self, hashed, points: np.ndarray, n_old: int, kept: np.ndarray | None,
               removed: np.ndarray) -> np.ndarray:
        """``hashed``: PointHash of the map's ``points`` after insertion and forgetting (cell = the map
        voxel); its first points are the last update's, in order, then the new ones;
        ``kept`` the forgetting mask over old + new (None: none went), ``removed`` the forgotten points."""
        n_old = min(n_old, len(self.normals))
        n_total = len(points) if kept is None else len(kept)
        normals = np.concatenate([self.normals[:n_old], np.zeros((n_total - n_old, 3))])
        kth = np.concatenate([self.kth_d2[:n_old], np.full(n_total - n_old, np.inf)])
        is_new = np.arange(n_total) >= n_old
        if kept is not None:
            normals, kth, is_new = normals[kept], kth[kept], is_new[kept]
        dirty = is_new.copy()
        for changed in (points[is_new], removed):
            if not self.refresh or not len(changed) or is_new.all():
                continue
            # candidates: old points within one cell of a changed point (their 27 cells hold it) ...
            cand = hashed.near_cells_of(changed)
            cand = cand[~dirty[cand]]
            # ... whose k-th neighbour is farther than the nearest changed point
            dirty[cand[PointHash(changed, hashed.cell, hashed.num_threads).any_within(points[cand], kth[cand])]] = True
        q = np.flatnonzero(dirty)
        if len(q):
            normals[q], kth[q] = hashed.normals(q, self.k)
        self.normals, self.kth_d2, self.recomputed = normals, kth, len(q)
        return normals
