"""Fine registration: point-to-point, point-to-plane, plane-to-plane (symmetric), GICP and FGICP.

All methods share one loop: transform the source, find nearest target points within the maximum
correspondence distance, weight them with a robust kernel, take one step, stop on small increments.
Steps are left perturbations ``T <- Exp(dx) T`` with dx = [rotation, translation(, log-scale)],
except point-to-point (closed-form Umeyama each iteration) and FGICP (Euler-angle parameters,
R = Rz Ry Rx, each iteration the closed-form minimum of the quadratic model of the GICP cost).
Everything runs in a frame centred on the target so large projected coordinates keep precision.
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace

import numpy as np
import small_gicp

from mapfuse import transforms as tf
from mapfuse.alignment import umeyama
from mapfuse.cloud import PointCloud, as_points
from mapfuse.errors import DegenerateGeometryError, InputError, RegistrationError
from mapfuse.registration.config import FineConfig
from mapfuse.registration.kernels import robust_weights
from mapfuse.registration.neighbors import (
    NeighborIndex,
    local_covariances,
    mean_spacing,
    normals_from_covariances,
    orient_normals,
    symmetric_eigenvalues,
)
from mapfuse.registration.result import RegistrationResult

log = logging.getLogger(__name__)

METHODS = ("p2p", "p2plane", "plane2plane", "gicp", "fgicp")
AUTO_VOXEL_MAX_POINTS = 30000


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Voxel-grid centroids (small_gicp), computed on centred coordinates."""
    if voxel <= 0:
        return points
    offset = points.mean(axis=0)
    span = np.abs(points - offset).max()
    if span / voxel > 1_000_000:  # small_gicp's 21-bit voxel coordinates
        raise InputError(f"voxel size {voxel} too small for a cloud spanning {span:.1f} units")
    down = small_gicp.voxelgrid_sampling(points - offset, voxel, 1)
    return np.asarray(down.points())[:, :3] + offset


def auto_voxel(points: np.ndarray, max_points: int = AUTO_VOXEL_MAX_POINTS) -> float:
    """0 for clouds small enough to use raw, else the spacing grown by 1.5x steps until the cloud fits."""
    if len(points) <= max_points:
        return 0.0
    v = mean_spacing(points)
    while len(voxel_downsample(points, v)) > max_points:
        v *= 1.5
    return v


