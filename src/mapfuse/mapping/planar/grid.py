"""A 2D point grid for exact nearest / k-nearest searches in compiled code, and the planar ICP's inner loop.

The points are bucketed into square cells (counting sort, O(points + cells)), so building it at every
keyframe costs less than one KD-tree query pass; a search visits rings of cells around the query and
stops as soon as no farther ring can hold a closer point, so it is exact within its radius.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True)
def _bucket(points, ox, oy, inv_cell, nx, ny):
    n = points.shape[0]
    cell_of = np.empty(n, np.int64)
    start = np.zeros(nx * ny + 1, np.int64)
    for i in range(n):
        cx = int((points[i, 0] - ox) * inv_cell)
        cy = int((points[i, 1] - oy) * inv_cell)
        c = cx * ny + cy
        cell_of[i] = c
        start[c + 1] += 1
    for c in range(nx * ny):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        c = cell_of[i]
        order[fill[c]] = i
        fill[c] += 1
    return start, order


@numba.njit(cache=True, inline="always")
def _nearest(x, y, pts, usable, start, order, ox, oy, cell, nx, ny, r2):
    """Index of the nearest usable point within sqrt(r2) of (x, y), else -1; and its squared distance."""
    cx = int(math.floor((x - ox) / cell))
    cy = int(math.floor((y - oy) / cell))
    rings = int(math.ceil(math.sqrt(r2) / cell))
    best, bd = -1, r2
    for ring in range(rings + 1):
        for ix in range(cx - ring, cx + ring + 1):
            if ix < 0 or ix >= nx:
                continue
            edge_x = ix == cx - ring or ix == cx + ring
            step = 1 if edge_x else 2 * ring
            iy = cy - ring
            while iy <= cy + ring:
                if 0 <= iy < ny:
                    c = ix * ny + iy
                    for k in range(start[c], start[c + 1]):
                        j = order[k]
                        if not usable[j]:
                            continue
                        dx = pts[j, 0] - x
                        dy = pts[j, 1] - y
                        d = dx * dx + dy * dy
                        if d <= bd:
                            bd, best = d, j
                iy += step if step > 0 else 1
        # every point of ring + 1 is at least ring * cell away
        if best >= 0 and bd <= (ring * cell) ** 2:
            break
    return best, bd


@numba.njit(cache=True)
def _knn(queries, k, r2, pts, start, order, ox, oy, cell, nx, ny):
    m = queries.shape[0]
    idx = np.full((m, k), -1, np.int64)
    dist = np.full((m, k), np.inf)
    rings = int(math.ceil(math.sqrt(r2) / cell))
    for q in range(m):
        x, y = queries[q, 0], queries[q, 1]
        cx = int(math.floor((x - ox) / cell))
        cy = int(math.floor((y - oy) / cell))
        for ring in range(rings + 1):
            for ix in range(cx - ring, cx + ring + 1):
                if ix < 0 or ix >= nx:
                    continue
                edge_x = ix == cx - ring or ix == cx + ring
                for iy in range(cy - ring, cy + ring + 1):
                    if iy < 0 or iy >= ny or not (edge_x or iy == cy - ring or iy == cy + ring):
                        continue
                    c = ix * ny + iy
                    for t in range(start[c], start[c + 1]):
                        j = order[t]
                        dx = pts[j, 0] - x
                        dy = pts[j, 1] - y
                        d = dx * dx + dy * dy
                        if d > r2 or d >= dist[q, k - 1]:
                            continue
                        p = k - 1
                        while p > 0 and dist[q, p - 1] > d:  # insertion into the sorted k best
                            dist[q, p] = dist[q, p - 1]
                            idx[q, p] = idx[q, p - 1]
                            p -= 1
                        dist[q, p] = d
                        idx[q, p] = j
            if dist[q, k - 1] <= (ring * cell) ** 2:
                break
    return idx, np.sqrt(dist)


class PointGrid2D:
    """Exact radius-bounded nearest and k-nearest searches over fixed 2D points.

    ``usable`` marks the points the ICP may match (those with a line normal); the k-nearest search
    sees all points.
    """

    def __init__(self, points: np.ndarray, cell_size: float, usable: np.ndarray | None = None):
        self.data = np.ascontiguousarray(points, dtype=np.float64)
        self.cell = float(cell_size)
        n = len(self.data)
        self.usable = np.ones(n, np.bool_) if usable is None else np.ascontiguousarray(usable, np.bool_)
        if n:
            lo = self.data.min(axis=0) - self.cell
            hi = self.data.max(axis=0) + self.cell
        else:
            lo, hi = np.zeros(2), np.full(2, self.cell)
        self.ox, self.oy = float(lo[0]), float(lo[1])
        self.nx = int((hi[0] - lo[0]) / self.cell) + 1
        self.ny = int((hi[1] - lo[1]) / self.cell) + 1
        self.start, self.order = _bucket(self.data, self.ox, self.oy, 1.0 / self.cell, self.nx, self.ny)

    def __len__(self) -> int:
        return len(self.data)

    def knn(self, queries: np.ndarray, k: int, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """(M, k) indices (-1 where fewer than k lie within ``radius``) and distances (inf there)."""
        q = np.ascontiguousarray(queries, dtype=np.float64)
        return _knn(q, int(k), float(radius) ** 2, self.data, self.start, self.order, self.ox, self.oy,
                    self.cell, self.nx, self.ny)

    def nearest(self, queries: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """Nearest usable point of each query within ``radius``: index (-1 when none) and distance."""
        q = np.ascontiguousarray(queries, dtype=np.float64)
        return _nearest_all(q, float(radius) ** 2, self.data, self.usable, self.start, self.order, self.ox,
                            self.oy, self.cell, self.nx, self.ny)


@numba.njit(cache=True)
def _nearest_all(q, r2, pts, usable, start, order, ox, oy, cell, nx, ny):
    m = q.shape[0]
    idx = np.empty(m, np.int64)
    dist = np.empty(m)
    for i in range(m):
        j, d = _nearest(q[i, 0], q[i, 1], pts, usable, start, order, ox, oy, cell, nx, ny, r2)
        idx[i] = j
        dist[i] = math.sqrt(d) if j >= 0 else np.inf
    return idx, dist


@numba.njit(cache=True)
def icp_gauss_newton(src, initial, max_distance, max_iterations, convergence_step, min_correspondences,
                     lam, s2, pts, nrm, usable, start, order, ox, oy, cell, nx, ny):
    """Point-to-line Gauss-Newton with Geman-McClure weights against the grid's usable points.

    Returns (pose, H, stats, iterations, failed); stats = (correspondences, sum w r^2, sum w,
    inliers |r| < kernel, sum of their r^2).
    """
    kernel = max_distance / 3.0
    k2 = kernel * kernel
    r2max = max_distance * max_distance
    pose = initial.copy()
    H = np.eye(3)
    stats = np.zeros(5)
    it = 0
    n = src.shape[0]
    for it in range(1, max_iterations + 1):
        c, s = math.cos(pose[2]), math.sin(pose[2])
        H = np.zeros((3, 3))
        g = np.zeros(3)
        stats[:] = 0.0
        for i in range(n):
            rx = c * src[i, 0] - s * src[i, 1]
            ry = s * src[i, 0] + c * src[i, 1]
            qx, qy = rx + pose[0], ry + pose[1]
            j, d = _nearest(qx, qy, pts, usable, start, order, ox, oy, cell, nx, ny, r2max)
            if j < 0:
                continue
            n0, n1 = nrm[j, 0], nrm[j, 1]
            r = n0 * (qx - pts[j, 0]) + n1 * (qy - pts[j, 1])
            J0, J1, J2 = n0, n1, -n0 * ry + n1 * rx
            w = k2 / ((k2 + r * r) ** 2)
            H[0, 0] += w * J0 * J0
            H[0, 1] += w * J0 * J1
            H[0, 2] += w * J0 * J2
            H[1, 1] += w * J1 * J1
            H[1, 2] += w * J1 * J2
            H[2, 2] += w * J2 * J2
            g[0] += w * J0 * r
            g[1] += w * J1 * r
            g[2] += w * J2 * r
            stats[0] += 1.0
            stats[1] += w * r * r
            stats[2] += w
            if abs(r) < kernel:
                stats[3] += 1.0
                stats[4] += r * r
        H[1, 0], H[2, 0], H[2, 1] = H[0, 1], H[0, 2], H[1, 2]
        if stats[0] < min_correspondences:
            return initial.copy(), H, stats, it, True
        e0 = pose - initial
        e0[2] = (e0[2] + math.pi) % (2 * math.pi) - math.pi
        A = H / s2 + lam + 1e-9 * np.eye(3)
        b = g / s2 + lam @ e0
        dx = -np.linalg.solve(A, b)
        pose[0] += dx[0]
        pose[1] += dx[1]
        pose[2] = (pose[2] + dx[2] + math.pi) % (2 * math.pi) - math.pi
        if math.sqrt(dx[0] ** 2 + dx[1] ** 2 + dx[2] ** 2) < convergence_step:
            break
    return pose, H, stats, it, False


@numba.njit(cache=True)
def field_scores(score_grid, ox, oy, res, source, hyps):
    """Mean of ``score_grid`` (a per-cell match score, e.g. exp(-d^2 / 2 sigma^2) of the distance field;
    cells of ``res`` from (ox, oy)) over ``source`` under each (x, y, yaw) hypothesis; outside scores 0."""
    nh, ns = hyps.shape[0], source.shape[0]
    nx, ny = score_grid.shape
    out = np.zeros(nh)
    for h in range(nh):
        c, s = math.cos(hyps[h, 2]), math.sin(hyps[h, 2])
        acc = 0.0
        for k in range(ns):
            x = c * source[k, 0] - s * source[k, 1] + hyps[h, 0]
            y = s * source[k, 0] + c * source[k, 1] + hyps[h, 1]
            i = int(math.floor((x - ox) / res))
            j = int(math.floor((y - oy) / res))
            if 0 <= i < nx and 0 <= j < ny:
                acc += score_grid[i, j]
        out[h] = acc / ns
    return out
