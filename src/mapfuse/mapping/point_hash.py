"""A compiled voxel hash over a 3D point set: points grouped by cell, an open-addressing table from a cell
to its run of points, and the two searches odometry needs from it (KISS-ICP's idea): the nearest point
and the k nearest points among the 27 cells around a query, no tree to build.

Both searches are exact for neighbours within one cell size of the query (the 27 cells hold every point
that close); beyond it they return the nearest among the 27 cells. Cells whose box lies farther than
the best candidate so far are skipped, the query's own cell first, so a query on a surface reads a few
cells only.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mapfuse.core.errors import InputError
from mapfuse.geometry.compiled import neighbour_covariance_into
from mapfuse.registration.pool import MIN_POINTS_PER_THREAD_NORMALS, chunk_count, run_chunks

_OFF = 1 << 20  # cell indices within +-1e6 cells fit 21 bits per axis
_EMPTY = -1


@njit(cache=True, inline="always")
def _pack(ix, iy, iz):
    return ((ix + _OFF) << 42) | ((iy + _OFF) << 21) | (iz + _OFF)


@njit(cache=True, inline="always")
def _slot(ix, iy, iz, mask):
    # Teschner et al.'s spatial hash (KISS-ICP's too); int64 products wrap, the mask keeps it in range
    return ((ix * 73856093) ^ (iy * 19349663) ^ (iz * 83492791)) & mask


@njit(cache=True, inline="always")
def lookup(tkeys, mask, ix, iy, iz):
    """Table slot of cell (ix, iy, iz), -1 when the cell holds no point."""
    key = _pack(ix, iy, iz)
    s = _slot(ix, iy, iz, mask)
    while True:
        k = tkeys[s]
        if k == key:
            return s
        if k == _EMPTY:
            return -1
        s = (s + 1) & mask


@njit(cache=True, nogil=True)
def _build(points, cell):
    """A counting sort by table slot (no comparison sort): points grouped by cell, in input order inside
    a cell, each cell's run found through the table."""
    n = points.shape[0]
    size = 16
    while size < 2 * n:
        size *= 2
    mask = size - 1
    tkeys = np.full(size, _EMPTY, np.int64)
    tcount = np.zeros(size, np.int64)
    slot_of = np.empty(n, np.int64)
    for i in range(n):
        ix = np.int64(np.floor(points[i, 0] / cell))
        iy = np.int64(np.floor(points[i, 1] / cell))
        iz = np.int64(np.floor(points[i, 2] / cell))
        key = _pack(ix, iy, iz)
        s = _slot(ix, iy, iz, mask)
        while tkeys[s] != _EMPTY and tkeys[s] != key:
            s = (s + 1) & mask
        tkeys[s] = key
        tcount[s] += 1
        slot_of[i] = s
    tstart = np.zeros(size, np.int64)
    total = 0
    for s in range(size):
        tstart[s] = total
        total += tcount[s]
    fill = tstart.copy()
    order = np.empty(n, np.int64)
    sorted_pts = np.empty((n, 3))
    for i in range(n):
        r = fill[slot_of[i]]
        fill[slot_of[i]] = r + 1
        order[r] = i
        sorted_pts[r, 0], sorted_pts[r, 1], sorted_pts[r, 2] = points[i, 0], points[i, 1], points[i, 2]
    return sorted_pts, order, tkeys, tstart, tcount, mask


