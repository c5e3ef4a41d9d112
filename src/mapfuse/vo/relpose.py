"""Relative pose of two images: bucketed ORB, Hamming matching with ratio and mutual checks, KLT sub-pixel
refinement of the matches, essential vs homography; with the first image's stereo partner, the metric step
by PnP on SGBM-triangulated points."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.errors import InputError, RegistrationError
from mapfuse.sensors.calibration import StereoCalibration
from mapfuse.sensors.stereo import rectify_pair, sgbm_disparity
from mapfuse.vo.config import VOConfig
from mapfuse.vo.features import match_hamming, orb_bucketed, refine_matches_klt, to_gray
from mapfuse.vo.twoview import relative_pose, rotation_sigma_deg


@dataclass
class RelPoseResult:
    """T_b_a maps points of camera a into camera b. Without stereo the translation is a unit direction."""

    T_b_a: np.ndarray
    metric: bool
    model: str
    matches: int
    inliers: int
    score_ratio_h: float
    rotation_sigma_deg: np.ndarray | None = None  # first-order sigma about camera b's x, y, z (two-view)

    def to_dict(self) -> dict:
        R, t = self.T_b_a[:3, :3], self.T_b_a[:3, 3]
        n = float(np.linalg.norm(t))
        return {"T_b_a": self.T_b_a.tolist(), "rotation_deg": float(np.degrees(np.linalg.norm(tf.so3_log(R)))),
                "rotation_vector_deg": np.degrees(tf.so3_log(R)).tolist(),
                "translation_direction": (t / n if n > 0 else t).tolist(),
                "translation_m": t.tolist() if self.metric else None, "metric": self.metric, "model": self.model,
                "matches": self.matches, "inliers": self.inliers, "score_ratio_h": self.score_ratio_h,
                "rotation_sigma_deg": None if self.rotation_sigma_deg is None else self.rotation_sigma_deg.tolist()}


def _check(img_a: np.ndarray, img_b: np.ndarray, calib: StereoCalibration) -> None:
    if img_a.shape[:2] != img_b.shape[:2]:
        raise InputError(f"image sizes differ: {img_a.shape[1]}x{img_a.shape[0]} vs {img_b.shape[1]}x{img_b.shape[0]}")
    w, h = calib.left.size
    if w and h and (img_a.shape[1], img_a.shape[0]) != (w, h):
        raise InputError(f"images are {img_a.shape[1]}x{img_a.shape[0]} but the calibration is for {w}x{h}")


def _undistort_pts(pts: np.ndarray, calib: StereoCalibration) -> np.ndarray:
    if calib.rectified or not np.any(calib.left.dist):
        return pts.astype(np.float64)
    K = calib.left.K
    return cv2.undistortPoints(pts.reshape(-1, 1, 2).astype(np.float64), K, calib.left.dist, P=K).reshape(-1, 2)


def matched_points(gray_a: np.ndarray, gray_b: np.ndarray, cfg: VOConfig) -> tuple[np.ndarray, np.ndarray, int]:
    """Matched pixel positions (uv_a, uv_b) of two grey images and the number of descriptor matches:
    bucketed ORB, Hamming ratio + mutual checks, then (by default) KLT sub-pixel refinement in b."""
    pa, da = orb_bucketed(gray_a, cfg.features)
    pb, db = orb_bucketed(gray_b, cfg.features)
    m = match_hamming(da, db, cfg.features.ratio)
    ua, ub = pa[m[:, 0]].astype(np.float64), pb[m[:, 1]].astype(np.float64)
    if cfg.features.refine_matches and len(m):
        ub, ok = refine_matches_klt(gray_a, gray_b, ua, ub, cfg.features)
        ua, ub = ua[ok], ub[ok]
    return ua, ub, len(m)


def relpose_pair(img_a: np.ndarray, img_b: np.ndarray, calib: StereoCalibration,
                 config: VOConfig | None = None) -> RelPoseResult:
    cfg = config or VOConfig()
    a, b = to_gray(img_a), to_gray(img_b)
    _check(a, b, calib)
    ua, ub, n_matches = matched_points(a, b, cfg)
    if len(ua) < cfg.two_view.min_inliers:
        raise RegistrationError(f"only {len(ua)} feature matches between the images; need {cfg.two_view.min_inliers}")
    ua, ub = _undistort_pts(ua, calib), _undistort_pts(ub, calib)
    tv = relative_pose(ua, ub, calib.left.K, cfg.two_view, cfg.triangulation)
    sigma = rotation_sigma_deg(calib.left.K, tv.T_b_a, ua[tv.inliers], ub[tv.inliers]) \
        if tv.model == "essential" else None
    return RelPoseResult(tv.T_b_a, False, tv.model, n_matches, tv.inlier_count, tv.score_ratio_h, sigma)


def relpose_stereo(left_a: np.ndarray, right_a: np.ndarray, img_b: np.ndarray, calib: StereoCalibration,
                   config: VOConfig | None = None) -> RelPoseResult:
    """Metric T_b_a: ORB points of the rectified left image a with SGBM depth, matched into b, PnP RANSAC."""
    cfg = config or VOConfig()
    la, ra, b = to_gray(left_a), to_gray(right_a), to_gray(img_b)
    _check(la, b, calib)
    l_r, r_r, Q, P1, R1 = rectify_pair(la, ra, calib, return_rotation=True)
    b_r = rectify_pair(b, b, calib)[0]  # same remap for the left camera (b's right image is not needed)
    K = P1[:3, :3]
    disp = sgbm_disparity(l_r, r_r)
    ua, ub, n_matches = matched_points(l_r, b_r, cfg)
    px = np.clip(np.round(ua).astype(int), 0, [l_r.shape[1] - 1, l_r.shape[0] - 1])
    d = disp[px[:, 1], px[:, 0]]
    ok = np.isfinite(d) & (d >= cfg.stereo.min_disparity_px)
    if ok.sum() < cfg.tracking.min_pnp_inliers:
        raise RegistrationError(f"only {int(ok.sum())} matches with a stereo depth; need {cfg.tracking.min_pnp_inliers}")
    baseline = 1.0 / abs(Q[3, 2])
    uv, z = ua[ok], K[0, 0] * baseline / d[ok]
    X = np.column_stack([(uv[:, 0] - K[0, 2]) * z / K[0, 0], (uv[:, 1] - K[1, 2]) * z / K[1, 1], z])
    ub = ub[ok]
    good, rvec, tvec, inl = cv2.solvePnPRansac(X, ub, K, None, iterationsCount=200,
                                               reprojectionError=cfg.tracking.pnp_reprojection_px,
                                               confidence=0.999, flags=cv2.SOLVEPNP_SQPNP)
    if not good or inl is None or len(inl) < cfg.tracking.min_pnp_inliers:
        raise RegistrationError("PnP found no consistent pose for the stereo points")
    inl = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(X[inl], ub[inl], K, None, rvec, tvec)
    T_rect = tf.make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel())
    S = tf.make_transform(R1)
    return RelPoseResult(tf.invert(S) @ T_rect @ S, True, "stereo-pnp", n_matches, len(inl), float("nan"))
