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
    K: np.ndarray | None = None  # the intrinsics after the adjustment (refined focal length when asked for)
    radial_k: float = 0.0  # the radial correction's coefficient after the adjustment (bundle_adjust's radial_sigma)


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
def _observe(T, X, u, v, K, huber):
    """One observation: camera coordinates, pixel residual, Huber weight and d(u, v)/d(x, z), d(v)/d(y, z)."""
    fx, fy = K[0, 0], K[1, 1]
    x, y, z = _to_camera(T, X)
    r0 = fx * x / z + K[0, 2] - u
    r1 = fy * y / z + K[1, 2] - v
    n = np.sqrt(r0 * r0 + r1 * r1)
    w = 1.0 if n <= huber else huber / n
    return x, y, z, r0, r1, w, fx / z, -fx * x / (z * z), fy / z, -fy * y / (z * z)


@numba.njit(cache=True)
def _pose_jacobian(Jc, x, y, z, a00, a02, a11, a12):
    """d(u, v)/d(pose) into Jc (2 x 6): dPc/d(omega) = -[Pc]x, dPc/dv = I."""
    Jc[0, 0], Jc[0, 1], Jc[0, 2] = a02 * y, a00 * z - a02 * x, -a00 * y
    Jc[1, 0], Jc[1, 1], Jc[1, 2] = -a11 * z + a12 * y, -a12 * x, a11 * x
    Jc[0, 3], Jc[0, 4], Jc[0, 5] = a00, 0.0, a02
    Jc[1, 3], Jc[1, 4], Jc[1, 5] = 0.0, a11, a12


@numba.njit(cache=True)
def _linearize(poses, points, cam, pt, uv, K, free_idx, nf, huber):
    """Gauss-Newton blocks: U (cameras), V (points), W per observation, gradients; Huber-weighted."""
    O, P = len(cam), len(points)
    U = np.zeros((nf, 6, 6))
    gc = np.zeros((nf, 6))
    V = np.zeros((P, 3, 3))
    gp = np.zeros((P, 3))
    W = np.zeros((O, 6, 3))
    Jc = np.zeros((2, 6))
    Jp = np.zeros((2, 3))
    for o in range(O):
        T = poses[cam[o]]
        x, y, z, r0, r1, w, a00, a02, a11, a12 = _observe(T, points[pt[o]], uv[o, 0], uv[o, 1], K, huber)
        _pose_jacobian(Jc, x, y, z, a00, a02, a11, a12)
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


@numba.njit(cache=True)
def _intrinsic_blocks(poses, points, cam, pt, uv, K, Ji, free_idx, nf, huber):
    """The normal-equation blocks of one intrinsic parameter shared by every camera: U_cf (per free camera, 6),
    U_ff, g_f, and W_fp (per point, 3: the parameter-point coupling summed over the point's observations),
    Huber-weighted as in _linearize. ``Ji`` (O, 2): the residuals' derivatives by the parameter; empty: the
    parameter is a focal scale d (fx, fy <- fx, fy (1 + d), principal point kept)."""
    given = len(Ji) == len(cam)
    O, P = len(cam), len(points)
    U_cf = np.zeros((nf, 6))
    W_fp = np.zeros((P, 3))
    U_ff, g_f = 0.0, 0.0
    fx, fy = K[0, 0], K[1, 1]
    Jc = np.zeros((2, 6))
    for o in range(O):
        T = poses[cam[o]]
        x, y, z, r0, r1, w, a00, a02, a11, a12 = _observe(T, points[pt[o]], uv[o, 0], uv[o, 1], K, huber)
        if given:
            jf0, jf1 = Ji[o, 0], Ji[o, 1]
        else:
            jf0, jf1 = fx * x / z, fy * y / z  # d(u, v) / d(focal scale)
        U_ff += w * (jf0 * jf0 + jf1 * jf1)
        g_f += w * (jf0 * r0 + jf1 * r1)
        p = pt[o]
        for j in range(3):
            W_fp[p, j] += w * (jf0 * (a00 * T[0, j] + a02 * T[2, j]) + jf1 * (a11 * T[1, j] + a12 * T[2, j]))
        c = free_idx[cam[o]]
        if c >= 0:
            _pose_jacobian(Jc, x, y, z, a00, a02, a11, a12)
            for i in range(6):
                U_cf[c, i] += w * (Jc[0, i] * jf0 + Jc[1, i] * jf1)
    return U_cf, U_ff, g_f, W_fp


