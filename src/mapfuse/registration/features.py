"""Local 3D features: a sign-invariant FPFH (Rusu 2009), one compiled pass over the neighbour pairs.

Normals of a monocular or aerial map have no reliable orientation, so each pair feature first makes
the normals agree with the pair's own geometry: u = n_i flipped toward p_j, n_j flipped toward u.
The three angles (alpha in [-pi/2, pi/2], phi in [-1, 1], theta in [0, 1]) then no longer depend on
how the normals were oriented. 11 bins each, 33 values per point, as in PCL/Open3D.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from scipy.spatial import cKDTree

from mapfuse.errors import InputError
from mapfuse.registration.neighbors import local_covariances, normals_from_covariances
from mapfuse.registration.pool import resolve_threads

BINS = 11


def fpfh(points: np.ndarray, radius: float, normal_radius: float | None = None,
         normals: np.ndarray | None = None, signed: bool = False) -> np.ndarray:
    """(N, 33) features for ``points`` with neighbours inside ``radius``.

    ``signed``: the given normals are oriented consistently (toward a known sensor), so their sign is
    information and the classic FPFH angles are kept instead of the sign-invariant ones."""
    points = np.asarray(points, float)
    n = len(points)
    if n < 5:
        raise InputError(f"features need at least 5 points, got {n}")
    centred = points - points.mean(axis=0)
    if normals is None:
        covs = local_covariances(centred, radius=normal_radius or radius / 2.0)
        normals, _ = normals_from_covariances(covs)
    tree = cKDTree(centred)
    pairs = tree.query_pairs(radius, output_type="ndarray")
    if len(pairs) == 0:
        raise InputError(f"no neighbours within feature radius {radius:g}; the cloud is too sparse for it")
    return _fpfh_kernel(centred, np.ascontiguousarray(normals, float), pairs.astype(np.int64), bool(signed))


@numba.njit(cache=True)
def _bin(value: float, lo: float, hi: float) -> int:
    b = int((value - lo) / (hi - lo) * BINS)  # truncation, then clipped: numpy's astype + clip
    return min(max(b, 0), BINS - 1)


@numba.njit(cache=True)
def _fpfh_kernel(c: np.ndarray, normals: np.ndarray, pairs: np.ndarray, signed: bool) -> np.ndarray:
    """SPFH per point from every neighbour pair (both directions), then FPFH_i = SPFH_i + the
    1/distance-weighted mean of the neighbours' SPFH, each sub-histogram scaled to sum 100 (PCL).
    One pass over the pairs instead of a dozen (pairs, 3) temporaries and a sparse matrix."""
    n = len(c)
    spfh = np.zeros((n, 3 * BINS))
    counts = np.zeros(n)
    a_lo, a_hi = (-np.pi, np.pi) if signed else (-np.pi / 2, np.pi / 2)
    t_lo = -1.0 if signed else 0.0
    for p in range(2 * len(pairs)):
        if p < len(pairs):
            i, j = pairs[p, 0], pairs[p, 1]
        else:
            i, j = pairs[p - len(pairs), 1], pairs[p - len(pairs), 0]
        dx, dy, dz = c[j, 0] - c[i, 0], c[j, 1] - c[i, 1], c[j, 2] - c[i, 2]
        d = np.sqrt(dx * dx + dy * dy + dz * dz)
        if d <= 1e-12:
            continue
        dx, dy, dz = dx / d, dy / d, dz / d
        ux, uy, uz = normals[i, 0], normals[i, 1], normals[i, 2]
        nx, ny, nz = normals[j, 0], normals[j, 1], normals[j, 2]
        if not signed:
            # normals made to agree with the pair's geometry: the angles no longer depend on their sign
            su = 1.0 if ux * dx + uy * dy + uz * dz + 1e-12 >= 0 else -1.0
            ux, uy, uz = su * ux, su * uy, su * uz
            sn = 1.0 if nx * ux + ny * uy + nz * uz + 1e-12 >= 0 else -1.0
            nx, ny, nz = sn * nx, sn * ny, sn * nz
        vx, vy, vz = dy * uz - dz * uy, dz * ux - dx * uz, dx * uy - dy * ux
        vn = max(np.sqrt(vx * vx + vy * vy + vz * vz), 1e-12)
        vx, vy, vz = vx / vn, vy / vn, vz / vn
        wx, wy, wz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
        alpha = np.arctan2(wx * nx + wy * ny + wz * nz, ux * nx + uy * ny + uz * nz)
        phi = vx * nx + vy * ny + vz * nz
        theta = ux * dx + uy * dy + uz * dz
        spfh[i, _bin(alpha, a_lo, a_hi)] += 1.0
        spfh[i, BINS + _bin(phi, -1.0, 1.0)] += 1.0
        spfh[i, 2 * BINS + _bin(theta, t_lo, 1.0)] += 1.0
        counts[i] += 1.0
    for i in range(n):
        spfh[i] /= max(counts[i], 1.0)
    acc = np.zeros((n, 3 * BINS))
    wsum = np.zeros(n)
    for p in range(len(pairs)):
        i, j = pairs[p, 0], pairs[p, 1]
        d = np.sqrt((c[j, 0] - c[i, 0]) ** 2 + (c[j, 1] - c[i, 1]) ** 2 + (c[j, 2] - c[i, 2]) ** 2)
        if d <= 1e-12:
            continue
        w = 1.0 / d
        acc[i] += w * spfh[j]
        acc[j] += w * spfh[i]
        wsum[i] += w
        wsum[j] += w
    feat = np.empty((n, 3 * BINS))
    for i in range(n):
        f = spfh[i] + acc[i] / max(wsum[i], 1e-300)
        for h in range(3):
            tot = max(f[h * BINS:(h + 1) * BINS].sum(), 1e-300)
            feat[i, h * BINS:(h + 1) * BINS] = f[h * BINS:(h + 1) * BINS] / tot * 100.0
    return feat


@dataclass
class FeatureNeighbours:
    """The feature-space queries every matcher of one scale hypothesis reads, made once: each source
    feature's two nearest target features and each target feature's nearest source feature."""

    distances: np.ndarray  # (n_source, 2)
    nearest: np.ndarray  # (n_source, 2) target indices
    back: np.ndarray  # (n_target,) source indices


def feature_neighbours(f_source: np.ndarray, f_target: np.ndarray, tree_target: cKDTree | None = None,
                       num_threads: int = 2) -> FeatureNeighbours:
    """Both queries (``num_threads``: query threads, 0: every core)."""
    tree_t = tree_target if tree_target is not None else cKDTree(f_target)
    workers = resolve_threads(num_threads)
    d, idx = tree_t.query(f_source, k=min(2, len(f_target)), workers=workers)
    d, idx = np.reshape(d, (len(f_source), -1)), np.reshape(idx, (len(f_source), -1))
    if d.shape[1] == 1:
        d, idx = np.c_[d, np.full(len(d), np.inf)], np.c_[idx, idx]
    _, back = cKDTree(f_source).query(f_target, k=1, workers=workers)
    return FeatureNeighbours(d, idx, back)


def match_features(f_source: np.ndarray, f_target: np.ndarray, mutual: bool = True, ratio: float = 0.95,
                   max_matches: int | None = None, tree_target: cKDTree | None = None,
                   num_threads: int = 2, neighbours: FeatureNeighbours | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Source/target index pairs of nearest features (mutual and Lowe-ratio filtered), best first.
    ``num_threads``: the query threads (0: every core); ``neighbours``: the queries, made already."""
    nb = neighbours if neighbours is not None else feature_neighbours(f_source, f_target, tree_target, num_threads)
    d, idx = nb.distances, nb.nearest
    src = np.arange(len(f_source))
    tgt = idx[:, 0]
    score = d[:, 0] / np.maximum(d[:, 1], 1e-12)
    keep = score <= ratio if ratio < 1.0 else np.ones(len(src), bool)
    if mutual:
        keep &= nb.back[tgt] == src
    src, tgt, score = src[keep], tgt[keep], score[keep]
    order = np.argsort(score)
    if max_matches is not None:
        order = order[:max_matches]
    return src[order], tgt[order]
