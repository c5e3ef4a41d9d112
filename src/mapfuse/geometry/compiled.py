"""Compiled per-point neighbourhood statistics (numba; one pass per cloud, so serial)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, inline="always")
def neighbour_covariance_into(points, x0, x1, x2, nb, cnt, k, out, i):
    """out[i] = 3x3 covariance of ``points[nb[:cnt]]`` about their mean, computed relative to (x0, x1, x2)
    (precise for large offsets) and divided by k. The one accumulation behind every k-NN covariance."""
    m0 = m1 = m2 = 0.0
    for a in range(cnt):
        j = nb[a]
        m0 += points[j, 0] - x0
        m1 += points[j, 1] - x1
        m2 += points[j, 2] - x2
    m0 /= k
    m1 /= k
    m2 /= k
    s00 = s01 = s02 = s11 = s12 = s22 = 0.0
    for a in range(cnt):
        j = nb[a]
        d0 = points[j, 0] - x0 - m0
        d1 = points[j, 1] - x1 - m1
        d2 = points[j, 2] - x2 - m2
        s00 += d0 * d0
        s01 += d0 * d1
        s02 += d0 * d2
        s11 += d1 * d1
        s12 += d1 * d2
        s22 += d2 * d2
    out[i, 0, 0] = s00 / k
    out[i, 0, 1] = out[i, 1, 0] = s01 / k
    out[i, 0, 2] = out[i, 2, 0] = s02 / k
    out[i, 1, 1] = s11 / k
    out[i, 1, 2] = out[i, 2, 1] = s12 / k
    out[i, 2, 2] = s22 / k


@njit(cache=True, nogil=True)
def covariance_kernel(points, nbrs):
    """Per-point 3x3 covariance of its neighbours (n, k) indices, about their own mean, relative to the
    point (precise for large offsets), divided by k as the numpy version did."""
    n, k = nbrs.shape
    out = np.empty((n, 3, 3))
    for i in range(n):
        neighbour_covariance_into(points, points[i, 0], points[i, 1], points[i, 2], nbrs[i], k, k, out, i)
    return out


@njit(cache=True, nogil=True)
def point_mean(points):
    """Mean of (n, 3) points, summed row by row in numpy's own order (bitwise its ``mean(axis=0)``); numpy's
    axis-0 reduction of a 3-wide array took 2.2 ms on a 70k-point scan, this 0.06 ms."""
    s0 = s1 = s2 = 0.0
    for i in range(points.shape[0]):
        s0 += points[i, 0]
        s1 += points[i, 1]
        s2 += points[i, 2]
    n = points.shape[0]
    out = np.empty(3)
    out[0] = s0 / n
    out[1] = s1 / n
    out[2] = s2 / n
    return out


@njit(cache=True, nogil=True)
def point_bounds(points):
    """(min, max) corners of (n, 3) points in one pass (numpy's axis-0 min / max are as slow as its mean)."""
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for i in range(points.shape[0]):
        for d in range(3):
            v = points[i, d]
            if v < lo[d]:
                lo[d] = v
            if v > hi[d]:
                hi[d] = v
    return lo, hi


@njit(cache=True, inline="always")
def inv3_symmetric(C, out):
    """``out`` = C^-1 for a symmetric 3 x 3 C (closed form from the upper triangle)."""
    a, b, c = C[0, 0], C[0, 1], C[0, 2]
    d, e, f = C[1, 1], C[1, 2], C[2, 2]
    A = d * f - e * e
    B = c * e - b * f
    Cc = b * e - c * d
    det = a * A + b * B + c * Cc
    out[0, 0] = A / det
    out[0, 1] = out[1, 0] = B / det
    out[0, 2] = out[2, 0] = Cc / det
    out[1, 1] = (a * f - c * c) / det
    out[1, 2] = out[2, 1] = (b * c - a * e) / det
    out[2, 2] = (a * d - b * b) / det
