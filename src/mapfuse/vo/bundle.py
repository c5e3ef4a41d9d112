"""Local bundle adjustment over a sliding window of keyframes: Levenberg-Marquardt on reprojection errors
with a Huber kernel, solved through the Schur complement (points eliminated block by block). The per-
observation sums run in numba kernels. Poses are T_camera_world, updated on the left: T <- exp(xi) T."""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.vo.config import BundleConfig


@dataclass
class BundleResult:
    poses: np.ndarray  # (C, 4, 4) T_camera_world
    points: np.ndarray  # (P, 3) world
    errors_px: np.ndarray  # (O,) reprojection error per observation after the adjustment
    initial_rmse_px: float
    final_rmse_px: float
    iterations: int


@numba.njit(cache=True, inline="always")
def _to_camera(T, X):
    """Camera coordinates of world point X under T_camera_world (depth kept away from zero)."""
    x = T[0, 0] * X[0] + T[0, 1] * X[1] + T[0, 2] * X[2] + T[0, 3]
    y = T[1, 0] * X[0] + T[1, 1] * X[1] + T[1, 2] * X[2] + T[1, 3]
    z = T[2, 0] * X[0] + T[2, 1] * X[1] + T[2, 2] * X[2] + T[2, 3]
    return x, y, (z if abs(z) > 1e-9 else 1e-9)


@numba.njit(cache=True)
def _residuals(poses, points, cam, pt, uv, K):
    O = len(cam)
    res = np.empty((O, 2))
    for o in range(O):
        T = poses[cam[o]]
        x, y, z = _to_camera(T, points[pt[o]])
        res[o, 0] = K[0, 0] * x / z + K[0, 2] - uv[o, 0]
        res[o, 1] = K[1, 1] * y / z + K[1, 2] - uv[o, 1]
    return res


@numba.njit(cache=True)
def _huber_cost(res, huber):
    c = 0.0
    for o in range(len(res)):
        n = np.sqrt(res[o, 0] ** 2 + res[o, 1] ** 2)
        c += 0.5 * n * n if n <= huber else huber * (n - 0.5 * huber)
    return c


@numba.njit(cache=True)
def _linearize(poses, points, cam, pt, uv, K, free_idx, nf, huber):
    """Gauss-Newton blocks: U (cameras), V (points), W per observation, gradients; Huber-weighted."""
    O, P = len(cam), len(points)
    U = np.zeros((nf, 6, 6))
    gc = np.zeros((nf, 6))
    V = np.zeros((P, 3, 3))
    gp = np.zeros((P, 3))
    W = np.zeros((O, 6, 3))
    fx, fy = K[0, 0], K[1, 1]
    Jc = np.zeros((2, 6))
    Jp = np.zeros((2, 3))
    for o in range(O):
        T = poses[cam[o]]
        x, y, z = _to_camera(T, points[pt[o]])
        r0 = fx * x / z + K[0, 2] - uv[o, 0]
        r1 = fy * y / z + K[1, 2] - uv[o, 1]
        n = np.sqrt(r0 * r0 + r1 * r1)
        w = 1.0 if n <= huber else huber / n
        # d(u, v)/d(x, y, z)
        a00, a02 = fx / z, -fx * x / (z * z)
        a11, a12 = fy / z, -fy * y / (z * z)
        # pose part: dPc/d(omega) = -[Pc]x, dPc/dv = I
        Jc[0, 0], Jc[0, 1], Jc[0, 2] = a02 * y, a00 * z - a02 * x, -a00 * y
        Jc[1, 0], Jc[1, 1], Jc[1, 2] = -a11 * z + a12 * y, -a12 * x, a11 * x
        Jc[0, 3], Jc[0, 4], Jc[0, 5] = a00, 0.0, a02
        Jc[1, 3], Jc[1, 4], Jc[1, 5] = 0.0, a11, a12
        for j in range(3):  # point part: dPc/dX = R
            Jp[0, j] = a00 * T[0, j] + a02 * T[2, j]
            Jp[1, j] = a11 * T[1, j] + a12 * T[2, j]
        p = pt[o]
        for i in range(3):
            gp[p, i] += w * (Jp[0, i] * r0 + Jp[1, i] * r1)
            for j in range(3):
                V[p, i, j] += w * (Jp[0, i] * Jp[0, j] + Jp[1, i] * Jp[1, j])
        c = free_idx[cam[o]]
        if c >= 0:
            for i in range(6):
                gc[c, i] += w * (Jc[0, i] * r0 + Jc[1, i] * r1)
                for j in range(6):
                    U[c, i, j] += w * (Jc[0, i] * Jc[0, j] + Jc[1, i] * Jc[1, j])
                for j in range(3):
                    W[o, i, j] = w * (Jc[0, i] * Jp[0, j] + Jc[1, i] * Jp[1, j])
    return U, gc, V, gp, W


