"""Pose hypotheses from pairs of oriented correspondences, for clouds with sensor-oriented normals.

Why next to the consistency cliques: where two scans share only a sliver (a top view against a side
scan), the true feature matches are ~1 % of all matches and the largest consistent sets belong to
wrong poses that lay one surface over another. Free space (visibility.py) tells those apart, but only
if the true pose is among the candidates. Two correspondences with oriented normals fix a whole
rotation and translation (the frame of the connecting line and the first normal; the scale is the
hypothesis band's, since one pair's length ratio is too noisy), so a candidate needs two true
matches, not a majority. Partners are drawn among the spatial
neighbours of the first match, and a hypothesis is first scored on that neighbourhood only: true
matches cluster inside the overlap, so locally they are ten times denser than over the whole cloud.
"""

from __future__ import annotations

import numba
import numpy as np
from scipy.spatial import cKDTree


def _angles(p, n, i, j):
    d = p[j] - p[i]
    length = np.linalg.norm(d, axis=1)
    dn = d / np.maximum(length, 1e-300)[:, None]

    def angle(a, b):
        return np.arccos(np.clip(np.einsum("ij,ij->i", a, b), -1.0, 1.0))

    return length, dn, angle(n[i], dn), angle(n[j], dn), angle(n[i], n[j])


def _frames(dn, n_first):
    """Rotations with columns (line direction, first normal made orthogonal to it, their cross)."""
    e2 = n_first - np.einsum("ij,ij->i", n_first, dn)[:, None] * dn
    e2 /= np.maximum(np.linalg.norm(e2, axis=1), 1e-12)[:, None]
    return np.stack([dn, e2, np.cross(dn, e2)], axis=2)


def _inliers(sR, t, src, tgt, eps, chunk):
    """(H,) inlier counts of H similarities (sR, t) over matched rows src <-> tgt, either per hypothesis
    (H, M, 3) or shared by all (M, 3); ``chunk`` hypotheses at a time bound the memory."""
    out = np.empty(len(sR), np.int64)
    for a in range(0, len(sR), chunk):
        b = slice(a, a + chunk)
        s_b, t_b = (src[b], tgt[b]) if src.ndim == 3 else (src, tgt)
        moved = s_b @ np.transpose(sR[b], (0, 2, 1)) + t[b, None, :]
        out[b] = (np.sum((moved - t_b) ** 2, axis=2) <= eps * eps).sum(axis=1)
    return out


@numba.njit(cache=True, nogil=True)
def _inliers_shared(sR: np.ndarray, t: np.ndarray, src: np.ndarray, tgt: np.ndarray, eps: float) -> np.ndarray:
    """(H,) inlier counts of H similarities over the same matched rows: one compiled pass instead of
    (chunk, M, 3) temporaries (the rescoring of 300 poses over ~6,000 matches took ~50 ms in numpy)."""
    out = np.zeros(len(sR), np.int64)
    e2 = eps * eps
    for h in range(len(sR)):
        A, b = sR[h], t[h]
        count = 0
        for m in range(len(src)):
            x, y, z = src[m, 0], src[m, 1], src[m, 2]
            dx = A[0, 0] * x + A[0, 1] * y + A[0, 2] * z + b[0] - tgt[m, 0]
            dy = A[1, 0] * x + A[1, 1] * y + A[1, 2] * z + b[1] - tgt[m, 1]
            dz = A[2, 0] * x + A[2, 1] * y + A[2, 2] * z + b[2] - tgt[m, 2]
            if dx * dx + dy * dy + dz * dz <= e2:
                count += 1
        out[h] = count
    return out


def _distinct(sR: np.ndarray, t: np.ndarray, order: np.ndarray, keep: int, rot_deg: float, trans: float) -> list[int]:
    """Up to ``keep`` indices from ``order`` whose poses differ from every earlier kept one."""
    R = sR / np.cbrt(np.linalg.det(sR))[:, None, None]
    cos_lim = np.cos(np.radians(rot_deg))
    kept: list[int] = []
    for k in order:
        if kept:
            cos = (np.einsum("ab,kab->k", R[k], R[kept]) - 1.0) / 2.0
            if np.any((cos > cos_lim) & (np.linalg.norm(t[kept] - t[k], axis=1) < trans)):
                continue
        kept.append(int(k))
        if len(kept) == keep:
            break
    return kept


def pair_hypotheses(src: np.ndarray, src_normals: np.ndarray, tgt: np.ndarray, tgt_normals: np.ndarray,
                    eps: float, scale_lo: float, scale_hi: float, min_length: float, rng: np.random.Generator,
                    with_scale: bool = True, samples: int = 40_000, neighbours: int = 48,
                    angle_tol_deg: float = 20.0, rescore: int = 300, keep: int = 10, workers: int = 1) -> np.ndarray:
    """Distinct candidate similarities T_tgt_src, (<= keep, 4, 4), best supported first.

    ``src[k] <-> tgt[k]`` are putative correspondences (mostly wrong), normals oriented toward each
    cloud's sensor; ``eps`` and ``min_length`` in target units; ``workers``: threads of the neighbour query."""
    n = len(src)
    if n < 3:
        return np.zeros((0, 4, 4))
    k = min(neighbours, n - 1)
    _, nb = cKDTree(src).query(src, k=k + 1, workers=workers)
    i = rng.integers(0, n, samples)
    j = nb[i, rng.integers(1, k + 1, samples)]
    ls, ds, a1s, a2s, a3s = _angles(src, src_normals, i, j)
    lt, dt, a1t, a2t, a3t = _angles(tgt, tgt_normals, i, j)
    # lengths agree within the inlier threshold at the band's own scale (one pair's ratio is too noisy
    # to propose a scale of its own; the refinement adjusts it)
    s = np.sqrt(scale_lo * scale_hi) if with_scale else 1.0
    tol = np.radians(angle_tol_deg)
    # the pair's own geometry (a point pair feature) must agree before it may propose a pose; a first
    # normal along the line leaves the frame undefined, and two matches of one source point have no line
    framed = (np.abs(np.sin(a1s)) > 0.2) & (np.abs(np.sin(a1t)) > 0.2)
    ok = ((lt >= min_length) & (ls > 1e-9 * lt) & (np.abs(lt - s * ls) <= 2 * eps) & framed
          & (np.abs(a1s - a1t) < tol) & (np.abs(a2s - a2t) < tol) & (np.abs(a3s - a3t) < tol))
    if not ok.any():
        return np.zeros((0, 4, 4))
    i, j, ds, dt = i[ok], j[ok], ds[ok], dt[ok]
    sR = s * (_frames(dt, tgt_normals[i]) @ np.transpose(_frames(ds, src_normals[i]), (0, 2, 1)))
    t = (tgt[i] + tgt[j]) / 2.0 - np.einsum("kab,kb->ka", sR, (src[i] + src[j]) / 2.0)
    # local support first (cheap, and where the true matches are dense), then all matches for the best
    local = _inliers(sR, t, src[nb[i]], tgt[nb[i]], eps, chunk=2048)
    top = np.argsort(-local, kind="stable")[:rescore]
    full = _inliers_shared(np.ascontiguousarray(sR[top]), np.ascontiguousarray(t[top]), np.ascontiguousarray(src, float),
                           np.ascontiguousarray(tgt, float), float(eps))
    order = top[np.argsort(-full, kind="stable")]
    kept = _distinct(sR, t, order, keep, 10.0, 10.0 * eps)
    out = np.tile(np.eye(4), (len(kept), 1, 1))
    out[:, :3, :3], out[:, :3, 3] = sR[kept], t[kept]
    return out
