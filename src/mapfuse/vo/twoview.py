"""Two-view geometry: essential matrix vs homography model selection (ORB-SLAM's score ratio), relative
pose (R, t direction) and triangulation with cheirality, parallax and reprojection checks."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mapfuse.core.errors import RegistrationError
from mapfuse.vo.config import TriangulationConfig, TwoViewConfig

CHI2_1DOF = 3.841  # 95 % for an error with one degree of freedom (distance to an epipolar line)
CHI2_2DOF = 5.991  # 95 % for a 2-D transfer error


@dataclass
class TwoViewResult:
    """T_b_a maps points of camera a into camera b; the translation has unit length (direction only)."""

    T_b_a: np.ndarray
    model: str  # "essential" | "homography"
    inliers: np.ndarray  # bool mask over the input correspondences
    score_ratio_h: float  # S_H / (S_H + S_E)
    points_a: np.ndarray  # triangulated inliers in camera a's frame (unit baseline)
    point_mask: np.ndarray  # which correspondences gave a good 3-D point

    @property
    def inlier_count(self) -> int:
        return int(self.inliers.sum())


def _homography_score(H: np.ndarray, a: np.ndarray, b: np.ndarray, sigma: float) -> tuple[float, np.ndarray]:
    def transfer(M, p):
        q = np.column_stack([p, np.ones(len(p))]) @ M.T
        return q[:, :2] / q[:, 2:3]

    e1 = np.sum((b - transfer(H, a)) ** 2, axis=1) / sigma ** 2
    e2 = np.sum((a - transfer(np.linalg.inv(H), b)) ** 2, axis=1) / sigma ** 2
    s = np.where(e1 < CHI2_2DOF, CHI2_2DOF - e1, 0) + np.where(e2 < CHI2_2DOF, CHI2_2DOF - e2, 0)
    return float(s.sum()), (e1 < CHI2_2DOF) & (e2 < CHI2_2DOF)


def _fundamental_score(F: np.ndarray, a: np.ndarray, b: np.ndarray, sigma: float) -> tuple[float, np.ndarray]:
    ah, bh = np.column_stack([a, np.ones(len(a))]), np.column_stack([b, np.ones(len(b))])
    l2 = ah @ F.T  # epipolar lines in image b
    l1 = bh @ F  # and in image a
    num = np.sum(bh * l2, axis=1) ** 2
    e1 = num / (l2[:, 0] ** 2 + l2[:, 1] ** 2) / sigma ** 2
    e2 = num / (l1[:, 0] ** 2 + l1[:, 1] ** 2) / sigma ** 2
    # scored with the 2-DOF constant so the two models' scores compare (ORB-SLAM's convention)
    s = np.where(e1 < CHI2_1DOF, CHI2_2DOF - e1, 0) + np.where(e2 < CHI2_1DOF, CHI2_2DOF - e2, 0)
    return float(s.sum()), (e1 < CHI2_1DOF) & (e2 < CHI2_1DOF)


def triangulate(K: np.ndarray, T_a_w: np.ndarray, T_b_w: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray,
                cfg: TriangulationConfig) -> tuple[np.ndarray, np.ndarray]:
    """World points from two views and a mask of those in front of both cameras, with enough parallax and
    reprojection errors under the limit in both images."""
    if len(uv_a) == 0:
        return np.empty((0, 3)), np.zeros(0, bool)
    Pa, Pb = K @ T_a_w[:3], K @ T_b_w[:3]
    X = cv2.triangulatePoints(Pa, Pb, uv_a.T.astype(np.float64), uv_b.T.astype(np.float64))
    w = X[3]
    ok = np.abs(w) > 1e-12
    X = (X[:3] / np.where(ok, w, 1.0)).T
    ok &= np.all(np.isfinite(X), axis=1)
    ca = X @ T_a_w[:3, :3].T + T_a_w[:3, 3]
    cb = X @ T_b_w[:3, :3].T + T_b_w[:3, 3]
    ok &= (ca[:, 2] > 0) & (cb[:, 2] > 0)
    center_a = -T_a_w[:3, :3].T @ T_a_w[:3, 3]
    center_b = -T_b_w[:3, :3].T @ T_b_w[:3, 3]
    ra, rb = X - center_a, X - center_b
    cos = np.sum(ra * rb, axis=1) / np.maximum(np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1), 1e-12)
    ok &= cos < np.cos(np.radians(cfg.min_parallax_deg))
    baseline = np.linalg.norm(center_a - center_b)
    ok &= np.linalg.norm(ra, axis=1) < cfg.max_depth_baselines * max(baseline, 1e-12)
    for cam, uv in ((ca, uv_a), (cb, uv_b)):
        z = np.where(np.abs(cam[:, 2]) > 1e-12, cam[:, 2], 1e-12)
        proj = (cam[:, :2] / z[:, None]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        ok &= np.linalg.norm(proj - uv, axis=1) < cfg.max_reprojection_px
    return X, ok


def relative_pose(uv_a: np.ndarray, uv_b: np.ndarray, K: np.ndarray, cfg: TwoViewConfig | None = None,
                  tri: TriangulationConfig | None = None) -> TwoViewResult:
    """Relative pose from correspondences: essential matrix and homography both estimated with RANSAC,
    the model chosen by R_H = S_H / (S_H + S_E); (R, t) from the model's decomposition with the most
    points triangulated in front of both cameras."""
    cfg = cfg or TwoViewConfig()
    tri = tri or TriangulationConfig()
    a, b = np.asarray(uv_a, np.float64), np.asarray(uv_b, np.float64)
    if len(a) < max(8, cfg.min_inliers):
        raise RegistrationError(f"only {len(a)} correspondences; need at least {max(8, cfg.min_inliers)}")
    E, mask_e = cv2.findEssentialMat(a, b, K, cv2.RANSAC, cfg.confidence, cfg.ransac_px)
    H, mask_h = cv2.findHomography(a, b, cv2.RANSAC, 2.0 * cfg.ransac_px, confidence=cfg.confidence)
    if E is None or E.shape != (3, 3):
        raise RegistrationError("no essential matrix found (degenerate correspondences)")
    Kinv = np.linalg.inv(K)
    F = Kinv.T @ E @ Kinv
    s_e, in_e = _fundamental_score(F, a, b, cfg.ransac_px)
    s_h, in_h = (0.0, np.zeros(len(a), bool)) if H is None else _homography_score(H, a, b, cfg.ransac_px)
    r_h = s_h / max(s_h + s_e, 1e-12)
    candidates = []
    if r_h > cfg.homography_ratio and H is not None:
        _, Rs, ts, _ = cv2.decomposeHomographyMat(H, K)
        candidates = [("homography", R, t.ravel(), in_h) for R, t in zip(Rs, ts)]
    else:
        R1, R2, t = cv2.decomposeEssentialMat(E)
        t = t.ravel()
        candidates = [("essential", R, s * t, in_e) for R in (R1, R2) for s in (1, -1)]
    best = None
    for model, R, t, inl in candidates:
        n = np.linalg.norm(t)
        if n < 1e-12:
            continue
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t / n
        X, ok = triangulate(K, np.eye(4), T, a, b, tri)
        ok &= inl
        if best is None or ok.sum() > best[0]:
            best = (int(ok.sum()), model, T, inl, X, ok)
    if best is None or best[0] < 8:
        raise RegistrationError("no decomposition puts enough points in front of both cameras "
                                "(too little parallax or a pure rotation)")
    n_good, model, T, inl, X, ok = best
    if inl.sum() < cfg.min_inliers:
        raise RegistrationError(f"only {int(inl.sum())} inliers for the {model} model; need {cfg.min_inliers}")
    if model == "essential":  # refine (R, t) on the essential inliers with OpenCV's cheirality check
        _, R, t, _ = cv2.recoverPose(E, a[inl], b[inl], K)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t.ravel() / np.linalg.norm(t)
        X, ok = triangulate(K, np.eye(4), T, a, b, tri)
        ok &= inl
    if cfg.refine:
        T = refine_two_view(K, T, a[inl], b[inl], tri)
        X, ok = triangulate(K, np.eye(4), T, a, b, tri)
        ok &= inl
    return TwoViewResult(T, model, inl, float(r_h), X, ok)


def refine_two_view(K: np.ndarray, T_b_a: np.ndarray, a: np.ndarray, b: np.ndarray,
                    tri: TriangulationConfig) -> np.ndarray:
    """Gold-standard refinement: bundle adjustment of camera b and the inlier points (camera a fixed),
    distant points included (they fix the rotation); the translation is put back to unit length."""
    from dataclasses import replace

    from mapfuse.vo.bundle import bundle_adjust
    from mapfuse.vo.config import BundleConfig

    loose = replace(tri, min_parallax_deg=0.0, max_depth_baselines=1e4, max_reprojection_px=4 * tri.max_reprojection_px)
    X, ok = triangulate(K, np.eye(4), T_b_a, a, b, loose)
    if ok.sum() < 8:
        return T_b_a
    n = int(ok.sum())
    cam = np.concatenate([np.zeros(n, int), np.ones(n, int)])
    pt = np.concatenate([np.arange(n), np.arange(n)])
    uv = np.vstack([a[ok], b[ok]])
    res = bundle_adjust(np.array([np.eye(4), T_b_a]), X[ok], cam, pt, uv, K, np.array([True, False]),
                        BundleConfig(iterations=20, huber_px=1.0))
    T = res.poses[1].copy()
    nt = np.linalg.norm(T[:3, 3])
    if not np.isfinite(nt) or nt < 1e-12:
        return T_b_a
    T[:3, 3] /= nt
    return T


def sampson_residuals(K: np.ndarray, T_b_a: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Signed Sampson distances [px] of the correspondences to the epipolar geometry of T_b_a."""
    t = T_b_a[:3, 3]
    E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ T_b_a[:3, :3]
    Kinv = np.linalg.inv(K)
    F = Kinv.T @ E @ Kinv
    ah, bh = np.column_stack([a, np.ones(len(a))]), np.column_stack([b, np.ones(len(b))])
    Fa, Ftb = ah @ F.T, bh @ F
    return np.sum(bh * Fa, axis=1) / np.sqrt(Fa[:, 0] ** 2 + Fa[:, 1] ** 2 + Ftb[:, 0] ** 2 + Ftb[:, 1] ** 2)


