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


def _fit_clique(src, tgt, clique, eps, with_scale):
    T = umeyama(src[clique], tgt[clique], with_scale=with_scale)
    inliers = clique
    for _ in range(5):  # truncated least squares: re-fit on every match within eps
        r = np.linalg.norm(tf.apply(T, src) - tgt, axis=1)
        new = np.nonzero(r <= eps)[0]
        if len(new) < 3 or np.array_equal(new, inliers):
            break
        inliers = new
        T = umeyama(src[inliers], tgt[inliers], with_scale=with_scale)
    return T, inliers


def robust_similarity(src: np.ndarray, tgt: np.ndarray, scale_guess: float, scale_band: float, eps: float,
                      with_scale: bool, seeds: int = 5) -> list[tuple[np.ndarray, np.ndarray]]:
    """Candidate (T, inlier indices) from matched points with mostly-outlier correspondences, best first."""
    if len(src) < 3:
        return []
    lo, hi = (scale_guess / scale_band, scale_guess * scale_band) if with_scale else (1.0, 1.0)
    src_c = np.ascontiguousarray(src - src.mean(axis=0), float)
    tgt_c = np.ascontiguousarray(tgt - tgt.mean(axis=0), float)
    out = []
    for clique in greedy_cliques(_consistency(src_c, tgt_c, lo, hi, 2 * eps), seeds):
        if len(clique) < 3:
            continue
        if with_scale:  # tighter second pass with the clique's own scale
            sc = tf.sim3_decompose(umeyama(src[clique], tgt[clique], with_scale=True))[0]
            tight = greedy_cliques(_consistency(src_c, tgt_c, sc, sc, 2 * eps), 1)
            if tight and len(tight[0]) >= max(3, 0.8 * len(clique)):
                clique = tight[0]
        out.append(_fit_clique(src, tgt, clique, eps, with_scale))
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


def full_graph_candidates(src, tgt, scale_guess, scale_band, eps, cfg) -> list[tuple[np.ndarray, np.ndarray]]:
    """Candidates from the largest cliques of the whole compatibility graph (max_clique.py), each fitted
    by Umeyama and truncated least squares, best supported first. Matches beyond
    ``cfg.max_graph_matches`` (memory: n^2 bytes) are dropped at random."""
    if len(src) > cfg.max_graph_matches:
        keep = np.sort(np.random.default_rng(cfg.seed).choice(len(src), cfg.max_graph_matches, replace=False))
        src, tgt, back = src[keep], tgt[keep], keep
    else:
        back = np.arange(len(src))
    lo, hi = (scale_guess / scale_band, scale_guess * scale_band) if cfg.with_scale else (1.0, 1.0)
    adj = compatibility(np.ascontiguousarray(src, float), np.ascontiguousarray(tgt, float), lo, hi,
                        cfg.graph_tolerance * eps)
    out = []
    for clique in largest_cliques(adj, cfg.clique_seeds):
        if len(clique) >= 3:
            T, inl = _fit_clique(src, tgt, clique, eps, cfg.with_scale)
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
