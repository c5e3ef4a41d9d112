"""Global registration, step 1: candidate poses from feature matches, as typed records.

Per scale hypothesis: the largest pairwise-consistent sets of feature matches (greedy maximum cliques
on the consistency graph, then Umeyama and truncated least squares) and, with both sensors known,
poses from pairs of oriented correspondences (hypotheses.py). Each candidate carries the evidence the
verification and trust checks read.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from scipy.spatial import cKDTree

from mapfuse.core import transforms as tf
from mapfuse.core.alignment import umeyama
from mapfuse.geometry.neighbors import NeighborIndex
from mapfuse.registration.features import FeatureNeighbours, feature_neighbours
from mapfuse.registration.hypotheses import pair_hypotheses
from mapfuse.registration.max_clique import compatibility, largest_cliques
from mapfuse.registration.pool import resolve_threads


@dataclass
class Candidate:
    """One candidate T_target_source (centred frames) and its coarse support."""

    T: np.ndarray
    inliers: np.ndarray  # indices of the matches it explains
    fitness: float
    coverage: float
    rmse: float
    matches: int  # feature matches of its scale hypothesis
    hypothesis: float  # the scale hypothesis it came from
    band: float
    src_d: np.ndarray  # the source points downsampled for that hypothesis
    key: float  # coarse ranking: sqrt(fitness x coverage x consensus)


def greedy_cliques(adjacency: np.ndarray, seeds: int = 5) -> list[np.ndarray]:
    """Greedy cliques grown from the ``seeds`` highest-degree nodes, largest first.

    Each step adds the candidate with the highest degree and intersects the candidate set with its
    neighbours: O(K) per step, O(K x clique size) per seed (compiled: the numpy version spent ~40 ms
    per bunny call in a few thousand small array operations).
    """
    if len(adjacency) == 0:
        return []
    adjacency = np.ascontiguousarray(adjacency, dtype=np.bool_)
    degree = adjacency.sum(axis=1).astype(np.int64)
    out = [_grow_greedy(adjacency, degree, int(seed)) for seed in np.argsort(-degree)[:seeds]]
    out.sort(key=len, reverse=True)
    return out


@numba.njit(cache=True, nogil=True)
def _grow_greedy(adjacency: np.ndarray, degree: np.ndarray, seed: int) -> np.ndarray:
    n = len(adjacency)
    cand = adjacency[seed].copy()
    clique = np.empty(n, np.int64)
    clique[0] = seed
    size = 1
    while True:
        nxt, best = -1, -1
        for i in range(n):  # the first candidate of highest degree, as numpy's argmax picks it
            if cand[i] and degree[i] > best:
                nxt, best = i, degree[i]
        if nxt < 0:
            break
        clique[size] = nxt
        size += 1
        for i in range(n):
            cand[i] = cand[i] and adjacency[nxt, i]
    return clique[:size].copy()


@numba.njit(cache=True, nogil=True)
def _consistency(src: np.ndarray, tgt: np.ndarray, scale_lo: float, scale_hi: float, eps: float) -> np.ndarray:
    """Pairwise scale-consistency of matches: |t_i - t_j| within [lo, hi] x |s_i - s_j| (+- eps). One
    compiled pass instead of two distance matrices and their temporaries (~50 ms per bunny call)."""
    n = len(src)
    ok = np.zeros((n, n), np.bool_)
    for i in range(n):
        for j in range(i + 1, n):
            ds = np.sqrt((src[i, 0] - src[j, 0]) ** 2 + (src[i, 1] - src[j, 1]) ** 2 + (src[i, 2] - src[j, 2]) ** 2)
            dt = np.sqrt((tgt[i, 0] - tgt[j, 0]) ** 2 + (tgt[i, 1] - tgt[j, 1]) ** 2 + (tgt[i, 2] - tgt[j, 2]) ** 2)
            if scale_lo * ds - eps <= dt <= scale_hi * ds + eps:
                ok[i, j] = True
                ok[j, i] = True
    return ok


@numba.njit(cache=True, nogil=True)
def _consistency_up(src: np.ndarray, tgt: np.ndarray, scale_lo: float, scale_hi: float, eps: float,
                    up: np.ndarray, sin_tilt: float) -> np.ndarray:
    """_consistency for a rotation about ``up`` (both clouds' up, unit; the source pre-rotated onto it): the
    height differences and the horizontal distances must agree each, the first signed (a yaw keeps what is
    above above), within ``eps`` plus what a tilt of asin(sin_tilt) moves over the pair's length. Two tests
    per pair instead of one distance: far fewer wrong matches stay consistent, and no flip is. Matches that
    share a point do not support each other."""
    n = len(src)
    ok = np.zeros((n, n), np.bool_)
    for i in range(n):
        for j in range(i + 1, n):
            a0, a1, a2 = src[i, 0] - src[j, 0], src[i, 1] - src[j, 1], src[i, 2] - src[j, 2]
            b0, b1, b2 = tgt[i, 0] - tgt[j, 0], tgt[i, 1] - tgt[j, 1], tgt[i, 2] - tgt[j, 2]
            zs = a0 * up[0] + a1 * up[1] + a2 * up[2]
            zt = b0 * up[0] + b1 * up[1] + b2 * up[2]
            hs = np.sqrt(max(a0 * a0 + a1 * a1 + a2 * a2 - zs * zs, 0.0))
            ht = np.sqrt(max(b0 * b0 + b1 * b1 + b2 * b2 - zt * zt, 0.0))
            if a0 * a0 + a1 * a1 + a2 * a2 <= 1e-24 or b0 * b0 + b1 * b1 + b2 * b2 <= 1e-24:
                continue  # two matches of one point are rivals, not support
            slack = eps + sin_tilt * np.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
            z_lo, z_hi = (scale_lo * zs, scale_hi * zs) if zs >= 0 else (scale_hi * zs, scale_lo * zs)
            if (scale_lo * hs - slack <= ht <= scale_hi * hs + slack) and (z_lo - slack <= zt <= z_hi + slack):
                ok[i, j] = True
                ok[j, i] = True
    return ok


def up_basis(up: np.ndarray) -> np.ndarray:
    """A rotation whose third column is ``up`` (unit): coordinates B.T @ p have the height last."""
    u = np.asarray(up, float) / np.linalg.norm(up)
    a = np.eye(3)[int(np.argmin(np.abs(u)))]
    e1 = np.cross(u, a)
    e1 /= np.linalg.norm(e1)
    return np.column_stack([e1, np.cross(u, e1), u])


def rotation_onto(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking direction ``a`` onto direction ``b``."""
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    if c < -1.0 + 1e-12:  # opposite: half a turn about any axis normal to a
        return 2.0 * np.outer(up_basis(a)[:, 0], up_basis(a)[:, 0]) - np.eye(3)
    return tf.so3_exp(v / max(np.linalg.norm(v), 1e-300) * np.arctan2(np.linalg.norm(v), c))


def tilt_deg(T: np.ndarray, source_up: np.ndarray, target_up: np.ndarray | None = None) -> float:
    """Angle between the source's up carried by T (a rotation or similarity, 3x3 or 4x4) and the target's up
    (``source_up`` itself when not given): 0 for a pure yaw about it."""
    v = np.asarray(T, float)[:3, :3] @ np.asarray(source_up, float)
    u = np.asarray(source_up if target_up is None else target_up, float)
    return float(np.degrees(np.arccos(np.clip(v @ u / (np.linalg.norm(v) * np.linalg.norm(u)), -1.0, 1.0))))


def umeyama_yaw(source: np.ndarray, target: np.ndarray, up: np.ndarray, with_scale: bool) -> np.ndarray:
    """umeyama restricted to a rotation about ``up`` (the source pre-rotated onto the target's up): the yaw
    from the horizontal cross-covariance, the scale (if asked for) and the translation in closed form."""
    B = up_basis(up)
    src, dst = np.asarray(source, float) @ B, np.asarray(target, float) @ B
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    ds, dd = src - mu_s, dst - mu_d
    a = float(np.sum(ds[:, 0] * dd[:, 0] + ds[:, 1] * dd[:, 1]))
    b = float(np.sum(ds[:, 0] * dd[:, 1] - ds[:, 1] * dd[:, 0]))
    th = np.arctan2(b, a)
    Rz = np.array([[np.cos(th), -np.sin(th), 0.0], [np.sin(th), np.cos(th), 0.0], [0.0, 0.0, 1.0]])
    s = 1.0
    if with_scale:
        var_s = float(np.sum(ds * ds))
        s = float(np.sum(dd * (ds @ Rz.T)) / var_s) if var_s > 1e-300 else 1.0
    R = B @ Rz @ B.T
    t = B @ (mu_d - s * Rz @ mu_s)
    return tf.make_transform(R, t, scale=s) if with_scale else tf.make_transform(R, t)


def _fit(src, tgt, with_scale, up):
    return umeyama(src, tgt, with_scale=with_scale) if up is None else umeyama_yaw(src, tgt, up, with_scale)


def _fit_clique(src, tgt, clique, eps, with_scale, up=None):
    T = _fit(src[clique], tgt[clique], with_scale, up)
    inliers = clique
    for _ in range(5):  # truncated least squares: re-fit on every match within eps
        r = np.linalg.norm(tf.apply(T, src) - tgt, axis=1)
        new = np.nonzero(r <= eps)[0]
        if len(new) < 3 or np.array_equal(new, inliers):
            break
        inliers = new
        T = _fit(src[inliers], tgt[inliers], with_scale, up)
    return T, inliers


def _consistent(src_c, tgt_c, lo, hi, eps, up, sin_tilt):
    if up is None:
        return _consistency(src_c, tgt_c, lo, hi, eps)
    return _consistency_up(src_c, tgt_c, lo, hi, eps, np.ascontiguousarray(up, float), float(sin_tilt))


def robust_similarity(src: np.ndarray, tgt: np.ndarray, scale_guess: float, scale_band: float, eps: float,
                      with_scale: bool, seeds: int = 5, up: np.ndarray | None = None,
                      sin_tilt: float = 0.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Candidate (T, inlier indices) from matched points with mostly-outlier correspondences, best first.
    ``up``: both clouds' up direction (the source pre-rotated onto it): rotations about it only, a tilt of
    up to asin(``sin_tilt``) tolerated in the consistency test."""
    if len(src) < 3:
        return []
    lo, hi = (scale_guess / scale_band, scale_guess * scale_band) if with_scale else (1.0, 1.0)
    src_c = np.ascontiguousarray(src - src.mean(axis=0), float)
    tgt_c = np.ascontiguousarray(tgt - tgt.mean(axis=0), float)
    out = []
    for clique in greedy_cliques(_consistent(src_c, tgt_c, lo, hi, 2 * eps, up, sin_tilt), seeds):
        if len(clique) < 3:
            continue
        if with_scale:  # tighter second pass with the clique's own scale
            sc = tf.sim3_decompose(_fit(src[clique], tgt[clique], True, up))[0]
            tight = greedy_cliques(_consistent(src_c, tgt_c, sc, sc, 2 * eps, up, sin_tilt), 1)
            if tight and len(tight[0]) >= max(3, 0.8 * len(clique)):
                clique = tight[0]
        out.append(_fit_clique(src, tgt, clique, eps, with_scale, up))
    out.sort(key=lambda c: len(c[1]), reverse=True)
    return out


def nearest_both_ways(f_s: np.ndarray, f_t: np.ndarray, tree_t: cKDTree, num_threads: int = 2,
                      neighbours: FeatureNeighbours | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Every source point's nearest target feature and every target point's nearest source feature:
    no mutual or ratio filter, which would drop the few true matches of a grazing overlap.
    ``num_threads``: the query threads (0: every core); ``neighbours``: the queries, made already."""
    nb = neighbours if neighbours is not None else feature_neighbours(f_s, f_t, tree_t, num_threads)
    st, ts = nb.nearest[:, 0], nb.back
    pairs = np.unique(np.concatenate([np.c_[np.arange(len(f_s)), st], np.c_[ts, np.arange(len(f_t))]]), axis=0)
    return pairs[:, 0], pairs[:, 1]


def top_k_both_ways(f_s: np.ndarray, f_t: np.ndarray, k: int, tree_t: cKDTree,
                    num_threads: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Each source feature's k nearest target features and each target feature's k nearest source
    features, no mutual or ratio filter (KISS-Matcher / TEASER++'s larger candidate set).
    ``num_threads``: the query threads (0: every core), the config's ``num_threads``."""
    k_s, k_t = min(k, len(f_t)), min(k, len(f_s))
    workers = resolve_threads(num_threads)
    _, st = tree_t.query(f_s, k=k_s, workers=workers)
    _, ts = cKDTree(f_s).query(f_t, k=k_t, workers=workers)
    pairs = np.unique(np.concatenate([np.c_[np.repeat(np.arange(len(f_s)), k_s), np.reshape(st, -1)],
                                      np.c_[np.reshape(ts, -1), np.repeat(np.arange(len(f_t)), k_t)]]), axis=0)
    return pairs[:, 0], pairs[:, 1]


def full_graph_candidates(src, tgt, scale_guess, scale_band, eps, cfg, up: np.ndarray | None = None,
                          sin_tilt: float = 0.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Candidates from the largest cliques of the whole compatibility graph (max_clique.py), each fitted
    by Umeyama and truncated least squares, best supported first. Matches beyond
    ``cfg.max_graph_matches`` (memory: n^2 bytes) are dropped at random."""
    if len(src) > cfg.max_graph_matches:
        keep = np.sort(np.random.default_rng(cfg.seed).choice(len(src), cfg.max_graph_matches, replace=False))
        src, tgt, back = src[keep], tgt[keep], keep
    else:
        back = np.arange(len(src))
    lo, hi = (scale_guess / scale_band, scale_guess * scale_band) if cfg.with_scale else (1.0, 1.0)
    if up is None:
        adj = compatibility(np.ascontiguousarray(src, float), np.ascontiguousarray(tgt, float), lo, hi,
                            cfg.graph_tolerance * eps)
    else:
        adj = _consistency_up(np.ascontiguousarray(src, float), np.ascontiguousarray(tgt, float), lo, hi,
                              cfg.graph_tolerance * eps, np.ascontiguousarray(up, float), float(sin_tilt))
    out = []
    for clique in largest_cliques(adj, cfg.clique_seeds):
        if len(clique) >= 3:
            T, inl = _fit_clique(src, tgt, clique, eps, cfg.with_scale, up)
            out.append((T, back[inl]))
    out.sort(key=lambda c: len(c[1]), reverse=True)
    return out


def pair_candidates(src, n_src, tgt, n_tgt, s_h, band, eps, voxel, cfg, rng) -> list[tuple[np.ndarray, np.ndarray]]:
    """Poses from oriented correspondence pairs with the matches they explain. Not re-fitted on those:
    a true pose explains only the few true matches, and a least-squares fit over them and the
    outliers that happen to lie near would pull it away."""
    Ts = pair_hypotheses(src, n_src, tgt, n_tgt, eps, s_h / band, s_h * band, min_length=2.5 * voxel, rng=rng,
                         with_scale=cfg.with_scale, samples=cfg.pair_samples, keep=cfg.pair_candidates,
                         workers=resolve_threads(cfg.num_threads))
    return [(T, np.nonzero(np.linalg.norm(tf.apply(T, src) - tgt, axis=1) <= eps)[0]) for T in Ts]


def overlap(T, src_d, tgt_d, index_t, eps, index_s: NeighborIndex | None = None) -> tuple[float, float, float]:
    """(fitness, coverage, rmse): source fraction near the target, target fraction near the moved source.
    ``index_s``: an index on ``src_d`` kept by a caller scoring many poses of it; the coverage is then
    measured in the source frame (the target moved back, eps divided by the scale), the same numbers
    without a tree per pose."""
    moved = tf.apply(T, src_d)
    _, d2 = index_t.nearest(moved)
    within = d2 <= eps * eps
    if index_s is None:
        _, d2_back = NeighborIndex(moved).nearest(tgt_d)
        eps_back = eps
    else:
        _, d2_back = index_s.nearest(tf.apply(tf.invert(T), tgt_d))
        eps_back = eps / tf.sim3_decompose(T)[0]
    rmse = float(np.sqrt(d2[within].mean())) if within.any() else float("inf")
    return float(within.mean()), float((d2_back <= eps_back * eps_back).mean()), rmse


def distinct_poses(Ta: np.ndarray, Tb: np.ndarray, eps: float) -> bool:
    """Poses that differ by more than 10 deg, 10 inlier thresholds of translation or 10 % of scale."""
    e = tf.transform_errors(Ta, Tb)
    return e["rotation_error_deg"] > 10.0 or e["translation_error"] > 10.0 * eps or e["scale_error"] > 0.1