def rotation_sigma_deg(K: np.ndarray, T_b_a: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """First-order standard deviation [deg] of the rotation about camera b's x, y, z axes, from the Sampson
    residuals of the inliers over the 5 degrees of freedom (rotation, translation direction). A sideways
    baseline shows here: its yaw is several times less constrained than the other two axes."""
    from mapfuse.core import transforms as tf

    if len(a) < 6:
        return np.full(3, np.nan)
    t = T_b_a[:3, 3] / np.linalg.norm(T_b_a[:3, 3])
    tangent = np.linalg.svd(t.reshape(1, 3))[2][1:]  # two directions orthogonal to t

    def moved(x):
        T = np.eye(4)
        T[:3, :3] = tf.so3_exp(x[:3]) @ T_b_a[:3, :3]
        tn = t + tangent.T @ x[3:]
        T[:3, 3] = tn / np.linalg.norm(tn)
        return T

    r0 = sampson_residuals(K, T_b_a, a, b)
    h = 1e-6
    J = np.column_stack([(sampson_residuals(K, moved(np.eye(5)[k] * h), a, b) - r0) / h for k in range(5)])
    s2 = float(np.sum(r0 ** 2) / (len(r0) - 5))
    try:
        cov = s2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return np.full(3, np.inf)
    return np.degrees(np.sqrt(np.clip(np.diag(cov)[:3], 0, None)))