@numba.njit(cache=True)
def _intrinsic_schur(U_cf, U_ff, g_f, W_fp, Vinv, gp, W, cam, pt, free_idx):
    """The focal row of the reduced system: s_cf = U_cf - sum W V^-1 W_fp^T (per free camera),
    s_ff = U_ff - sum W_fp V^-1 W_fp^T, b_f = -g_f + sum W_fp V^-1 gp."""
    P = len(W_fp)
    Vw = np.zeros((P, 3))
    s_ff, b_f = U_ff, -g_f
    for p in range(P):
        for i in range(3):
            Vw[p, i] = Vinv[p, i, 0] * W_fp[p, 0] + Vinv[p, i, 1] * W_fp[p, 1] + Vinv[p, i, 2] * W_fp[p, 2]
            s_ff -= W_fp[p, i] * Vw[p, i]
            b_f += Vw[p, i] * gp[p, i]
    s_cf = U_cf.copy()
    for o in range(len(cam)):
        c = free_idx[cam[o]]
        if c < 0:
            continue
        p = pt[o]
        for i in range(6):
            s_cf[c, i] -= W[o, i, 0] * Vw[p, 0] + W[o, i, 1] * Vw[p, 1] + W[o, i, 2] * Vw[p, 2]
    return s_cf, s_ff, b_f


def correct_radial(uv: np.ndarray, K: np.ndarray, k: float) -> np.ndarray:
    """Pixels with a radial correction: x <- x (1 + k r^2) in normalised coordinates about the principal point
    (the model of ``radial_sigma``); k = 0 returns the pixels."""
    if k == 0.0:
        return uv
    x = (uv - K[:2, 2]) / np.diag(K)[:2]
    return x * (1.0 + k * np.sum(x * x, axis=1))[:, None] * np.diag(K)[:2] + K[:2, 2]


