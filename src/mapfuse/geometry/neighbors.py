"""Neighbourhoods, normals and covariances (k-NN or radius), on small_gicp's KD-tree.

Points are centred before they reach the tree so that projected coordinates (1e5..1e7) keep their
precision; callers get results in their own frame.
"""

from __future__ import annotations

import numpy as np
import small_gicp
from scipy.spatial import cKDTree

from mapfuse.core.errors import InputError
from mapfuse.geometry.compiled import covariance_kernel

NUM_THREADS = 2
# queries smaller than this run on one thread: an OpenMP fork/join costs more than it saves there, and
# on a busy machine a 2-thread barrier waited 70 ms per small query (global verification: 676 of them)
MIN_QUERIES_PER_THREAD = 4096


class NeighborIndex:
    """KD-tree over centred points; queries accept points in the original frame."""

    def __init__(self, points: np.ndarray, num_threads: int = NUM_THREADS):
        points = np.asarray(points, dtype=np.float64)
        if len(points) == 0:
            raise InputError("cannot build a neighbour index on an empty cloud")
        self.offset = points.mean(axis=0)
        self.num_threads = num_threads
        self._tree = small_gicp.KdTree(points - self.offset, num_threads)
        self.size = len(points)

    def _threads(self, n: int) -> int:
        return max(1, min(self.num_threads, n // MIN_QUERIES_PER_THREAD))

    def nearest(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Index and squared distance of the nearest indexed point for each query point."""
        idx, d2 = self._tree.batch_knn_search(np.asarray(query, float) - self.offset, 1, self._threads(len(query)))
        return idx[:, 0].astype(np.int64), d2[:, 0]

    def knn(self, query: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        if k > self.size:
            raise InputError(f"need at least {k} points for {k}-NN, cloud has {self.size}")
        idx, d2 = self._tree.batch_knn_search(np.asarray(query, float) - self.offset, k, self._threads(len(query)))
        return idx.astype(np.int64), d2


def mean_spacing(points: np.ndarray, sample: int = 5000, seed: int = 0) -> float:
    """Mean nearest-neighbour distance (the cloud 'resolution'), on a sample for large clouds."""
    points = np.asarray(points, float)
    if len(points) < 2:
        raise InputError("resolution needs at least 2 points")
    index = NeighborIndex(points)
    q = points if len(points) <= sample else points[np.random.default_rng(seed).choice(len(points), sample, replace=False)]
    _, d2 = index.knn(q, 2)
    return float(np.sqrt(d2[:, 1]).mean())


def local_covariances(points: np.ndarray, k: int = 20, radius: float | None = None,
                      index: NeighborIndex | None = None, return_neighbors: bool = False):
    """Per-point 3x3 sample covariance of the k nearest neighbours (or of those within ``radius``).

    With ``return_neighbors`` (k-NN only) also the (N, k) neighbour indices, nearest first."""
    points = np.asarray(points, float)
    n = len(points)
    if n < max(3, k if radius is None else 3):
        raise InputError(f"need at least {max(3, k)} points to estimate normals/covariances, cloud has {n}")
    if radius is not None:
        centred = points - points.mean(axis=0)
        tree = cKDTree(centred)
        pairs = tree.query_pairs(radius, output_type="ndarray")
        i = np.concatenate([pairs[:, 0], pairs[:, 1], np.arange(n)])
        j = np.concatenate([pairs[:, 1], pairs[:, 0], np.arange(n)])
        cnt = np.bincount(i, minlength=n).astype(float)
        q = centred[j]
        s1 = np.zeros((n, 3))
        np.add.at(s1, i, q)
        s2 = np.zeros((n, 9))
        np.add.at(s2, i, (q[:, :, None] * q[:, None, :]).reshape(-1, 9))
        mean = s1 / cnt[:, None]
        cov = s2.reshape(n, 3, 3) / cnt[:, None, None] - mean[:, :, None] * mean[:, None, :]
        cov[cnt < 3] = np.eye(3) * radius * radius
        return cov
    index = index or NeighborIndex(points)
    idx, _ = index.knn(points, k)
    covs = covariance_kernel(points, idx)
    return (covs, idx) if return_neighbors else covs


def symmetric_eigenvalues(covs: np.ndarray) -> np.ndarray:
    """Ascending eigenvalues of many symmetric 3x3 matrices in closed form (the trigonometric method):
    several times faster than a batched LAPACK call, and all a normal needs."""
    a00, a11, a22 = covs[:, 0, 0], covs[:, 1, 1], covs[:, 2, 2]
    a01, a02, a12 = covs[:, 0, 1], covs[:, 0, 2], covs[:, 1, 2]
    q = (a00 + a11 + a22) / 3.0
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    p2 = (a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2.0 * p1
    p = np.sqrt(np.maximum(p2 / 6.0, 0.0))
    safe = np.where(p > 1e-300, p, 1.0)
    b00, b11, b22 = (a00 - q) / safe, (a11 - q) / safe, (a22 - q) / safe
    b01, b02, b12 = a01 / safe, a02 / safe, a12 / safe
    r = 0.5 * (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02))
    phi = np.arccos(np.clip(r, -1.0, 1.0)) / 3.0
    l_max = q + 2.0 * p * np.cos(phi)
    l_min = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    l_mid = 3.0 * q - l_max - l_min
    return np.column_stack([l_min, l_mid, l_max])


def normals_from_covariances(covs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (smallest-eigenvalue eigenvectors) and surface variation l0/(l0+l1+l2), closed form.

    The eigenvector is the largest cross product of two rows of (C - l0 I), whose rows span the plane
    orthogonal to it; isotropic neighbourhoods (no preferred direction) fall back to LAPACK."""
    w = symmetric_eigenvalues(covs)
    M = covs - w[:, 0, None, None] * np.eye(3)
    c01 = np.cross(M[:, 0], M[:, 1])
    c02 = np.cross(M[:, 0], M[:, 2])
    c12 = np.cross(M[:, 1], M[:, 2])
    cands = np.stack([c01, c02, c12], axis=1)
    norms = np.linalg.norm(cands, axis=2)
    best = np.argmax(norms, axis=1)
    rows = np.arange(len(covs))
    normals = cands[rows, best]
    nn = norms[rows, best]
    scale = np.maximum(w[:, 2], 1e-300)
    weak = nn <= 1e-10 * scale * scale  # repeated smallest eigenvalue: the cross products vanish
    normals = normals / np.where(weak, 1.0, nn)[:, None]
    if weak.any():
        normals[weak] = np.linalg.eigh(covs[weak])[1][:, :, 0]
    curvature = w[:, 0] / np.maximum(w.sum(axis=1), 1e-300)
    return normals, np.maximum(curvature, 0.0)


def orient_normals(points: np.ndarray, normals: np.ndarray, viewpoint: np.ndarray | None) -> np.ndarray:
    """Flip normals toward a sensor origin when one is known (else toward the cloud's outside)."""
    if viewpoint is None:
        viewpoint = points.mean(axis=0)
        flip = np.einsum("ij,ij->i", normals, points - viewpoint) < 0  # point away from the centroid
    else:
        flip = np.einsum("ij,ij->i", normals, np.asarray(viewpoint, float) - points) < 0
    out = normals.copy()
    out[flip] *= -1
    return out


def estimate_normals(points: np.ndarray, k: int = 20, radius: float | None = None,
                     viewpoint: np.ndarray | None = None) -> np.ndarray:
    normals, _ = normals_from_covariances(local_covariances(points, k=k, radius=radius))
    return orient_normals(np.asarray(points, float), normals, viewpoint)