@numba.njit(cache=True)
def _schur(U, gc, Vinv, gp, W, cam, free_idx, order, starts):
    """Reduced camera system S dc = b with S = U - sum W V^-1 W^T, b = -gc + sum W V^-1 gp."""
    nf = len(U)
    S = np.zeros((6 * nf, 6 * nf))
    b = np.zeros(6 * nf)
    for c in range(nf):
        for i in range(6):
            b[6 * c + i] = -gc[c, i]
            for j in range(6):
                S[6 * c + i, 6 * c + j] = U[c, i, j]
    Y = np.zeros((6, 3))
    for p in range(len(starts) - 1):
        Vi = Vinv[p]
        for a in range(starts[p], starts[p + 1]):
            oa = order[a]
            ca = free_idx[cam[oa]]
            if ca < 0:
                continue
            for i in range(6):
                for j in range(3):
                    Y[i, j] = W[oa, i, 0] * Vi[0, j] + W[oa, i, 1] * Vi[1, j] + W[oa, i, 2] * Vi[2, j]
            for i in range(6):
                b[6 * ca + i] += Y[i, 0] * gp[p, 0] + Y[i, 1] * gp[p, 1] + Y[i, 2] * gp[p, 2]
            for bb in range(starts[p], starts[p + 1]):
                ob = order[bb]
                cb = free_idx[cam[ob]]
                if cb < 0:
                    continue
                for i in range(6):
                    for j in range(6):
                        S[6 * ca + i, 6 * cb + j] -= Y[i, 0] * W[ob, j, 0] + Y[i, 1] * W[ob, j, 1] + Y[i, 2] * W[ob, j, 2]
    return S, b


@numba.njit(cache=True)
def _point_steps(Vinv, gp, W, dcam, cam, pt, free_idx):
    P = len(gp)
    acc = gp.copy()
    for o in range(len(cam)):
        c = free_idx[cam[o]]
        if c < 0:
            continue
        p = pt[o]
        for j in range(3):
            s = 0.0
            for i in range(6):
                s += W[o, i, j] * dcam[c, i]
            acc[p, j] += s
    out = np.empty((P, 3))
    for p in range(P):
        for i in range(3):
            out[p, i] = -(Vinv[p, i, 0] * acc[p, 0] + Vinv[p, i, 1] * acc[p, 1] + Vinv[p, i, 2] * acc[p, 2])
    return out


def bundle_adjust(poses: np.ndarray, points: np.ndarray, cam: np.ndarray, pt: np.ndarray, uv: np.ndarray,
                  K: np.ndarray, fixed: np.ndarray, cfg: BundleConfig | None = None) -> BundleResult:
    """Adjust the free poses and all points so the observations (cam[o], pt[o]) -> uv[o] reproject best."""
    cfg = cfg or BundleConfig()
    poses = np.ascontiguousarray(poses, float)
    points = np.ascontiguousarray(points, float)
    cam, pt = np.ascontiguousarray(cam, np.int64), np.ascontiguousarray(pt, np.int64)
    uv, K = np.ascontiguousarray(uv, float), np.ascontiguousarray(K, float)
    C, P, O = len(poses), len(points), len(cam)
    free = ~np.asarray(fixed, bool)
    free_idx = -np.ones(C, np.int64)
    free_idx[free] = np.arange(free.sum())
    nf = int(free.sum())
    order = np.argsort(pt, kind="stable")
    starts = np.searchsorted(pt[order], np.arange(P + 1))
    res = _residuals(poses, points, cam, pt, uv, K)
    init_rmse = float(np.sqrt(np.mean(np.sum(res ** 2, axis=1)))) if O else 0.0
    cost = _huber_cost(res, cfg.huber_px)
    lam = 1e-3
    it = 0
    eye3 = np.eye(3)
    for it in range(1, cfg.iterations + 1):
        U, gc, V, gp, W = _linearize(poses, points, cam, pt, uv, K, free_idx, nf, cfg.huber_px)
        improved = False
        while lam <= 1e6:
            dV = np.maximum(np.einsum("pii->pi", V), 1e-9)
            Vinv = np.linalg.inv(V + lam * dV[:, :, None] * eye3 + 1e-12 * eye3)
            dU = np.maximum(np.einsum("cii->ci", U), 1e-9)
            Ud = U + lam * dU[:, :, None] * np.eye(6)
            if nf:
                S, b = _schur(Ud, gc, Vinv, gp, W, cam, free_idx, order, starts)
                try:
                    dcam = np.linalg.solve(S, b).reshape(nf, 6)
                except np.linalg.LinAlgError:
                    dcam = np.linalg.lstsq(S, b, rcond=None)[0].reshape(nf, 6)
            else:
                dcam = np.zeros((0, 6))
            dpt = _point_steps(Vinv, gp, W, dcam, cam, pt, free_idx)
            new_poses = poses.copy()
            for c in np.flatnonzero(free):  # a handful of keyframes
                xi = dcam[free_idx[c]]
                new_poses[c] = tf.make_transform(tf.so3_exp(xi[:3]), xi[3:]) @ poses[c]
            new_points = points + dpt
            new_cost = _huber_cost(_residuals(new_poses, new_points, cam, pt, uv, K), cfg.huber_px)
            if new_cost < cost:
                converged = cost - new_cost < 1e-6 * cost
                poses, points, cost, lam = new_poses, new_points, new_cost, max(lam / 3, 1e-7)
                improved = True
                break
            lam *= 5
        if not improved or converged:
            break
    err = np.linalg.norm(_residuals(poses, points, cam, pt, uv, K), axis=1)
    final_rmse = float(np.sqrt(np.mean(err ** 2))) if O else 0.0
    return BundleResult(poses, points, err, init_rmse, final_rmse, it)
