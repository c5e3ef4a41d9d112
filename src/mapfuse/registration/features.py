"""Local 3D features: a sign-invariant FPFH (Rusu 2009), compiled passes over each point's neighbours.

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

from mapfuse.core.errors import InputError
from mapfuse.geometry.neighbors import local_covariances, normals_from_covariances
from mapfuse.registration.pool import _pool, resolve_threads

BINS = 11


def fpfh(points: np.ndarray, radius: float, normal_radius: float | None = None,
         normals: np.ndarray | None = None, signed: bool = False, num_threads: int = 2) -> np.ndarray:
    """(N, 33) features for ``points`` with neighbours inside ``radius``.

    ``signed``: the given normals are oriented consistently (toward a known sensor), so their sign is
    information and the classic FPFH angles are kept instead of the sign-invariant ones.
    ``num_threads``: threads of the compiled passes (0: every core)."""
    points = np.asarray(points, float)
    n = len(points)
    if n < 5:
        raise InputError(f"features need at least 5 points, got {n}")
    centred = points - points.mean(axis=0)
    normal_radius = normal_radius or radius / 2.0
    # one neighbour search for both jobs: the normals' neighbourhood is usually inside the feature radius
    search = max(radius, normal_radius) if normals is None else radius
    pairs = cKDTree(centred).query_pairs(search, output_type="ndarray").astype(np.int64)
    start, nbr = _both_ways(n, pairs)
    threads = _threads(num_threads, len(pairs))
    if normals is None:
        covs = np.empty((n, 3, 3))
        _split(threads, n, _covariance_rows, centred, start, nbr, normal_radius, covs)
        normals, _ = normals_from_covariances(covs)
    normals = np.ascontiguousarray(normals, float)
    if len(pairs) == 0 or (search > radius and not np.any(
            np.sum((centred[pairs[:, 0]] - centred[pairs[:, 1]]) ** 2, axis=1) <= radius * radius)):
        raise InputError(f"no neighbours within feature radius {radius:g}; the cloud is too sparse for it")
    # pairs searched at the feature radius hold its neighbourhood exactly: no distance cut below then
    cut = np.inf if search == radius else radius
    spfh = np.empty((n, 3 * BINS))
    _split(threads, n, _spfh_rows, centred, normals, start, nbr, cut, bool(signed), spfh)
    feat = np.empty((n, 3 * BINS))
    _split(threads, n, _fpfh_rows, centred, start, nbr, cut, spfh, feat)
    return feat


PAIRS_PER_THREAD = 20_000  # below this a second thread costs more than it saves


def _threads(num_threads: int, pairs: int) -> int:
    return max(1, min(resolve_threads(num_threads), pairs // PAIRS_PER_THREAD))


def _split(threads: int, n: int, kernel, *args) -> None:
    """``kernel(lo, hi, *args)`` over [0, n) in ``threads`` ranges; the kernels release the GIL."""
    if threads == 1:
        kernel(0, n, *args)
        return
    bounds = [(k * n // threads, (k + 1) * n // threads) for k in range(threads)]
    list(_pool(threads).map(lambda lh: kernel(lh[0], lh[1], *args), bounds))


@numba.njit(cache=True)
def _both_ways(n: int, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each point's neighbours (both directions of every pair) as CSR rows, by a counting sort."""
    start = np.zeros(n + 1, np.int64)
    for p in range(len(pairs)):
        start[pairs[p, 0] + 1] += 1
        start[pairs[p, 1] + 1] += 1
    for i in range(n):
        start[i + 1] += start[i]
    fill = start[:-1].copy()
    nbr = np.empty(2 * len(pairs), np.int64)
    for p in range(len(pairs)):
        i, j = pairs[p, 0], pairs[p, 1]
        nbr[fill[i]] = j
        fill[i] += 1
        nbr[fill[j]] = i
        fill[j] += 1
    return start, nbr


@numba.njit(cache=True, nogil=True)
def _covariance_rows(lo, hi, c, start, nbr, radius, covs):
    """Sample covariance of each point and its neighbours within ``radius`` (isotropic radius^2 when
    fewer than 3 points: no plane to fit), as mapfuse.geometry.neighbors.local_covariances computes it."""
    r2 = radius * radius
    for i in range(lo, hi):
        x, y, z = c[i, 0], c[i, 1], c[i, 2]
        sx, sy, sz, sxx, sxy, sxz, syy, syz, szz = x, y, z, x * x, x * y, x * z, y * y, y * z, z * z
        cnt = 1.0
        for q in range(start[i], start[i + 1]):
            j = nbr[q]
            x, y, z = c[j, 0], c[j, 1], c[j, 2]
            if (x - c[i, 0]) ** 2 + (y - c[i, 1]) ** 2 + (z - c[i, 2]) ** 2 > r2:
                continue
            sx += x
            sy += y
            sz += z
            sxx += x * x
            sxy += x * y
            sxz += x * z
            syy += y * y
            syz += y * z
            szz += z * z
            cnt += 1.0
        if cnt < 3:
            covs[i] = np.eye(3) * r2
            continue
        mx, my, mz = sx / cnt, sy / cnt, sz / cnt
        covs[i, 0, 0] = sxx / cnt - mx * mx
        covs[i, 1, 1] = syy / cnt - my * my
        covs[i, 2, 2] = szz / cnt - mz * mz
        covs[i, 0, 1] = covs[i, 1, 0] = sxy / cnt - mx * my
        covs[i, 0, 2] = covs[i, 2, 0] = sxz / cnt - mx * mz
        covs[i, 1, 2] = covs[i, 2, 1] = syz / cnt - my * mz


