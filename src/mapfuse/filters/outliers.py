"""Outlier removal: radius (UAV thesis: radius defaults to the cloud resolution) and statistical."""

from __future__ import annotations

import numpy as np

from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import InputError
from mapfuse.geometry.neighbors import NeighborIndex, mean_spacing


def radius_outlier_removal(cloud: PointCloud, radius: float | None = None, min_neighbors: int = 2,
                           index: NeighborIndex | None = None) -> PointCloud:
    """Drop points with fewer than ``min_neighbors`` others within ``radius``.

    ``radius`` defaults to the cloud resolution (mean nearest-neighbour distance) times 2. ``index``:
    a neighbour index already built on this cloud's points (saves building another).
    """
    if len(cloud) < 2:
        return cloud
    if radius is None:
        radius = 2.0 * mean_spacing(cloud.points)
    if not radius > 0:
        raise InputError(f"radius must be positive, got {radius}")
    if min_neighbors < 1:
        return cloud
    if len(cloud) <= min_neighbors:
        return cloud.select(np.zeros(len(cloud), bool))
    # 'at least m others within r' is 'the m-th nearest other point lies within r': one k-NN query
    _, d2 = (index or NeighborIndex(cloud.points)).knn(cloud.points, min_neighbors + 1)
    return cloud.select(d2[:, min_neighbors] <= radius * radius)


def statistical_outlier_removal(cloud: PointCloud, k: int = 16, std_ratio: float = 2.0) -> PointCloud:
    """Drop points whose mean distance to their k neighbours exceeds mean + std_ratio x std (PCL's SOR)."""
    if isinstance(k, bool) or int(k) != k or k < 1:
        raise InputError(f"statistical outlier removal needs k >= 1 neighbours, got {k!r}")
    if len(cloud) <= k:
        raise InputError(f"statistical outlier removal needs more than k={k} points, cloud has {len(cloud)}")
    _, d2 = NeighborIndex(cloud.points).knn(cloud.points, k + 1)
    md = np.sqrt(d2[:, 1:]).mean(axis=1)
    return cloud.select(md <= md.mean() + std_ratio * md.std())