class PointHash:
    """``points`` (n, 3) hashed into cubic cells of ``cell``; ``sorted_points[r]`` is ``points[order[r]]``."""

    def __init__(self, points: np.ndarray, cell: float, num_threads: int = 1):
        self.num_threads = int(num_threads)
        self.cell = float(cell)
        pts = np.ascontiguousarray(points, dtype=np.float64)
        if len(pts) and float(np.abs(pts).max()) / self.cell >= _OFF - 1:  # the packed keys would collide
            raise InputError(f"points up to {float(np.abs(pts).max()):.4g} from the origin do not fit a voxel hash "
                             f"of {self.cell:g} cells (centre them first)")
        self.sorted_points, self.order, self.tkeys, self.tstart, self.tcount, self.mask = _build(pts, self.cell)

    def __len__(self) -> int:
        return len(self.order)

    @property
    def arrays(self):
        """What the compiled searches take: (sorted points, table keys, starts, counts, mask, cell)."""
        return self.sorted_points, self.tkeys, self.tstart, self.tcount, self.mask, self.cell

    def nearest(self, query: np.ndarray, max_distance: float) -> tuple[np.ndarray, np.ndarray]:
        """(index into ``points``, squared distance) of each query's nearest point; -1 / inf beyond reach."""
        q = np.ascontiguousarray(query, dtype=np.float64)
        idx, d2 = np.empty(len(q), np.int64), np.empty(len(q))
        run_chunks(chunk_count(self.num_threads, len(q)), _nearest_chunk, q, float(max_distance) ** 2, *self.arrays,
                   idx, d2)
        return np.where(idx >= 0, self.order[np.maximum(idx, 0)], -1), d2

    def normals(self, which: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Unit normals (smallest-eigenvalue axis of the k-NN covariance, the point itself included) of
        ``points[which]``, from their k nearest points of this set, and the squared distance of each one's
        k-th neighbour (inf when its 27 cells hold fewer than k points)."""
        rank = np.empty(len(self.order), np.int64)
        rank[self.order] = np.arange(len(self.order))
        ranks = rank[np.asarray(which, np.int64)]
        n = len(self.order)
        out_sorted, kth_sorted = np.zeros((n, 3)), np.full(n, np.inf)
        wanted = np.zeros(n, np.bool_)
        wanted[ranks] = True
        # by cell: the 27 cells' points gathered once for all the wanted points of a cell
        slots = np.flatnonzero(self.tcount > 0)
        chunks = chunk_count(self.num_threads, len(ranks), MIN_POINTS_PER_THREAD_NORMALS)
        run_chunks(chunks, _normals_by_cell, slots, wanted, int(k), *self.arrays, out_sorted, kth_sorted)
        return out_sorted[ranks], kth_sorted[ranks]

    def near_cells_of(self, query: np.ndarray) -> np.ndarray:
        """Indices into ``points`` of the points in the 27 cells around any query point (ascending)."""
        q = np.ascontiguousarray(query, dtype=np.float64)
        return np.sort(self.order[_ranks_near(q, *self.arrays)])

    def any_within(self, query: np.ndarray, d2: np.ndarray) -> np.ndarray:
        """Whether a point of this set lies within squared distance ``d2[i]`` (inclusive) of query i, among
        its 27 cells."""
        q = np.ascontiguousarray(query, dtype=np.float64)
        out = np.zeros(len(q), np.bool_)
        run_chunks(chunk_count(self.num_threads, len(q)), _any_within_chunk, q, np.asarray(d2, np.float64),
                   *self.arrays, out)
        return out


@njit(cache=True, inline="always")
def nearest_one(q0, q1, q2, best_d2, pts, tkeys, tstart, tcount, mask, cell):
    """(sorted index, squared distance) of the nearest point to q among the 27 cells, if nearer than
    ``best_d2`` (else -1, best_d2)."""
    ix, iy, iz = np.int64(np.floor(q0 / cell)), np.int64(np.floor(q1 / cell)), np.int64(np.floor(q2 / cell))
    lo0, lo1, lo2 = q0 - ix * cell, q1 - iy * cell, q2 - iz * cell  # distances to the cell's lower faces
    hi0, hi1, hi2 = cell - lo0, cell - lo1, cell - lo2
    best = -1
    # the own cell first, then the neighbours; a slab of cells farther than the best so far is skipped
    # whole (per axis: the face distance), so a near match reads one cell
    for ax in range(3):
        dx = 0 if ax == 0 else (-1 if ax == 1 else 1)
        bx = 0.0 if ax == 0 else (lo0 * lo0 if ax == 1 else hi0 * hi0)
        if bx >= best_d2:
            continue
        for ay in range(3):
            dy = 0 if ay == 0 else (-1 if ay == 1 else 1)
            bxy = bx + (0.0 if ay == 0 else (lo1 * lo1 if ay == 1 else hi1 * hi1))
            if bxy >= best_d2:
                continue
            for az in range(3):
                dz = 0 if az == 0 else (-1 if az == 1 else 1)
                box = bxy + (0.0 if az == 0 else (lo2 * lo2 if az == 1 else hi2 * hi2))
                if box >= best_d2:
                    continue
                s = lookup(tkeys, mask, ix + dx, iy + dy, iz + dz)
                if s < 0:
                    continue
                for r in range(tstart[s], tstart[s] + tcount[s]):
                    e0, e1, e2 = pts[r, 0] - q0, pts[r, 1] - q1, pts[r, 2] - q2
                    d2 = e0 * e0 + e1 * e1 + e2 * e2
                    if d2 < best_d2:
                        best_d2, best = d2, r
    return best, best_d2


@njit(cache=True, nogil=True)
def _nearest_chunk(c, chunks, q, max_d2, pts, tkeys, tstart, tcount, mask, cell, idx, d2):
    n = q.shape[0]
    for i in range(c * n // chunks, (c + 1) * n // chunks):
        j, d = nearest_one(q[i, 0], q[i, 1], q[i, 2], max_d2, pts, tkeys, tstart, tcount, mask, cell)
        idx[i] = j
        d2[i] = d if j >= 0 else np.inf


@njit(cache=True, inline="always")
def smallest_axis(C, out, i):
    """out[i] = unit eigenvector of the smallest eigenvalue of symmetric 3x3 C (closed-form eigenvalue,
    then the largest cross product of two rows of C - l0 I); a repeated smallest eigenvalue (a line or an
    isotropic blob: no unique normal) falls back to LAPACK's choice."""
    a00, a11, a22, a01, a02, a12 = C[0, 0], C[1, 1], C[2, 2], C[0, 1], C[0, 2], C[1, 2]
    q = (a00 + a11 + a22) / 3.0
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    p2 = (a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2.0 * p1
    p = np.sqrt(max(p2 / 6.0, 0.0))
    if p > 1e-300:
        b00, b11, b22, b01, b02, b12 = (a00 - q) / p, (a11 - q) / p, (a22 - q) / p, a01 / p, a02 / p, a12 / p
        det = b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02)
        phi = np.arccos(min(max(0.5 * det, -1.0), 1.0)) / 3.0
        l0 = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
        m00, m11, m22 = a00 - l0, a11 - l0, a22 - l0
        c = np.empty((3, 3))
        c[0, 0], c[0, 1], c[0, 2] = a01 * a12 - a02 * m11, a02 * a01 - m00 * a12, m00 * m11 - a01 * a01
        c[1, 0], c[1, 1], c[1, 2] = a01 * m22 - a02 * a12, a02 * a02 - m00 * m22, m00 * a12 - a01 * a02
        c[2, 0], c[2, 1], c[2, 2] = m11 * m22 - a12 * a12, a12 * a02 - a01 * m22, a01 * a12 - m11 * a02
        best, nb = 0, -1.0
        for r in range(3):
            v = c[r, 0] ** 2 + c[r, 1] ** 2 + c[r, 2] ** 2
            if v > nb:
                best, nb = r, v
        if nb > 1e-12 * p2 * p2:
            s = 1.0 / np.sqrt(nb)
            out[i, 0], out[i, 1], out[i, 2] = c[best, 0] * s, c[best, 1] * s, c[best, 2] * s
            return
    w, v = np.linalg.eigh(np.ascontiguousarray(C))
    out[i, 0], out[i, 1], out[i, 2] = v[0, 0], v[1, 0], v[2, 0]


@njit(cache=True, nogil=True)
def _any_within_chunk(c, chunks, q, lim, pts, tkeys, tstart, tcount, mask, cell, out):
    n = q.shape[0]
    for i in range(c * n // chunks, (c + 1) * n // chunks):
        # strictly nearer than lim + a hair: a point at exactly the k-th distance counts
        j, _ = nearest_one(q[i, 0], q[i, 1], q[i, 2], lim[i] * (1.0 + 1e-12) + 1e-300, pts, tkeys, tstart,
                           tcount, mask, cell)
        out[i] = j >= 0


@njit(cache=True, nogil=True)
def _ranks_near(q, pts, tkeys, tstart, tcount, mask, cell):
    marked = np.zeros(tkeys.shape[0], np.bool_)
    total = 0
    for i in range(q.shape[0]):
        ix, iy, iz = np.int64(np.floor(q[i, 0] / cell)), np.int64(np.floor(q[i, 1] / cell)), \
            np.int64(np.floor(q[i, 2] / cell))
        for dx in range(-1, 2):
            for dy in range(-1, 2):
                for dz in range(-1, 2):
                    s = lookup(tkeys, mask, ix + dx, iy + dy, iz + dz)
                    if s >= 0 and not marked[s]:
                        marked[s] = True
                        total += tcount[s]
    out = np.empty(total, np.int64)
    a = 0
    for s in range(tkeys.shape[0]):
        if marked[s]:
            for r in range(tstart[s], tstart[s] + tcount[s]):
                out[a] = r
                a += 1
    return out


@njit(cache=True, nogil=True)
def _normals_by_cell(c, chunks, slots, wanted, k, pts, tkeys, tstart, tcount, mask, cell, out, kth):
    """Normal and k-th squared distance (into ``out`` / ``kth``, by sorted index) of the wanted points of
    the cells ``slots[chunk]``, from their k nearest in the 27 cells around their cell (the point itself
    included; ascending distance, ties to the earlier cell): each cell's 27 neighbours are read once into
    a buffer that all its points search, skipping the neighbours farther than their k-th so far."""
    m = slots.shape[0]
    buf = np.empty((256, 3))
    bidx = np.empty(256, np.int64)
    nb = np.empty(k, np.int64)
    nd = np.empty(k)
    cov = np.empty((1, 3, 3))
    seg_lo = np.empty(27, np.int64)
    seg_hi = np.empty(27, np.int64)
    seg_d = np.empty((27, 3), np.int64)
    for a in range(c * m // chunks, (c + 1) * m // chunks):
        s0 = slots[a]
        lo, hi = tstart[s0], tstart[s0] + tcount[s0]
        need = False
        for r in range(lo, hi):
            if wanted[r]:
                need = True
                break
        if not need:
            continue
        ix = np.int64(np.floor(pts[lo, 0] / cell))
        iy = np.int64(np.floor(pts[lo, 1] / cell))
        iz = np.int64(np.floor(pts[lo, 2] / cell))
        nbuf = 0
        nseg = 0
        for n in range(27):  # the own cell first: its points fill the k nearest, the rest may be skipped
            dx, dy, dz = (n % 3 + 1) % 3 - 1, ((n // 3) % 3 + 1) % 3 - 1, ((n // 9) + 1) % 3 - 1
            s = lookup(tkeys, mask, ix + dx, iy + dy, iz + dz)
            if s < 0:
                continue
            seg_d[nseg, 0], seg_d[nseg, 1], seg_d[nseg, 2] = dx, dy, dz
            seg_lo[nseg] = nbuf
            for r in range(tstart[s], tstart[s] + tcount[s]):
                if nbuf == buf.shape[0]:
                    grown = np.empty((2 * nbuf, 3))
                    grown[:nbuf] = buf
                    gi = np.empty(2 * nbuf, np.int64)
                    gi[:nbuf] = bidx
                    buf, bidx = grown, gi
                buf[nbuf, 0], buf[nbuf, 1], buf[nbuf, 2] = pts[r, 0], pts[r, 1], pts[r, 2]
                bidx[nbuf] = r
                nbuf += 1
            seg_hi[nseg] = nbuf
            nseg += 1
        for r0 in range(lo, hi):
            if not wanted[r0]:
                continue
            q0, q1, q2 = pts[r0, 0], pts[r0, 1], pts[r0, 2]
            f0, f1, f2 = q0 - ix * cell, q1 - iy * cell, q2 - iz * cell  # to the cell's lower faces
            g0, g1, g2 = cell - f0, cell - f1, cell - f2
            cnt = 0
            for sg in range(nseg):
                if cnt == k:  # a cell farther than the k-th so far holds none of the k nearest
                    box = 0.0
                    if seg_d[sg, 0] < 0:
                        box += f0 * f0
                    elif seg_d[sg, 0] > 0:
                        box += g0 * g0
                    if seg_d[sg, 1] < 0:
                        box += f1 * f1
                    elif seg_d[sg, 1] > 0:
                        box += g1 * g1
                    if seg_d[sg, 2] < 0:
                        box += f2 * f2
                    elif seg_d[sg, 2] > 0:
                        box += g2 * g2
                    if box >= nd[k - 1]:
                        continue
                for b in range(seg_lo[sg], seg_hi[sg]):
                    e0, e1, e2 = buf[b, 0] - q0, buf[b, 1] - q1, buf[b, 2] - q2
                    d2 = e0 * e0 + e1 * e1 + e2 * e2
                    if cnt == k and d2 >= nd[k - 1]:
                        continue
                    u = cnt if cnt < k else k - 1
                    while u > 0 and nd[u - 1] > d2:
                        if u < k:
                            nd[u], nb[u] = nd[u - 1], nb[u - 1]
                        u -= 1
                    nd[u], nb[u] = d2, bidx[b]
                    if cnt < k:
                        cnt += 1
            if cnt == k:
                kth[r0] = nd[k - 1]
            if cnt < 3:  # no surface to speak of: an isotropic point (its FGICP covariance stays the identity)
                continue
            neighbour_covariance_into(pts, q0, q1, q2, nb, cnt, cnt, cov, 0)
            smallest_axis(cov[0], out, r0)