class _Surface:
    """Per-cloud geometry the methods need, computed once: k-NN covariances, their eigenvalues and normals
    (closed form, see :func:`normals_from_covariances`)."""

    def __init__(self, points: np.ndarray, cfg: FineConfig, viewpoint):
        self.points = points
        self.cfg = cfg
        self.viewpoint = viewpoint
        self._geom = None
        self._normals = None

    @property
    def geom(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._geom is None:
            covs = local_covariances(self.points, k=self.cfg.k_neighbors, radius=self.cfg.normal_radius)
            normals, _ = normals_from_covariances(covs)
            self._geom = (covs, symmetric_eigenvalues(covs), normals)
        return self._geom

    @property
    def normals(self) -> np.ndarray:
        if self._normals is None:
            self._normals = orient_normals(self.points, self.geom[2], self.viewpoint)
        return self._normals

    def gicp_covs(self, method: str) -> np.ndarray:
        covs, w, n = self.geom
        nnT = n[:, :, None] * n[:, None, :]
        if method == "fgicp":  # digital-twin Eq. 6: Q diag(1, 1, e) Q^T = I - (1 - e) n n^T
            return np.eye(3) - (1.0 - self.cfg.fgicp_epsilon) * nnT
        # GICP: the PCA covariance scaled so its largest eigenvalue is 1, the smallest floored at the
        # minimum ratio (only the normal direction needs lifting unless the patch is a line)
        eps = self.cfg.gicp_min_eigen_ratio
        wmax = np.maximum(w[:, 2], 1e-300)
        out = covs / wmax[:, None, None] + np.maximum(eps - w[:, 0] / wmax, 0.0)[:, None, None] * nnT
        line = w[:, 1] / wmax < eps
        if line.any():
            lw, lv = np.linalg.eigh(covs[line])
            diag = np.maximum(lw / np.maximum(lw[:, 2:3], 1e-300), eps)
            out[line] = np.einsum("nij,nj,nkj->nik", lv, diag, lv)
        return out


def _point_jacobian(q: np.ndarray, with_scale: bool) -> np.ndarray:
    """d(Exp(dx) q)/d dx at dx = 0 for dx = [w, t(, sigma)]: [-[q]x, I(, q)] per point."""
    J = np.zeros((len(q), 3, 7 if with_scale else 6))
    J[:, :, :3] = -tf.hat(q)
    J[:, :, 3:6] = np.eye(3)
    if with_scale:
        J[:, :, 6] = q
    return J


def _apply_increment(T: np.ndarray, dx: np.ndarray) -> np.ndarray:
    s = np.exp(dx[6]) if len(dx) > 6 else 1.0
    return tf.make_transform(tf.so3_exp(dx[:3]), dx[3:6], scale=s) @ T


class _Solver:
    def __init__(self, src: _Surface, tgt: _Surface, index: NeighborIndex, cfg: FineConfig, max_dist: float,
                 kernel_scale: float, trans_tol: float):
        self.src, self.tgt, self.index, self.cfg = src, tgt, index, cfg
        self.max_dist, self.kernel_scale, self.trans_tol = max_dist, kernel_scale, trans_tol
        self.method = cfg.method
        self.dof = 7 if cfg.with_scale else 6
        if self.method in ("gicp", "fgicp"):
            self.src_covs = src.gicp_covs(self.method)
            self.tgt_covs = tgt.gicp_covs(self.method)

    def correspondences(self, T: np.ndarray):
        q = tf.apply(T, self.src.points)
        idx, d2 = self.index.nearest(q)
        ok = d2 <= self.max_dist ** 2
        return q, idx, d2, ok

    def _residuals(self, T, q, idx, ok):
        """Residual vectors e (m, r), Jacobians J (m, r, dof) and information matrices for the matched pairs."""
        s, R, _ = tf.sim3_decompose(T)
        qm, y = q[ok], self.tgt.points[idx[ok]]
        Jp = _point_jacobian(qm, self.cfg.with_scale)
        if self.method in ("p2p",):
            return (qm - y), Jp, None
        if self.method in ("p2plane", "plane2plane"):
            n = self.tgt.normals[idx[ok]]
            if self.method == "plane2plane":
                # Eq. (7): the normal is the normalised sum of both surface normals (the source normal
                # expressed with the current rotation, the target one flipped to agree with it)
                ns = self.src.normals[ok] @ R.T
                n = n * np.sign(np.einsum("ij,ij->i", n, ns) + 1e-12)[:, None]
                n = ns + n
                n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
            e = np.einsum("ij,ij->i", n, qm - y)[:, None]
            J = np.einsum("ij,ijk->ik", n, Jp)[:, None, :]
            return e, J, None
        C = self.tgt_covs[idx[ok]] + (s * s) * (R @ self.src_covs[ok] @ R.T)
        return (qm - y), Jp, inv3(C)

    def normal_equations(self, T, q, idx, ok):
        e, J, M = self._residuals(T, q, idx, ok)
        dist = np.sqrt(np.einsum("ij,ij->i", e, e))
        w = robust_weights(dist, self.cfg.kernel, self.kernel_scale)
        if M is None:
            H, g = _gauss_newton_sums(J, J, e, w)
            chi2 = float(np.sum(w * dist * dist))
            nres = e.shape[1] * len(e)
        else:
            MJ = M @ J
            H, g = _gauss_newton_sums(J, MJ, e, w)
            chi2 = float(w @ np.einsum("mr,mr->m", e, (M @ e[:, :, None])[:, :, 0]))
            nres = 3 * len(e)
        return H, g, chi2, nres

    # ---- steps
    def step(self, T, q, idx, ok):
        """One iteration; returns the new T and the (rotation, translation) size of the change."""
        if self.method == "p2p":
            w = robust_weights(np.linalg.norm(q[ok] - self.tgt.points[idx[ok]], axis=1), self.cfg.kernel,
                               self.kernel_scale)
            T_new = umeyama(self.src.points[ok], self.tgt.points[idx[ok]], self.cfg.with_scale, weights=w)
            return T_new, _delta(T_new, T)
        if self.method == "fgicp":
            return self._fgicp_step(T, ok, idx)
        H, g, _, _ = self.normal_equations(T, q, idx, ok)
        dx = -_solve(H, g)
        return _apply_increment(T, dx), (float(np.linalg.norm(dx[:3])), float(np.linalg.norm(dx[3:6])))

    def _fgicp_step(self, T, ok, idx):
        """Quadratic model of the GICP cost in x = [tx ty tz ax ay az] (R = Rz Ry Rx); jump to its minimum."""
        R = T[:3, :3]
        t = T[:3, 3]
        ax, ay, az = tf.matrix_to_euler_zyx(R)
        p = self.src.points[ok]
        y = self.tgt.points[idx[ok]]
        M = inv3(self.tgt_covs[idx[ok]] + R @ self.src_covs[ok] @ R.T)
        e = y - (p @ R.T + t)
        dRs = _euler_zyx_derivatives(ax, ay, az)
        J = np.zeros((len(p), 3, 6))
        J[:, :, :3] = -np.eye(3)
        for k, dR in enumerate(dRs):
            J[:, :, 3 + k] = -(p @ dR.T)
        w = robust_weights(np.linalg.norm(e, axis=1), self.cfg.kernel, self.kernel_scale)
        H, g = _gauss_newton_sums(J, M @ J, e, w)
        dx = -_solve(H, g)
        x = np.concatenate([t, [ax, ay, az]]) + dx
        T_new = tf.make_transform(tf.euler_zyx_to_matrix(*x[3:]), x[:3])
        return T_new, _delta(T_new, T)


def inv3(C: np.ndarray) -> np.ndarray:
    """Inverses of many symmetric positive-definite 3x3 matrices via the adjugate (vectorised)."""
    a, b, c = C[:, 0, 0], C[:, 0, 1], C[:, 0, 2]
    d, e, f = C[:, 1, 1], C[:, 1, 2], C[:, 2, 2]
    A = d * f - e * e
    B = c * e - b * f
    Cc = b * e - c * d
    det = a * A + b * B + c * Cc
    out = np.empty_like(C)
    out[:, 0, 0] = A
    out[:, 0, 1] = out[:, 1, 0] = B
    out[:, 0, 2] = out[:, 2, 0] = Cc
    out[:, 1, 1] = a * f - c * c
    out[:, 1, 2] = out[:, 2, 1] = b * c - a * e
    out[:, 2, 2] = a * d - b * b
    return out / det[:, None, None]


def _gauss_newton_sums(J: np.ndarray, MJ: np.ndarray, e: np.ndarray, w: np.ndarray):
    """H = sum w J^T M J and g = sum w (M J)^T e as two matrix products (BLAS, not per-point loops)."""
    m, r, d = J.shape
    wMJ = (MJ * w[:, None, None]).reshape(m * r, d)
    H = J.reshape(m * r, d).T @ wMJ
    g = wMJ.T @ e.reshape(m * r)
    return H, g


def _euler_zyx_derivatives(ax, ay, az):
    """dR/dax, dR/day, dR/daz of R = Rz Ry Rx."""
    Rx, Ry, Rz, dRx, dRy, dRz = tf.axis_rotations(ax, ay, az)
    return Rz @ Ry @ dRx, Rz @ dRy @ Rx, dRz @ Ry @ Rx


def _delta(T_new, T_old) -> tuple[float, float]:
    D = T_new @ tf.invert(T_old)
    _, R, t = tf.sim3_decompose(D)
    return float(np.linalg.norm(tf.so3_log(R))), float(np.linalg.norm(t))


def _solve(H, g):
    try:
        return np.linalg.solve(H, g)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(H, g, rcond=None)[0]


def _constraint_analysis(src_q: np.ndarray, tgt_normals: np.ndarray, length: float, ratio: float,
                         with_scale: bool = False):
    """Eigen-analysis of the point-to-plane information of the matched pairs (rotation scaled by length,
    log-scale by length too when the scale is estimated).

    Directions whose eigenvalue falls below ``ratio`` x the largest are not constrained by the geometry
    (a plane leaves in-plane translation and rotation about its normal free; a line more; with a scale,
    a plane also trades scale against translation along its normal).
    """
    Jw = np.cross(src_q, tgt_normals) / length
    cols = [Jw, tgt_normals]
    if with_scale:
        cols.append((np.einsum("ij,ij->i", src_q, tgt_normals) / length)[:, None])
    J = np.hstack(cols)
    H = J.T @ J
    w, v = np.linalg.eigh(H)
    free = w < ratio * max(w[-1], 1e-300)
    return w, [v[:, i].tolist() for i in np.nonzero(free)[0]]


def register(source: PointCloud | np.ndarray, target: PointCloud | np.ndarray, method: str | None = None,
             init: np.ndarray | None = None, config: FineConfig | None = None, **overrides) -> RegistrationResult:
    """Estimate T_target_source from ``init`` (identity by default).

    Raises RegistrationError when too few correspondences remain, DegenerateGeometryError is not
    raised: degenerate directions are listed in the result for the caller to judge.
    """
    cfg = replace(config or FineConfig(), **overrides)
    if method is not None:
        cfg = replace(cfg, method=method)
    cfg.validate()
    t0 = time.perf_counter()
    src_pts, tgt_pts = as_points(source), as_points(target)
    for name, pts in (("source", src_pts), ("target", tgt_pts)):
        if not np.all(np.isfinite(pts)):
            raise InputError(f"{name} cloud contains NaN/inf points; drop them first")
        if len(pts) < 3:
            raise InputError(f"{name} cloud has {len(pts)} points; registration needs at least 3")
    init = np.eye(4) if init is None else np.asarray(init, float)
    if not tf.is_valid_transform(init):
        raise InputError("initial guess is not a valid 4x4 SE(3)/Sim(3) transform")
    if not cfg.with_scale and abs(tf.sim3_decompose(init)[0] - 1.0) > 1e-9:
        cfg = replace(cfg, with_scale=False)
        log.info("initial guess carries a scale; it is kept fixed (with_scale is off)")

    # centre on the target: T_c = C T C^-1 with C = translation(-c)
    c = tgt_pts.mean(axis=0)
    C, Ci = tf.translation_matrix(-c), tf.translation_matrix(c)
    src_c, tgt_c = src_pts - c, tgt_pts - c
    T = C @ init @ Ci

    voxel = cfg.voxel_size if cfg.voxel_size is not None else auto_voxel(tgt_c)
    resolution = voxel if voxel > 0 else mean_spacing(tgt_c)
    max_dist = cfg.max_correspondence_distance or 4.0 * resolution
    levels = [voxel * 2 ** k for k in reversed(range(cfg.pyramid_levels))] if voxel > 0 else [0.0]
    if voxel == 0 and cfg.pyramid_levels > 1:
        levels = [resolution * 2 ** k for k in reversed(range(cfg.pyramid_levels))]
        levels[-1] = 0.0

    length = max(np.linalg.norm(tgt_c.max(0) - tgt_c.min(0)) / 2.0, 1e-12)
    scale0 = tf.sim3_decompose(T)[0]
    total_iters = 0
    converged, reason = False, "max iterations reached"
    for lvl, v in enumerate(levels):
        factor = (v / levels[-1]) if levels[-1] > 0 else 2 ** (len(levels) - 1 - lvl)
        # the voxel is in target units; the source may be in other units (a monocular map)
        src_l, tgt_l = voxel_downsample(src_c, v / tf.sim3_decompose(T)[0]), voxel_downsample(tgt_c, v)
        need = cfg.k_neighbors if cfg.method != "p2p" else 1
        for name, pts in (("source", src_l), ("target", tgt_l)):
            if len(pts) < max(need, 3):
                raise InputError(f"{name} cloud has {len(pts)} points after voxel {v:g}; "
                                 f"{cfg.method} needs at least {max(need, 3)} (k_neighbors)")
        src_s = _Surface(src_l, cfg, None if cfg.source_viewpoint is None else np.asarray(cfg.source_viewpoint) - c)
        tgt_s = _Surface(tgt_l, cfg, None if cfg.target_viewpoint is None else np.asarray(cfg.target_viewpoint) - c)
        index = NeighborIndex(tgt_l)
        lvl_dist = max_dist * factor
        solver = _Solver(src_s, tgt_s, index, cfg, lvl_dist, (cfg.kernel_scale or resolution) * factor,
                         (cfg.translation_tolerance or 1e-3 * resolution))
        converged, reason = False, "max iterations reached"
        for _ in range(cfg.max_iterations):
            q, idx, d2, ok = solver.correspondences(T)
            if ok.sum() < max(cfg.min_correspondences, solver.dof):
                raise RegistrationError(
                    f"only {int(ok.sum())} correspondences within {lvl_dist:.4g} (need {cfg.min_correspondences}); "
                    "the initial guess is too far off or the clouds do not overlap")
            T_new, (drot, dtrans) = solver.step(T, q, idx, ok)
            if not np.all(np.isfinite(T_new)):
                raise RegistrationError("the solve produced a non-finite transform")
            if solver.dof == 7 and not 1e-6 < tf.sim3_decompose(T_new)[0] / scale0 < 1e6:
                raise RegistrationError("the scale estimate diverged (the clouds barely overlap?)")
            T = T_new
            total_iters += 1
            if drot < cfg.rotation_tolerance_rad and dtrans < solver.trans_tol:
                converged, reason = True, "increment below tolerance"
                break

    # final statistics on the finest level, in the leftover solver's frame
    q, idx, d2, ok = solver.correspondences(T)
    m = int(ok.sum())
    if m < max(cfg.min_correspondences, solver.dof):
        raise RegistrationError(f"only {m} correspondences remain after convergence; the result is not supported by data")
    solver.method = "gicp" if cfg.method == "fgicp" else cfg.method  # the covariance uses GICP's left perturbation
    H, _, chi2, nres = solver.normal_equations(T, q, idx, ok)
    sigma2 = chi2 / max(nres - solver.dof, 1)
    try:
        cov = np.linalg.inv(H) * sigma2
    except np.linalg.LinAlgError:
        cov = np.linalg.pinv(H) * sigma2
    Ad = np.eye(solver.dof)
    Ad[3:6, :3] = tf.hat(c)  # centred -> original frame: t' = t + c x w (- c sigma)
    if solver.dof == 7:
        Ad[3:6, 6] = -c
    cov = Ad @ cov @ Ad.T
    eigvals, free = _constraint_analysis(q[ok], tgt_s.normals[idx[ok]], length, cfg.degeneracy_ratio,
                                         with_scale=solver.dof == 7)
    if free:
        reason = f"{reason}; geometry leaves {len(free)} direction(s) unconstrained"
    T_full = Ci @ T @ C
    scale = tf.sim3_decompose(T_full)[0]
    return RegistrationResult(
        T_target_source=T_full,
        method=cfg.method,
        scale=scale,
        fitness=m / len(q),
        inlier_rmse=float(np.sqrt(d2[ok].mean())),
        num_correspondences=m,
        iterations=total_iters,
        converged=converged,
        reason=reason,
        time_s=time.perf_counter() - t0,
        covariance=cov,
        covariance_order=["rx", "ry", "rz", "tx", "ty", "tz"] + (["log_scale"] if solver.dof == 7 else []),
        degenerate_directions=free,
        constraint_eigenvalues=eigvals.tolist(),
        voxel_size=float(voxel),
        max_correspondence_distance=float(max_dist),
    )


def require_well_constrained(result: RegistrationResult) -> RegistrationResult:
    """Raise DegenerateGeometryError when the result leaves directions free (for strict callers)."""
    if result.degenerate:
        dirs = "; ".join("[" + ", ".join(f"{x:+.2f}" for x in d) + "]" for d in result.degenerate_directions)
        raise DegenerateGeometryError(
            f"geometry does not constrain {len(result.degenerate_directions)} direction(s) "
            f"(rx ry rz tx ty tz): {dirs}")
    return result
