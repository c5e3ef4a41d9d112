"""A compiled k-d tree (numba) whose queries run inside the registration kernels.

small_gicp's tree holds the GIL during a query and forks its OpenMP pool per call: below a few thousand
queries a 2-thread call waited at its barrier longer than it searched on a busy machine, so registration
ran its searches on one thread. This tree's queries are plain ``nogil`` functions: the linearisation
kernel searches each source point's neighbour itself (no separate pass, no index arrays to copy) and
the covariance kernel gathers its k neighbours in the same loop, both on the thread pool of
``compiled.py``. Exact search (same neighbours as any exact k-d tree, up to ties).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mapfuse.core.errors import InputError
from mapfuse.registration.pool import run_ranges

LEAF_SIZE = 12  # points per leaf: a scan of ~12 contiguous points costs about one more level of descent
_STACK = 96  # deeper than any tree this builds (depth ~ log2(n / LEAF_SIZE) + the far branches pushed)


@njit(cache=True, nogil=True)
def _select(perm, pts, lo, hi, kth, dim):
    """Reorder perm[lo:hi] so that perm[kth] holds the kth smallest key along ``dim`` (quickselect)."""
    while hi - lo > 1:
        a = pts[perm[lo], dim]
        b = pts[perm[(lo + hi - 1) // 2], dim]
        c = pts[perm[hi - 1], dim]
        pivot = max(min(a, b), min(max(a, b), c))
        i, j = lo, hi - 1
        while i <= j:
            while pts[perm[i], dim] < pivot:
                i += 1
            while pts[perm[j], dim] > pivot:
                j -= 1
            if i <= j:
                perm[i], perm[j] = perm[j], perm[i]
                i += 1
                j -= 1
        if kth <= j:
            hi = j + 1
        elif kth >= i:
            lo = i
        else:
            return


@njit(cache=True, nogil=True)
def build_tree(points, leaf_size):
    """(sorted points, their original indices, node start, end, split dimension (-1: leaf), split value,
    left child, right child): median splits on the widest dimension."""
    n = points.shape[0]
    perm = np.arange(n)
    cap = 2 * (n // max(leaf_size // 2, 1) + 1)
    start = np.empty(cap, np.int64)
    end = np.empty(cap, np.int64)
    dim = np.full(cap, -1, np.int64)
    left = np.full(cap, -1, np.int64)
    right = np.full(cap, -1, np.int64)
    split = np.zeros(cap)
    start[0], end[0] = 0, n
    count = 1
    todo = np.empty(cap, np.int64)
    todo[0] = 0
    top = 1
    while top > 0:
        top -= 1
        node = todo[top]
        lo, hi = start[node], end[node]
        best, spread = 0, -1.0
        for d in range(3):
            mn, mx = np.inf, -np.inf
            for p in range(lo, hi):
                v = points[perm[p], d]
                mn = min(mn, v)
                mx = max(mx, v)
            if mx - mn > spread:
                best, spread = d, mx - mn
        if hi - lo <= leaf_size or spread <= 0.0:  # identical points: one leaf, however many
            continue
        mid = (lo + hi) // 2
        _select(perm, points, lo, hi, mid, best)
        dim[node] = best
        split[node] = points[perm[mid], best]
        left[node], right[node] = count, count + 1
        start[count], end[count] = lo, mid
        start[count + 1], end[count + 1] = mid, hi
        todo[top] = count
        todo[top + 1] = count + 1
        top += 2
        count += 2
    sorted_pts = np.empty((n, 3))
    for p in range(n):
        for d in range(3):
            sorted_pts[p, d] = points[perm[p], d]
    return (sorted_pts, perm, start[:count].copy(), end[:count].copy(), dim[:count].copy(),
            split[:count].copy(), left[:count].copy(), right[:count].copy())


def _make_descent(single: bool):
    """The one descent behind the nearest and the k-nearest queries, compiled twice: ``single`` (a
    constant numba folds) keeps the nearest match in registers; otherwise the k nearest are kept sorted
    in out_p / out_d (the register-only version measured 25-35 % faster than k = 1 through the arrays).

    Finds the points nearest (q0, q1, q2) closer than sqrt(bound) (a finite bound, a match known to be
    that close, prunes from the root on); positions are in the tree's sorted order. Returns (count,
    nearest position, its squared distance)."""

    @njit(nogil=True, inline="always")
    def descent(q0, q1, q2, k, bound, pts, start, end, dim, split, left, right, stack_node, stack_bound,
                out_p, out_d):
        cnt = 0
        best_p = -1
        worst = bound
        stack_node[0] = 0
        stack_bound[0] = 0.0
        sp = 1
        while sp > 0:
            sp -= 1
            if stack_bound[sp] >= worst:
                continue
            node = stack_node[sp]
            while dim[node] >= 0:
                dd = dim[node]
                diff = (q0 if dd == 0 else (q1 if dd == 1 else q2)) - split[node]
                if diff < 0.0:
                    near, far = left[node], right[node]
                else:
                    near, far = right[node], left[node]
                if diff * diff < worst:
                    stack_node[sp] = far
                    stack_bound[sp] = diff * diff
                    sp += 1
                node = near
            for p in range(start[node], end[node]):
                d0 = pts[p, 0] - q0
                d1 = pts[p, 1] - q1
                d2 = pts[p, 2] - q2
                d = d0 * d0 + d1 * d1 + d2 * d2
                if d < worst:
                    if single:
                        best_p = p
                        worst = d
                        cnt = 1
                        continue
                    pos = cnt if cnt < k else k - 1
                    while pos > 0 and out_d[pos - 1] > d:
                        out_d[pos] = out_d[pos - 1]
                        out_p[pos] = out_p[pos - 1]
                        pos -= 1
                    out_d[pos] = d
                    out_p[pos] = p
                    if cnt < k:
                        cnt += 1
                    if cnt == k:
                        worst = out_d[k - 1]
        return cnt, best_p, worst

    return descent


_nearest_descent = _make_descent(True)
descend_k = _make_descent(False)


@njit(cache=True, nogil=True, inline="always")
def nearest_one(q0, q1, q2, max_d2, pts, perm, start, end, dim, split, left, right, stack_node, stack_bound,
                hint=-1, hint_d2=np.inf):
    """(original index, squared distance) of the nearest point closer than sqrt(max_d2), else (-1, inf).

    ``hint`` (an original index, e.g. last iteration's match, at squared distance ``hint_d2``) starts
    the search with a tight bound, so fewer branches are visited; the answer is the same."""
    bound = max_d2
    if hint >= 0 and hint_d2 < bound:
        bound = hint_d2
    # the single-match descent never writes its output arrays: the stacks stand in for them
    cnt, p, d = _nearest_descent(q0, q1, q2, 1, bound, pts, start, end, dim, split, left, right, stack_node,
                                 stack_bound, stack_node, stack_bound)
    if cnt > 0:
        return perm[p], d
    if bound < max_d2:  # the hint itself is the nearest
        return hint, hint_d2
    return -1, np.inf


@njit(cache=True, nogil=True, inline="always")
def knn_one(q0, q1, q2, k, pts, perm, start, end, dim, split, left, right, stack_node, stack_bound, out_i, out_d,
            bound=np.inf):
    """The k nearest points, nearest first, into out_i / out_d (original indices); returns how many.
    ``bound``: a squared distance within which at least k points are known to lie (prunes earlier)."""
    cnt = descend_k(q0, q1, q2, k, bound, pts, start, end, dim, split, left, right, stack_node, stack_bound,
                    out_i, out_d)[0]
    for a in range(cnt):
        out_i[a] = perm[out_i[a]]
    return cnt


@njit(cache=True, nogil=True)
def knn_range(lo, hi, queries, k, pts, perm, start, end, dim, split, left, right, out_i, out_d):
    stack_node = np.empty(_STACK, np.int64)
    stack_bound = np.empty(_STACK)
    for i in range(lo, hi):
        knn_one(queries[i, 0], queries[i, 1], queries[i, 2], k, pts, perm, start, end, dim, split, left, right,
                stack_node, stack_bound, out_i[i], out_d[i])


@njit(cache=True, nogil=True)
def nearest_range(lo, hi, queries, max_d2, pts, perm, start, end, dim, split, left, right, out_i, out_d):
    stack_node = np.empty(_STACK, np.int64)
    stack_bound = np.empty(_STACK)
    for i in range(lo, hi):
        out_i[i], out_d[i] = nearest_one(queries[i, 0], queries[i, 1], queries[i, 2], max_d2, pts, perm, start, end,
                                         dim, split, left, right, stack_node, stack_bound)


class KdTree:
    """Exact nearest / k-nearest search over a point set, queries split across the compiled loop's threads.

    Same interface as :class:`mapfuse.geometry.neighbors.NeighborIndex` (queries in the frame of the
    points given; indices int64, squared distances)."""

    def __init__(self, points: np.ndarray, num_threads: int = 2):
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
            raise InputError(f"a k-d tree needs N x 3 points, got shape {points.shape}")
        self.offset = np.zeros(3)
        self.num_threads = num_threads
        self.size = len(points)
        self.arrays = build_tree(np.ascontiguousarray(points), LEAF_SIZE)

    def nearest(self, query: np.ndarray, max_distance: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
        """Index and squared distance of the nearest point of each query (-1 / inf beyond ``max_distance``)."""
        q = np.ascontiguousarray(query, dtype=np.float64)
        idx = np.empty(len(q), np.int64)
        d2 = np.empty(len(q))
        md2 = float(max_distance) ** 2 if np.isfinite(max_distance) else np.inf
        run_ranges(self.num_threads, len(q), nearest_range, q, md2, *self.arrays, idx, d2)
        return idx, d2

    def knn(self, query: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        if k > self.size:
            raise InputError(f"need at least {k} points for {k}-NN, cloud has {self.size}")
        q = np.ascontiguousarray(query, dtype=np.float64)
        idx = np.empty((len(q), k), np.int64)
        d2 = np.empty((len(q), k))
        run_ranges(self.num_threads, len(q), knn_range, q, int(k), *self.arrays, idx, d2)
        return idx, d2
