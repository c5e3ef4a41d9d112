"""Voxel-grid centroids compiled (numba, ``nogil``), for the clouds registration prepares.

The same voxels and centroids as ``geometry.voxel.voxel_downsample`` (floor of the coordinate centred by
the grid's anchor over the voxel: the mean, or a world lattice point; mean of the points in each), in the order the voxels are first met instead of
small_gicp's sorted order. Why not small_gicp's: it holds the GIL, so the source and the target
could not be prepared at the same time on two threads; one pass over a hash table is also faster.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mapfuse.core.errors import InputError
from mapfuse.geometry.compiled import point_mean
from mapfuse.geometry.voxel import grid_offset

MAX_VOXEL_COORD = 1 << 20  # the 21-bit range of small_gicp's voxel coordinates, kept for the same limit


@njit(cache=True, nogil=True)
def voxel_centroids(points, inv_voxel, offset):
    """Mean of the points in each occupied voxel (open-addressing hash on the integer voxel coordinate)
    of ``points - offset``, returned in the frame of ``points``; the centring happens on the fly (no
    centred copy of a large raw cloud)."""
    o0, o1, o2 = offset[0], offset[1], offset[2]
    n = points.shape[0]
    cap = 16
    while cap < 2 * n:
        cap <<= 1
    mask = cap - 1
    keys = np.full(cap, -1, np.int64)
    slot_id = np.empty(cap, np.int64)
    sums = np.zeros((n, 3))
    counts = np.zeros(n, np.int64)
    m = 0
    for i in range(n):
        c0, c1, c2 = points[i, 0] - o0, points[i, 1] - o1, points[i, 2] - o2
        ix = np.int64(np.floor(c0 * inv_voxel)) + MAX_VOXEL_COORD
        iy = np.int64(np.floor(c1 * inv_voxel)) + MAX_VOXEL_COORD
        iz = np.int64(np.floor(c2 * inv_voxel)) + MAX_VOXEL_COORD
        key = (ix << 42) | (iy << 21) | iz
        h = ((ix * 73856093) ^ (iy * 19349663) ^ (iz * 83492791)) & mask
        while keys[h] != -1 and keys[h] != key:
            h = (h + 1) & mask
        if keys[h] == -1:
            keys[h] = key
            slot_id[h] = m
            m += 1
        v = slot_id[h]
        sums[v, 0] += c0
        sums[v, 1] += c1
        sums[v, 2] += c2
        counts[v] += 1
    out = np.empty((m, 3))
    for v in range(m):
        out[v, 0] = sums[v, 0] / counts[v] + o0
        out[v, 1] = sums[v, 1] / counts[v] + o1
        out[v, 2] = sums[v, 2] / counts[v] + o2
    return out


@njit(cache=True, nogil=True)
def centred_span(points, offset):
    """max |points - offset| over every coordinate (one pass, no centred copy)."""
    span = 0.0
    for i in range(points.shape[0]):
        for d in range(3):
            span = max(span, abs(points[i, d] - offset[d]))
    return span


def voxel_downsample(points: np.ndarray, voxel: float, anchor: str = "mean") -> np.ndarray:
    """Voxel-grid centroids of ``points`` (computed on coordinates centred by the grid's anchor, the mean
    or a world lattice point near it, ``geometry.voxel.grid_offset``; returned in their frame)."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    if voxel <= 0:
        return points
    offset = grid_offset(point_mean(points), voxel, anchor)
    span = centred_span(points, offset)
    if span / voxel >= MAX_VOXEL_COORD - 1:
        raise InputError(f"voxel size {voxel} too small for a cloud spanning {span:.1f} units")
    return voxel_centroids(points, 1.0 / voxel, offset)
