"""Large cliques of the FULL pairwise-compatibility graph of feature matches (compiled, numba).

Why not the greedy cliques of candidates.py: grown from the 5 highest-degree matches only, they find the
consensus of a pair that overlaps widely; where the pair overlaps 15-30 %, the true matches are ~0.5 % of
a top-k candidate set and their nodes are not the best connected ones (repetitive planes are). As in
TEASER++ / KISS-Matcher (PMC's heuristic), every node is a seed, ordered by its core number, and a seed
whose core number cannot beat the cliques already found is skipped, so the whole graph is searched at a
cost close to one greedy pass per promising node.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def compatibility(src: np.ndarray, tgt: np.ndarray, lo: float, hi: float, eps: float) -> np.ndarray:
    """(n, n) adjacency: matches i, j agree when |t_i - t_j| lies within [lo, hi] x |s_i - s_j| +- eps
    and neither end is shared (two matches of one point are rivals, not support)."""
    n = len(src)
    adj = np.zeros((n, n), np.bool_)
    for i in range(n):
        for j in range(i + 1, n):
            ds = np.sqrt((src[i, 0] - src[j, 0]) ** 2 + (src[i, 1] - src[j, 1]) ** 2 + (src[i, 2] - src[j, 2]) ** 2)
            dt = np.sqrt((tgt[i, 0] - tgt[j, 0]) ** 2 + (tgt[i, 1] - tgt[j, 1]) ** 2 + (tgt[i, 2] - tgt[j, 2]) ** 2)
            if ds > 1e-12 and dt > 1e-12 and dt >= lo * ds - eps and dt <= hi * ds + eps:
                adj[i, j] = True
                adj[j, i] = True
    return adj


@numba.njit(cache=True)
def core_numbers(adj: np.ndarray) -> np.ndarray:
    """k-core number of every node (Batagelj-Zaversnik peeling, O(n^2) on the dense matrix)."""
    n = len(adj)
    deg = np.zeros(n, np.int64)
    for i in range(n):
        deg[i] = adj[i].sum()
    core = np.zeros(n, np.int64)
    removed = np.zeros(n, np.bool_)
    for _ in range(n):
        v, best = -1, n + 1
        for i in range(n):  # the remaining node of least degree
            if not removed[i] and deg[i] < best:
                v, best = i, deg[i]
        removed[v] = True
        core[v] = deg[v]
        for u in range(n):
            if adj[v, u] and not removed[u] and deg[u] > deg[v]:
                deg[u] -= 1
    return core


@numba.njit(cache=True)
def _grow(adj: np.ndarray, seed: int, core: np.ndarray, degree: np.ndarray, floor: int) -> np.ndarray:
    """Greedy clique from ``seed``: candidates are its neighbours whose core number can still beat
    ``floor``; each step takes the candidate of highest degree, O(candidates) per step."""
    n = len(adj)
    cand = np.empty(n, np.int64)
    m = 0
    for u in range(n):
        if adj[seed, u] and core[u] >= floor:
            cand[m] = u
            m += 1
    clique = [seed]
    while m > 0:
        best, best_d = -1, -1
        for a in range(m):
            if degree[cand[a]] > best_d:
                best, best_d = cand[a], degree[cand[a]]
        clique.append(best)
        k = 0
        for a in range(m):
            if adj[best, cand[a]]:
                cand[k] = cand[a]
                k += 1
        m = k
    return np.sort(np.array(clique, np.int64))


@numba.njit(cache=True)
def _all_seeds(adj: np.ndarray, keep: int):
    n = len(adj)
    core = core_numbers(adj)
    degree = np.zeros(n, np.int64)
    for i in range(n):
        degree[i] = adj[i].sum()
    order = np.argsort(-core)
    sizes = np.zeros(keep, np.int64)  # the ``keep`` largest distinct cliques found, the smallest replaced
    members = np.full((keep, n), -1, np.int64)
    for v in order:
        floor = sizes.min()
        if core[v] + 1 <= floor:  # no clique through v (or any later node) can beat the smallest kept
            break
        c = _grow(adj, v, core, degree, floor)
        if len(c) <= floor:
            continue
        dup = False
        for w in range(keep):
            if sizes[w] == len(c) and np.all(members[w, :len(c)] == c):
                dup = True
                break
        if dup:
            continue
        w = np.argmin(sizes)
        sizes[w] = len(c)
        members[w, :] = -1
        members[w, :len(c)] = c
    return sizes, members


def largest_cliques(adjacency: np.ndarray, keep: int = 8) -> list[np.ndarray]:
    """Up to ``keep`` large cliques of the whole graph (every node tried as a seed), largest first;
    a clique reached again from another seed is kept once."""
    if len(adjacency) == 0:
        return []
    sizes, members = _all_seeds(np.ascontiguousarray(adjacency, dtype=np.bool_), keep)
    return [members[k, :sizes[k]].copy() for k in np.argsort(-sizes, kind="stable") if sizes[k] > 0]
