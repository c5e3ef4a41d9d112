"""Planar (x, y, yaw) point-to-line ICP against a map with normals: Gauss-Newton with a robust kernel.

Against a PointGrid2D (the odometry's local map) the whole Gauss-Newton runs compiled (grid2d); against
a scipy KD-tree it is vectorised numpy with one query per iteration. The covariance is sigma^2 H^-1 of the
final linearisation; directions the geometry does not constrain (a corridor) are held at the
prediction by a prior and reported as degenerate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from mapfuse.core.se2 import wrap


@dataclass
class PlanarICPConfig:
    max_iterations: int = 30
    convergence_step: float = 1e-5  # stop when the pose update (m and rad together) is below this
    min_correspondences: int = 20
    min_inlier_fraction: float = 0.3  # of the scan's points; fewer means the registration failed
    # a direction is degenerate when its Hessian eigenvalue is below this fraction of the largest
    # (translation block; a long corridor gives ~1e-3)
    degeneracy_ratio: float = 0.02
    prediction_sigma_m: float = 0.05  # prior on the prediction along degenerate directions
    prediction_sigma_rad: float = 0.02
    point_sigma: float = 0.02  # m, point-to-line noise that weighs the scan against a prior


@dataclass
class PlanarICPResult:
    pose: np.ndarray  # (3,) x, y, yaw in the map frame
    covariance: np.ndarray  # (3, 3) over (x, y, yaw) increments in the map frame
    inliers: int
    inlier_fraction: float
    rmse: float
    iterations: int
    degenerate: bool
    failed: bool


def register_planar(source: np.ndarray, map_points: np.ndarray, map_normals: np.ndarray, tree: cKDTree,
                    initial: np.ndarray, max_distance: float, config: PlanarICPConfig,
                    prior_information: np.ndarray | None = None) -> PlanarICPResult:
    """Pose of the scan ``source`` (M, 2, sensor frame) in the map, starting from ``initial`` (x, y, yaw).

    ``prior_information`` (3x3, map-frame increments) ties the solution to ``initial`` as a Gaussian
    prior (wheel odometry): the residuals count with the point noise ``config.point_sigma``.
    """
    lam = np.zeros((3, 3)) if prior_information is None else np.asarray(prior_information, float)
    s2 = config.point_sigma ** 2
    initial = np.asarray(initial, dtype=float)
    n_src = len(source)
    from mapfuse.mapping.planar.grid import PointGrid2D, icp_gauss_newton

    if isinstance(tree, PointGrid2D):  # compiled inner loop (the odometry's local map)
        pose, H, stats, it, failed = icp_gauss_newton(
            np.ascontiguousarray(source, dtype=np.float64), initial, float(max_distance), config.max_iterations,
            config.convergence_step, config.min_correspondences, lam, s2, tree.data,
            np.ascontiguousarray(map_normals, dtype=np.float64), tree.usable, tree.start, tree.order, tree.ox,
            tree.oy, tree.cell, tree.nx, tree.ny)
        if failed:
            return PlanarICPResult(np.array(initial, float), np.diag([1.0, 1.0, 0.1]), int(stats[0]),
                                   stats[0] / max(n_src, 1), np.inf, it, False, True)
        return _finish(pose, H, stats, it, initial, lam, n_src, max_distance / 3.0, config)
    pose = np.array(initial, dtype=float)
    kernel = max_distance / 3.0  # Geman-McClure scale, as KISS-ICP ties it to the threshold
    H = np.eye(3)
    it = 0
    r = w = None
    for it in range(1, config.max_iterations + 1):
        c, s = np.cos(pose[2]), np.sin(pose[2])
        rx = c * source[:, 0] - s * source[:, 1]
        ry = s * source[:, 0] + c * source[:, 1]
        q = np.column_stack([rx + pose[0], ry + pose[1]])
        d, idx = tree.query(q, k=1, distance_upper_bound=max_distance)
        ok = np.isfinite(d)
        ok[ok] = map_normals[idx[ok], 0] ** 2 + map_normals[idx[ok], 1] ** 2 > 0.5  # map points without a line normal
        if ok.sum() < config.min_correspondences:
            return PlanarICPResult(np.array(initial, float), np.diag([1.0, 1.0, 0.1]), int(ok.sum()),
                                   ok.sum() / max(n_src, 1), np.inf, it, False, True)
        nrm = map_normals[idx[ok]]
        diff = q[ok] - map_points[idx[ok]]
        r = np.sum(nrm * diff, axis=1)
        # d(R p)/d yaw = (-ry, rx)
        J = np.column_stack([nrm[:, 0], nrm[:, 1], -nrm[:, 0] * ry[ok] + nrm[:, 1] * rx[ok]])
        w = kernel ** 2 / (kernel ** 2 + r ** 2) ** 2  # Geman-McClure IRLS weight
        H = (J * w[:, None]).T @ J
        g = (J * w[:, None]).T @ r
        e0 = pose - initial
        e0[2] = wrap(e0[2])
        try:
            dx = -np.linalg.solve(H / s2 + lam + 1e-9 * np.eye(3), g / s2 + lam @ e0)
        except np.linalg.LinAlgError:
            break
        pose[:2] += dx[:2]
        pose[2] = wrap(pose[2] + dx[2])
        if np.linalg.norm(dx) < config.convergence_step:
            break
    inlier = np.abs(r) < kernel
    stats = np.array([len(r), np.sum(w * r ** 2), np.sum(w), inlier.sum(), np.sum(r[inlier] ** 2)])
    return _finish(pose, H, stats, it, initial, lam, n_src, kernel, config)


def _finish(pose, H, stats, it, initial, lam, n_src, kernel, config: PlanarICPConfig) -> PlanarICPResult:
    """Covariance, degeneracy and fit figures of a converged Gauss-Newton; stats = (correspondences,
    sum w r^2, sum w, inliers, sum of the inliers' r^2) of the final linearisation."""
    n_corr, swr2, sw, inl, sr2_inl = stats
    inl = int(inl)
    frac = inl / max(n_src, 1)
    dof = max(n_corr - 3, 1)
    sigma2 = float(swr2 / max(sw, 1e-12) * n_corr / dof)
    # degeneracy: eigen-directions of the translation block too weakly observed
    evals, evecs = np.linalg.eigh(H[:2, :2])
    degenerate = bool(evals[0] < config.degeneracy_ratio * evals[-1])
    Hc = H + lam * sigma2
    degenerate = degenerate and not np.any(lam)  # with a prior the weak direction already follows it
    if degenerate:
        v = evecs[:, 0]
        Hc[:2, :2] += np.outer(v, v) * (sigma2 / config.prediction_sigma_m ** 2)
        # re-anchor the weak direction at the prediction instead of wherever ICP slid to
        shift = float(v @ (pose[:2] - np.asarray(initial)[:2]))
        pose[:2] -= v * shift
    try:
        cov = sigma2 * np.linalg.inv(Hc)
    except np.linalg.LinAlgError:
        cov = np.diag([1.0, 1.0, 0.1])
    if degenerate:
        cov[:2, :2] += np.outer(evecs[:, 0], evecs[:, 0]) * config.prediction_sigma_m ** 2
    failed = frac < config.min_inlier_fraction
    rmse = float(np.sqrt(sr2_inl / inl)) if inl else np.inf
    return PlanarICPResult(pose, cov, inl, frac, rmse, it, degenerate, failed)


def scan_normals(points: np.ndarray, max_gap: float, window: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Normals of a beam-ordered scan from its neighbours +-``window`` beams (PCA), and which are valid.

    A normal is valid when all neighbours in the window lie within ``max_gap`` of each other
    (no range jump), so edges and isolated returns carry no line direction.
    """
    n = len(points)
    valid = np.zeros(n, dtype=bool)
    normals = np.zeros((n, 2))
    if n < 2 * window + 1:
        return normals, valid
    from numpy.lib.stride_tricks import sliding_window_view

    win = sliding_window_view(points, (2 * window + 1, 2))[:, 0]  # (n - 2w, 2w+1, 2)
    steps = np.linalg.norm(np.diff(win, axis=1), axis=2).max(axis=1)
    mean = win.mean(axis=1, keepdims=True)
    cen = win - mean
    cxx = np.sum(cen[..., 0] ** 2, axis=1)
    cyy = np.sum(cen[..., 1] ** 2, axis=1)
    cxy = np.sum(cen[..., 0] * cen[..., 1], axis=1)
    # smallest-eigenvalue eigenvector of [[cxx, cxy], [cxy, cyy]] (closed form: line angle)
    ang = 0.5 * np.arctan2(2 * cxy, cxx - cyy)
    nx, ny = -np.sin(ang), np.cos(ang)
    tr = cxx + cyy
    lam_small = 0.5 * (tr - np.sqrt((cxx - cyy) ** 2 + 4 * cxy ** 2))
    linear = lam_small < 0.05 * np.maximum(tr, 1e-12)  # the window is close to a line
    ok = (steps < max_gap) & linear
    normals[window:n - window] = np.column_stack([nx, ny])
    valid[window:n - window] = ok
    return normals, valid


def knn_normals(points: np.ndarray, tree, k: int, radius: float,
                max_flatness: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Normals of 2D points from the PCA of their ``k`` nearest neighbours within ``radius``.

    ``tree`` is a scipy cKDTree or a PointGrid2D. Valid where at least 3 neighbours exist and the neighbourhood is line-like (smaller eigenvalue below
    ``max_flatness`` times the larger).
    """
    from mapfuse.mapping.planar.grid import PointGrid2D

    if isinstance(tree, PointGrid2D):
        idx, d = tree.knn(points, k, radius)
    else:
        d, idx = tree.query(points, k=k, distance_upper_bound=radius)
    have = np.isfinite(d)
    cnt = have.sum(axis=1)
    idx = np.where(have, idx, 0)
    nb = tree.data[idx]  # (N, k, 2); missing neighbours masked by weight 0
    wgt = have.astype(float)
    mean = (nb * wgt[..., None]).sum(axis=1) / np.maximum(cnt, 1)[:, None]
    cen = (nb - mean[:, None, :]) * wgt[..., None]
    cxx = np.sum(cen[..., 0] ** 2, axis=1)
    cyy = np.sum(cen[..., 1] ** 2, axis=1)
    cxy = np.sum(cen[..., 0] * cen[..., 1], axis=1)
    ang = 0.5 * np.arctan2(2 * cxy, cxx - cyy)
    tr = cxx + cyy
    disc = np.sqrt((cxx - cyy) ** 2 + 4 * cxy ** 2)
    lam_small, lam_big = 0.5 * (tr - disc), 0.5 * (tr + disc)
    valid = (cnt >= 3) & (lam_small <= max_flatness * np.maximum(lam_big, 1e-12))
    return np.column_stack([-np.sin(ang), np.cos(ang)]), valid
