"""Local 3D features: a sign-invariant FPFH (Rusu 2009), fully vectorised over neighbour pairs.

Normals of a monocular or aerial map have no reliable orientation, so each pair feature first makes
the normals agree with the pair's own geometry: u = n_i flipped toward p_j, n_j flipped toward u.
The three angles (alpha in [-pi/2, pi/2], phi in [-1, 1], theta in [0, 1]) then no longer depend on
how the normals were oriented. 11 bins each, 33 values per point, as in PCL/Open3D.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

from mapfuse.errors import InputError
from mapfuse.registration.neighbors import local_covariances, normals_from_covariances

BINS = 11


def _hist(values: np.ndarray, owner: np.ndarray, n: int, lo: float, hi: float) -> np.ndarray:
    b = np.clip(((values - lo) / (hi - lo) * BINS).astype(np.int64), 0, BINS - 1)
    return np.bincount(owner * BINS + b, minlength=n * BINS).reshape(n, BINS).astype(float)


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
    i = np.concatenate([pairs[:, 0], pairs[:, 1]])
    j = np.concatenate([pairs[:, 1], pairs[:, 0]])
    dp = centred[j] - centred[i]
    d = np.linalg.norm(dp, axis=1)
    keep = d > 1e-12
    i, j, dp, d = i[keep], j[keep], dp[keep], d[keep]
    dpn = dp / d[:, None]
    if signed:
        u, nj = normals[i], normals[j]
    else:
        u = normals[i] * np.sign(np.einsum("ij,ij->i", normals[i], dpn) + 1e-12)[:, None]
        nj = normals[j] * np.sign(np.einsum("ij,ij->i", normals[j], u) + 1e-12)[:, None]
    v = np.cross(dpn, u)
    vn = np.linalg.norm(v, axis=1)
    v = v / np.maximum(vn, 1e-12)[:, None]
    w = np.cross(u, v)
    alpha = np.arctan2(np.einsum("ij,ij->i", w, nj), np.einsum("ij,ij->i", u, nj))
    phi = np.einsum("ij,ij->i", v, nj)
    theta = np.einsum("ij,ij->i", u, dpn)
    spfh = np.hstack([
        _hist(alpha, i, n, -np.pi if signed else -np.pi / 2, np.pi if signed else np.pi / 2),
        _hist(phi, i, n, -1.0, 1.0),
        _hist(theta, i, n, -1.0 if signed else 0.0, 1.0),
    ])
    counts = np.bincount(i, minlength=n).astype(float)
    spfh /= np.maximum(counts, 1.0)[:, None]
    # FPFH_i = SPFH_i + mean over neighbours of SPFH_j weighted by 1/distance
    W = sparse.csr_matrix((1.0 / d, (i, j)), shape=(n, n))
    wsum = np.asarray(W.sum(axis=1)).ravel()
    feat = spfh + (W @ spfh) / np.maximum(wsum, 1e-300)[:, None]
    # each of the three sub-histograms sums to 100, as in PCL
    feat = feat.reshape(n, 3, BINS)
    feat = feat / np.maximum(feat.sum(axis=2, keepdims=True), 1e-300) * 100.0
    return feat.reshape(n, 3 * BINS)


def match_features(f_source: np.ndarray, f_target: np.ndarray, mutual: bool = True, ratio: float = 0.95,
                   max_matches: int | None = None, tree_target: cKDTree | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Source/target index pairs of nearest features (mutual and Lowe-ratio filtered), best first."""
    tree_t = tree_target if tree_target is not None else cKDTree(f_target)
    d, idx = tree_t.query(f_source, k=2, workers=2)
    src = np.arange(len(f_source))
    tgt = idx[:, 0]
    score = d[:, 0] / np.maximum(d[:, 1], 1e-12)
    keep = score <= ratio if ratio < 1.0 else np.ones(len(src), bool)
    if mutual:
        _, back = cKDTree(f_source).query(f_target, k=1, workers=2)
        keep &= back[tgt] == src
    src, tgt, score = src[keep], tgt[keep], score[keep]
    order = np.argsort(score)
    if max_matches is not None:
        order = order[:max_matches]
    return src[order], tgt[order]
