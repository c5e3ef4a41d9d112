"""Branch and bound over (x, y, yaw) for the global first pose on a large map (Cartographer's multi-resolution
correlative search, Hess et al. 2016).

Level h of the precomputed grids holds, per cell, the maximum of the match-score grid over the 2^h x 2^h
cells starting there, so the mean over the query points of level h at a translation bounds every
translation of that block from above. Blocks are split best-first and pruned when their bound cannot beat
the best leaf found; the answer is the exhaustive search's over the same discretisation (translations on
the score grid's cells, the given headings, point offsets rounded to cells), found scoring a small part of it.
A second search that skips leaves near the best gives the best rival, for the ambiguity test.
"""

from __future__ import annotations

import math

import numba
import numpy as np


def max_pyramid(score: np.ndarray, levels: int) -> list[np.ndarray]:
    """Level h: max of ``score`` (>= 0) over the 2^h x 2^h block starting at each cell (0 beyond the grid)."""
    out = [score]
    cur = score
    for h in range(1, levels + 1):
        s = 1 << (h - 1)  # two blocks of the level below, s cells apart, make one of this level
        a = cur.copy()
        if s < cur.shape[0]:
            a[:-s] = np.maximum(cur[:-s], cur[s:])
        b = a.copy()
        if s < a.shape[1]:
            b[:, :-s] = np.maximum(a[:, :-s], a[:, s:])
        out.append(b)
        cur = b
    return out


@numba.njit(cache=True)
def _bound(grid, di, dj, ti, tj, pad):
    nx, ny = grid.shape
    acc = 0.0
    for k in range(di.shape[0]):
        i = ti + di[k] + pad
        j = tj + dj[k] + pad
        if 0 <= i < nx and 0 <= j < ny:
            acc += grid[i, j]
    return acc / di.shape[0]


@numba.njit(cache=True)
def _search(pyr, pad, offsets_i, offsets_j, free, top, excl_i, excl_j, excl_r2):
    """Best (score, ti, tj, yaw index) over all yaws; leaves within sqrt(excl_r2) cells of (excl_i, excl_j)
    or not free are skipped. ``pyr`` is (levels + 1, nx + pad, ny + pad), the grid shifted by ``pad`` cells
    so that a block starting before the grid still bounds the cells of it that lie inside."""
    nx, ny = free.shape
    ny_yaw = offsets_i.shape[0]
    best = -1.0
    bi, bj, by = -1, -1, -1
    # the stack holds (bound, level, ti, tj, yaw); best-first at the top level, depth-first below: it never
    # holds more than the top-level blocks plus 4 per level of the path being split
    step = 1 << top
    cap = ((nx + step - 1) // step) * ((ny + step - 1) // step) * ny_yaw + 4 * (top + 1) + 16
    st_b = np.empty(cap)
    st = np.empty((cap, 4), dtype=np.int64)
    n = 0
    cand_b = []
    cand = []
    for y in range(ny_yaw):
        for ti in range(0, nx, step):
            for tj in range(0, ny, step):
                cand_b.append(_bound(pyr[top], offsets_i[y], offsets_j[y], ti, tj, pad))
                cand.append((top, ti, tj, y))
    order = np.argsort(np.array(cand_b))
    for k in order:  # ascending: the best ends on top of the stack
        st_b[n] = cand_b[k]
        st[n, 0], st[n, 1], st[n, 2], st[n, 3] = cand[k]
        n += 1
    scored = 0
    while n > 0:
        n -= 1
        b = st_b[n]
        if b <= best:
            continue
        h, ti, tj, y = st[n, 0], st[n, 1], st[n, 2], st[n, 3]
        if h == 0:
            if not free[ti, tj]:
                continue
            if excl_r2 > 0 and (ti - excl_i) ** 2 + (tj - excl_j) ** 2 < excl_r2:
                continue
            best, bi, bj, by = b, ti, tj, y
            continue
        half = 1 << (h - 1)
        cb = np.empty(4)
        ci = np.empty(4, dtype=np.int64)
        cj = np.empty(4, dtype=np.int64)
        for q in range(4):
            ci[q] = ti + (q // 2) * half
            cj[q] = tj + (q % 2) * half
            if ci[q] < nx and cj[q] < ny:
                cb[q] = _bound(pyr[h - 1], offsets_i[y], offsets_j[y], ci[q], cj[q], pad)
                scored += 1
            else:
                cb[q] = -1.0
        for q in np.argsort(cb):
            if cb[q] > best:
                st_b[n] = cb[q]
                st[n, 0], st[n, 1], st[n, 2], st[n, 3] = h - 1, ci[q], cj[q], y
                n += 1
    return best, bi, bj, by, scored


def branch_and_bound(score: np.ndarray, origin: np.ndarray, res: float, free: np.ndarray, query: np.ndarray,
                     yaws: np.ndarray, levels: int, exclude_radius_m: float):
    """(best pose, score, rival pose or None, rival score, bounds scored) of ``query`` (M, 2) over the score
    grid's cells (translations on cell corners + half a cell, as the exhaustive grid) and ``yaws``."""
    pad = 1 << levels
    padded = np.zeros((score.shape[0] + pad, score.shape[1] + pad))
    padded[pad:, pad:] = score
    pyr = np.ascontiguousarray(np.stack(max_pyramid(padded, levels)))
    c, s = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
    # point offsets in cells from the translation's cell (the translation sits at a cell centre)
    oi = np.floor((c * query[None, :, 0] - s * query[None, :, 1]) / res + 0.5).astype(np.int64)
    oj = np.floor((s * query[None, :, 0] + c * query[None, :, 1]) / res + 0.5).astype(np.int64)
    free = np.ascontiguousarray(free)

    def pose(ti, tj, y):
        return np.array([origin[0] + (ti + 0.5) * res, origin[1] + (tj + 0.5) * res, yaws[y]])

    best, bi, bj, by, n1 = _search(pyr, pad, oi, oj, free, levels, -1, -1, 0.0)
    if by < 0:
        return None, 0.0, None, 0.0, n1
    r2 = (exclude_radius_m / res) ** 2
    second, si, sj, sy, n2 = _search(pyr, pad, oi, oj, free, levels, bi, bj, r2)
    rival = pose(si, sj, sy) if sy >= 0 else None
    return pose(bi, bj, by), float(best), rival, float(max(second, 0.0)), n1 + n2