@numba.njit(cache=True, nogil=True)
def _bin(value: float, lo: float, hi: float) -> int:
    b = int((value - lo) / (hi - lo) * BINS)  # truncation, then clipped: numpy's astype + clip
    return min(max(b, 0), BINS - 1)


@numba.njit(cache=True, nogil=True)
def _spfh_rows(lo, hi, c, normals, start, nbr, radius, signed, spfh):
    """SPFH of each point from its neighbours within ``radius``, each sub-histogram a mean over them."""
    a_lo, a_hi = (-np.pi, np.pi) if signed else (-np.pi / 2, np.pi / 2)
    t_lo = -1.0 if signed else 0.0
    r2 = radius * radius
    for i in range(lo, hi):
        spfh[i] = 0.0
        count = 0.0
        for q in range(start[i], start[i + 1]):
            j = nbr[q]
            dx, dy, dz = c[j, 0] - c[i, 0], c[j, 1] - c[i, 1], c[j, 2] - c[i, 2]
            d2 = dx * dx + dy * dy + dz * dz
            if d2 > r2:
                continue
            d = np.sqrt(d2)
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
            count += 1.0
        spfh[i] /= max(count, 1.0)


@numba.njit(cache=True, nogil=True)
def _fpfh_rows(lo, hi, c, start, nbr, radius, spfh, feat):
    """FPFH_i = SPFH_i + the 1/distance-weighted mean of the neighbours' SPFH, each sub-histogram
    scaled to sum 100 (PCL)."""
    r2 = radius * radius
    acc = np.empty(3 * BINS)
    for i in range(lo, hi):
        acc[:] = 0.0
        wsum = 0.0
        for q in range(start[i], start[i + 1]):
            j = nbr[q]
            d2 = (c[j, 0] - c[i, 0]) ** 2 + (c[j, 1] - c[i, 1]) ** 2 + (c[j, 2] - c[i, 2]) ** 2
            if d2 > r2 or d2 <= 1e-24:
                continue
            w = 1.0 / np.sqrt(d2)
            acc += w * spfh[j]
            wsum += w
        f = spfh[i] + acc / max(wsum, 1e-300)
        for h in range(3):
            tot = max(f[h * BINS:(h + 1) * BINS].sum(), 1e-300)
            feat[i, h * BINS:(h + 1) * BINS] = f[h * BINS:(h + 1) * BINS] / tot * 100.0


@dataclass
class FeatureNeighbours:
    """The feature-space queries every matcher of one scale hypothesis reads, made once: each source
    feature's two nearest target features and each target feature's nearest source feature."""

    distances: np.ndarray  # (n_source, 2)
    nearest: np.ndarray  # (n_source, 2) target indices
    back: np.ndarray  # (n_target,) source indices


def feature_neighbours(f_source: np.ndarray, f_target: np.ndarray, tree_target: cKDTree | None = None,
                       num_threads: int = 2, back_for_nearest_only: bool = False) -> FeatureNeighbours:
    """Both queries (``num_threads``: query threads, 0: every core).

    ``back_for_nearest_only``: the back query only for the target features that are some source
    feature's nearest (all the mutual filter reads; in 33 dimensions each query costs about as much as
    a scan), the others' ``back`` is -1."""
    tree_t = tree_target if tree_target is not None else cKDTree(f_target)
    workers = resolve_threads(num_threads)
    d, idx = tree_t.query(f_source, k=min(2, len(f_target)), workers=workers)
    d, idx = np.reshape(d, (len(f_source), -1)), np.reshape(idx, (len(f_source), -1))
    if d.shape[1] == 1:
        d, idx = np.c_[d, np.full(len(d), np.inf)], np.c_[idx, idx]
    tree_s = cKDTree(f_source)
    if back_for_nearest_only:
        wanted = np.unique(idx[:, 0])
        back = np.full(len(f_target), -1, np.int64)
        back[wanted] = tree_s.query(f_target[wanted], k=1, workers=workers)[1]
    else:
        _, back = tree_s.query(f_target, k=1, workers=workers)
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
