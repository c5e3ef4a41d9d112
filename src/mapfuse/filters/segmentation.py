"""Segmentation: Euclidean clustering and region growing with smoothness and curvature thresholds."""

from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import InputError
from mapfuse.geometry.neighbors import NeighborIndex, local_covariances, normals_from_covariances


def _relabel_by_size(labels: np.ndarray, min_size: int, max_size: int | None) -> np.ndarray:
    """Labels 0..K-1 by decreasing cluster size; clusters outside [min, max] become -1."""
    valid = labels >= 0
    uniq, inv, counts = np.unique(labels[valid], return_inverse=True, return_counts=True)
    ok = counts >= min_size
    if max_size is not None:
        ok &= counts <= max_size
    order = np.argsort(-counts)
    rank = np.full(len(uniq), -1)
    kept = order[ok[order]]
    rank[kept] = np.arange(len(kept))
    out = np.full(len(labels), -1)
    out[valid] = rank[inv.ravel()]
    return out


def euclidean_clusters(cloud: PointCloud, tolerance: float, min_size: int = 10, max_size: int | None = None) -> np.ndarray:
    """Connected components of the graph 'closer than ``tolerance``'; per-point labels (-1 = unclustered)."""
    if not tolerance > 0:
        raise InputError(f"cluster tolerance must be positive, got {tolerance}")
    n = len(cloud)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    tree = cKDTree(cloud.points - cloud.points.mean(axis=0))
    pairs = tree.query_pairs(tolerance, output_type="ndarray")
    g = sparse.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = connected_components(g, directed=False)
    return _relabel_by_size(labels, min_size, max_size)


def region_growing(cloud: PointCloud, k: int = 20, smoothness_deg: float = 5.0, curvature: float = 0.05,
                   min_size: int = 20, normals: np.ndarray | None = None,
                   index: NeighborIndex | None = None) -> np.ndarray:
    """Regions of smoothly varying normals (PCL-style): growth passes through neighbours whose normal
    deviates less than ``smoothness_deg`` and only continues from points whose surface variation is below
    ``curvature``; high-curvature points join a region as leaves. Per-point labels, -1 = none.
    ``index``: a neighbour index already built on this cloud's points."""
    n = len(cloud)
    if n <= k:
        raise InputError(f"region growing needs more than k={k} points, cloud has {n}")
    # the k-NN that gives the covariances is the growth neighbourhood too: one search, not two
    covs, idx = local_covariances(cloud.points, k=k, index=index, return_neighbors=True)
    nrm, curv = normals_from_covariances(covs)
    if normals is not None:
        nrm = np.asarray(normals, float)
    i = np.repeat(np.arange(n), k)
    j = idx.ravel()
    smooth = np.abs(np.einsum("ij,ij->i", nrm[i], nrm[j])) >= np.cos(np.radians(smoothness_deg))
    seedable = curv < curvature
    core = smooth & seedable[i] & seedable[j] & (i != j)
    g = sparse.coo_matrix((np.ones(core.sum()), (i[core], j[core])), shape=(n, n))
    _, labels = connected_components(g, directed=False)
    labels = np.where(seedable, labels, -1)
    # leaves: a high-curvature point takes the region of a smooth, seedable neighbour
    leaf = smooth & ~seedable[i] & seedable[j]
    leaf_i, leaf_j = i[leaf], j[leaf]
    order = np.argsort(leaf_i, kind="stable")
    first = np.unique(leaf_i[order], return_index=True)[1]
    labels[leaf_i[order][first]] = labels[leaf_j[order][first]]
    return _relabel_by_size(labels, min_size, None)
