"""FGICP of a scan against a voxel-hashed local map: the correspondence search (the nearest map point
among the 27 cells around the moved source point) and the FGICP accumulation in one compiled pass.

The cost and its solver are mapfuse's FGICP (registration/factors.py, the digital-twin study's Eq. 6-8):
sum r^T (C_t + R C_s R^T)^-1 r with r = y - (R p + t) and plane covariances C = I - (1 - e) n n^T from
k-NN normals, each step the minimum of the cost's quadratic model in x = [t, Euler zyx]; the covariance
of the result is the inverse GICP information of a left perturbation about the source centroid, times
the residual variance, as ``register`` reports it. What differs from ``register(method="fgicp")``: the
nearest neighbour and the normals' k nearest are searched within the 27 cells of a voxel hash (exact
within one cell, which is the map voxel) instead of a k-d tree, and the covariance, fitness and
constraint analysis come from the last step's own search (at the pose before that step, which moved
less than the tolerance) instead of one more search at the final pose.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mapfuse.core import transforms as tf
from mapfuse.core.errors import RegistrationError
from mapfuse.geometry.compiled import inv3_symmetric, point_bounds, point_mean
from mapfuse.mapping.point_hash import PointHash, nearest_one
from mapfuse.registration.factors import euler_jacobians, euler_retract
from mapfuse.registration.fine import pose_step
from mapfuse.registration.pool import MIN_POINTS_PER_THREAD_FGICP, chunk_count, run_chunks
from mapfuse.registration.result import RegistrationResult

LINEARIZE, INFORMATION, BOTH = 0, 1, 2


@njit(cache=True, nogil=True)
def _search_accumulate(c, chunks, mode, T, src, src_n, max_d2, eps, dR, pts, tn, tkeys, tstart, tcount, mask, cell,
                       center, length, idx, d2out, Hs, Hi, Hd, bs, es, ms):
    """Per chunk of source points: cost and matches; LINEARIZE: H, b of FGICP's J = [-I | -(dR_k p)];
    INFORMATION: ``Hi`` of GICP's left J = [-[q - c]x | I] about c = T's translation (the centroid of the
    centred source), and the point-to-plane constraint matrix [(q - center) x n_t / length, n_t] (``Hd``);
    BOTH: all of them from the same correspondences."""
    n = src.shape[0]
    R = T[:3, :3]
    t = T[:3, 3]
    w = 1.0 - eps
    C = np.empty((3, 3))
    M = np.empty((3, 3))
    J = np.empty((3, 6))
    MJ = np.empty((3, 6))
    r = np.empty(3)
    q = np.empty(3)
    m = np.empty(3)
    jd = np.empty(6)
    bi = np.zeros(6)  # the information's gradient: unused
    H = Hs[c]
    b = bs[c]
    for i in range(c * n // chunks, (c + 1) * n // chunks):
        p0, p1, p2 = src[i, 0], src[i, 1], src[i, 2]
        for a in range(3):
            q[a] = R[a, 0] * p0 + R[a, 1] * p1 + R[a, 2] * p2 + t[a]
        j, d2 = nearest_one(q[0], q[1], q[2], max_d2, pts, tkeys, tstart, tcount, mask, cell)
        idx[i] = j
        if j < 0:
            d2out[i] = np.inf
            continue
        d2out[i] = d2
        for a in range(3):
            m[a] = R[a, 0] * src_n[i, 0] + R[a, 1] * src_n[i, 1] + R[a, 2] * src_n[i, 2]
        for a in range(3):
            for k in range(a, 3):
                C[a, k] = (2.0 if a == k else 0.0) - w * (tn[j, a] * tn[j, k] + m[a] * m[k])
                C[k, a] = C[a, k]
        inv3_symmetric(C, M)
        for a in range(3):
            r[a] = pts[j, a] - q[a]
        e = 0.0
        for a in range(3):
            e += r[a] * (M[a, 0] * r[0] + M[a, 1] * r[1] + M[a, 2] * r[2])
        es[c] += e
        ms[c] += 1
        if mode != INFORMATION:
            for a in range(3):
                for k in range(3):
                    J[a, k] = -1.0 if a == k else 0.0
                    J[a, 3 + k] = -(dR[k, a, 0] * p0 + dR[k, a, 1] * p1 + dR[k, a, 2] * p2)
            _accumulate(J, M, r, MJ, H, b)
        if mode != LINEARIZE:
            u0, u1, u2 = q[0] - t[0], q[1] - t[1], q[2] - t[2]
            # d(Exp(w) q)/dw = -[q]x, rows of -[u]x
            J[0, 0], J[0, 1], J[0, 2] = 0.0, u2, -u1
            J[1, 0], J[1, 1], J[1, 2] = -u2, 0.0, u0
            J[2, 0], J[2, 1], J[2, 2] = u1, -u0, 0.0
            for a in range(3):
                for k in range(3):
                    J[a, 3 + k] = 1.0 if a == k else 0.0
            _accumulate(J, M, r, MJ, Hi[c], bi)
            v0, v1, v2 = q[0] - center[0], q[1] - center[1], q[2] - center[2]
            n0, n1, n2 = tn[j, 0], tn[j, 1], tn[j, 2]
            jd[0], jd[1], jd[2] = (v1 * n2 - v2 * n1) / length, (v2 * n0 - v0 * n2) / length, \
                (v0 * n1 - v1 * n0) / length
            jd[3], jd[4], jd[5] = n0, n1, n2
            for k in range(6):
                for l in range(k, 6):
                    Hd[c, k, l] += jd[k] * jd[l]


@njit(cache=True, inline="always")
def _accumulate(J, M, r, MJ, H, b):
    """J^T M J into H (upper triangle), J^T M r into b."""
    Mr0 = M[0, 0] * r[0] + M[0, 1] * r[1] + M[0, 2] * r[2]
    Mr1 = M[1, 0] * r[0] + M[1, 1] * r[1] + M[1, 2] * r[2]
    Mr2 = M[2, 0] * r[0] + M[2, 1] * r[1] + M[2, 2] * r[2]
    for a in range(3):
        for k in range(6):
            MJ[a, k] = M[a, 0] * J[0, k] + M[a, 1] * J[1, k] + M[a, 2] * J[2, k]
    for k in range(6):
        b[k] += J[0, k] * Mr0 + J[1, k] * Mr1 + J[2, k] * Mr2
        for l in range(k, 6):
            H[k, l] += J[0, k] * MJ[0, l] + J[1, k] * MJ[1, l] + J[2, k] * MJ[2, l]

class HashedTarget:
    """The local map as FGICP reads it: a point hash, the unit normal of each sorted point, and the
    centre / half extent the constraint analysis measures rotation with."""

    def __init__(self, hashed: PointHash, normals: np.ndarray):
        self.hash = hashed
        self.normals_sorted = np.ascontiguousarray(normals[hashed.order])
        self.center = point_mean(hashed.sorted_points) if len(hashed) else np.zeros(3)
        lo, hi = point_bounds(hashed.sorted_points) if len(hashed) else (np.zeros(3), np.zeros(3))
        self.length = max(float(np.linalg.norm(hi - lo)) / 2.0, 1e-12)

    def __len__(self) -> int:
        return len(self.hash)


def register_hashed_fgicp(src: np.ndarray, src_normals: np.ndarray, target: HashedTarget, init: np.ndarray, *,
                          max_distance: float, epsilon: float, max_iterations: int, translation_tolerance: float,
                          rotation_tolerance_rad: float, degeneracy_ratio: float, min_correspondences: int,
                          num_threads: int) -> RegistrationResult:
    """T_map_scan from ``init``; raises RegistrationError when fewer than ``min_correspondences`` match."""
    import time

    t0 = time.perf_counter()
    offset = src.mean(axis=0)
    P = np.ascontiguousarray(src - offset)  # centred: rotation steps do not swing a lever arm to the origin
    N = np.ascontiguousarray(src_normals, dtype=np.float64)
    arrays = target.hash.arrays
    n = len(P)
    chunks = chunk_count(num_threads, n, MIN_POINTS_PER_THREAD_FGICP)
    idx, d2 = np.empty(n, np.int64), np.empty(n)
    max_d2 = float(max_distance) ** 2
    need = max(min_correspondences, 6)

    def sym(U):  # the kernels fill upper triangles
        return np.triu(U) + np.triu(U, 1).T

    def run(mode, T):
        Hs, Hi, Hd = np.zeros((chunks, 6, 6)), np.zeros((chunks, 6, 6)), np.zeros((chunks, 6, 6))
        bs, es, ms = np.zeros((chunks, 6)), np.zeros(chunks), np.zeros(chunks, np.int64)
        run_chunks(chunks, _search_accumulate, mode, np.ascontiguousarray(T), P, N, max_d2, float(epsilon),
                   euler_jacobians(T[:3, :3]) if mode != INFORMATION else np.zeros((3, 3, 3)), arrays[0],
                   target.normals_sorted, *arrays[1:], target.center, target.length, idx, d2, Hs, Hi, Hd, bs, es, ms)
        return (sym(Hs.sum(axis=0)), bs.sum(axis=0), float(es.sum()), int(ms.sum()), sym(Hi.sum(axis=0)),
                sym(Hd.sum(axis=0)))

    T = init @ tf.translation_matrix(offset)
    converged, it = False, 0
    for it in range(1, max_iterations + 1):
        # the step and the statistics (information, fitness, constraints) from one search: the last
        # step was below the tolerance, so its starting pose's statistics are the result's
        H, b, chi2, m, Hinfo, D = run(BOTH, T)
        T_stats = T
        if m < need:
            raise RegistrationError(f"only {m} correspondences within {max_distance:.4g} (need {need}); "
                                    "the initial guess is too far off or the clouds do not overlap")
        try:
            dx = -np.linalg.solve(H, b)
        except np.linalg.LinAlgError:
            dx = -np.linalg.lstsq(H, b, rcond=None)[0]
        T_new = euler_retract(T, dx)
        if not np.all(np.isfinite(T_new)):
            raise RegistrationError("the solve produced a non-finite transform")
        drot, dtrans = pose_step(T_new, T)
        T = T_new
        if drot < rotation_tolerance_rad and dtrans < translation_tolerance:
            converged = True
            break
    sigma2 = chi2 / max(3 * m - 6, 1)
    try:
        cov = np.linalg.inv(Hinfo) * sigma2
    except np.linalg.LinAlgError:
        cov = np.linalg.pinv(Hinfo) * sigma2
    eig, vec = np.linalg.eigh(D)
    free = eig < degeneracy_ratio * max(eig[-1], 1e-300)
    ok = idx >= 0
    reason = "increment below tolerance" if converged else "max iterations reached"
    if free.any():
        reason = f"{reason}; geometry leaves {int(free.sum())} direction(s) unconstrained"
    T_w = T @ tf.translation_matrix(-offset)
    return RegistrationResult(
        T_target_source=T_w, method="fgicp", scale=1.0, fitness=m / n, inlier_rmse=float(np.sqrt(d2[ok].mean())),
        num_correspondences=int(m), iterations=it, converged=converged, reason=reason,
        time_s=time.perf_counter() - t0, covariance=cov, covariance_order=["rx", "ry", "rz", "tx", "ty", "tz"],
        degenerate_directions=[vec[:, i].tolist() for i in np.flatnonzero(free)],
        constraint_eigenvalues=eig.tolist(), voxel_size=float(target.hash.cell),
        max_correspondence_distance=float(max_distance), covariance_point=T_stats[:3, 3].copy())