def bundle_adjust(poses: np.ndarray, points: np.ndarray, cam: np.ndarray, pt: np.ndarray, uv: np.ndarray,
                  K: np.ndarray, fixed: np.ndarray, cfg: BundleConfig | None = None,
                  focal_sigma: float | None = None, radial_sigma: float | None = None,
                  radial_k: float = 0.0, radial_prior: float | None = None) -> BundleResult:
    """Adjust the free poses and all points so the observations (cam[o], pt[o]) -> uv[o] reproject best.

    One intrinsic parameter shared by every camera may be adjusted too, with a Gaussian prior about its value
    on entry (its cost in squared pixels, as one more residual): ``focal_sigma``, a focal scale (fx and fy
    together, the principal point kept; relative sigma), or ``radial_sigma``, the coefficient k of a radial
    correction of the observed pixels (correct_radial, starting at ``radial_k``; absolute sigma; the prior's
    centre ``radial_prior``, default ``radial_k``). None: fixed.
    Rotation makes either observable (the turns of a drive); straight forward motion hardly, and the prior
    holds it there."""
    if focal_sigma is not None and radial_sigma is not None:
        raise ValueError("one intrinsic parameter at a time: focal_sigma or radial_sigma")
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
    mode = "focal" if focal_sigma is not None else "radial" if radial_sigma is not None else None
    f0, k = float(K[0, 0]), float(radial_k)
    k0 = k if radial_prior is None else float(radial_prior)
    if mode == "focal":
        info = 1.0 / (focal_sigma * f0) ** 2  # per px of focal length
        Ji = np.zeros((0, 2))
    elif mode == "radial":
        info = 1.0 / radial_sigma ** 2
        x = (uv - K[:2, 2]) / np.diag(K)[:2]
        Ji = -(x * np.sum(x * x, axis=1)[:, None] * np.diag(K)[:2])  # d(residual) / dk: the observation moves

    def prior_cost(Kc, kc):
        if mode == "focal":
            return 0.5 * info * (Kc[0, 0] - f0) ** 2
        return 0.5 * info * (kc - k0) ** 2 if mode == "radial" else 0.0

    uv_c = correct_radial(uv, K, k)
    res = _residuals(poses, points, cam, pt, uv_c, K)
    init_rmse = float(np.sqrt(np.mean(np.sum(res ** 2, axis=1)))) if O else 0.0
    cost = _huber_cost(res, cfg.huber_px) + prior_cost(K, k)
    lam = 1e-3
    it = 0
    eye3 = np.eye(3)
    for it in range(1, cfg.iterations + 1):
        U, gc, V, gp, W = _linearize(poses, points, cam, pt, uv_c, K, free_idx, nf, cfg.huber_px)
        if mode is not None:
            U_cf, U_ff, g_f, W_fp = _intrinsic_blocks(poses, points, cam, pt, uv_c, K, Ji, free_idx, nf,
                                                      cfg.huber_px)
            if mode == "focal":  # the prior in the focal-scale unknown d: f = fK (1 + d)
                fK = K[0, 0]
                U_ff += info * fK * fK
                g_f += info * fK * (fK - f0)
            else:
                U_ff += info
                g_f += info * (k - k0)
        improved = False
        while lam <= 1e6:
            dV = np.maximum(np.einsum("pii->pi", V), 1e-9)
            Vinv = np.linalg.inv(V + lam * dV[:, :, None] * eye3 + 1e-12 * eye3)
            dU = np.maximum(np.einsum("cii->ci", U), 1e-9)
            Ud = U + lam * dU[:, :, None] * np.eye(6)
            dq = 0.0
            if mode is not None:
                # the reduced system with one more unknown: [S, s_cf; s_cf^T, s_ff] [dc; dq] = [b; b_f]
                s_cf, s_ff, b_f = _intrinsic_schur(U_cf, U_ff * (1.0 + lam), g_f, W_fp, Vinv, gp, W, cam, pt,
                                                   free_idx)
            if nf:
                S, b = _schur(Ud, gc, Vinv, gp, W, cam, free_idx, order, starts)
                if mode is not None:
                    S = np.block([[S, s_cf.reshape(-1, 1)], [s_cf.reshape(1, -1), np.array([[s_ff]])]])
                    b = np.append(b, b_f)
                try:
                    sol = np.linalg.solve(S, b)
                except np.linalg.LinAlgError:
                    sol = np.linalg.lstsq(S, b, rcond=None)[0]
                if mode is not None:
                    sol, dq = sol[:-1], float(sol[-1])
                dcam = sol.reshape(nf, 6)
            else:
                dcam = np.zeros((0, 6))
                if mode is not None:
                    dq = b_f / max(s_ff, 1e-12)
            dpt = _point_steps(Vinv, gp + W_fp * dq if mode is not None else gp, W, dcam, cam, pt, free_idx)
            new_poses = poses.copy()
            for c in np.flatnonzero(free):  # a handful of keyframes
                xi = dcam[free_idx[c]]
                new_poses[c] = tf.make_transform(tf.so3_exp(xi[:3]), xi[3:]) @ poses[c]
            new_points = points + dpt
            new_K, new_k, new_uv = K, k, uv_c
            if mode == "focal":
                new_K = K.copy()
                new_K[0, 0], new_K[1, 1] = K[0, 0] * (1.0 + dq), K[1, 1] * (1.0 + dq)
            elif mode == "radial":
                new_k = k + dq
                new_uv = correct_radial(uv, K, new_k)
            new_cost = _huber_cost(_residuals(new_poses, new_points, cam, pt, new_uv, new_K), cfg.huber_px) + \
                prior_cost(new_K, new_k)
            if new_cost < cost:
                converged = cost - new_cost < 1e-6 * cost
                poses, points, K, k, uv_c = new_poses, new_points, new_K, new_k, new_uv
                cost, lam = new_cost, max(lam / 3, 1e-7)
                improved = True
                break
            lam *= 5
        if not improved or converged:
            break
    err = np.linalg.norm(_residuals(poses, points, cam, pt, uv_c, K), axis=1)
    final_rmse = float(np.sqrt(np.mean(err ** 2))) if O else 0.0
    return BundleResult(poses, points, err, init_rmse, final_rmse, it, K, k)
