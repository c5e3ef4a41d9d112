"""Stereo to point cloud (UAV obstacle-map thesis, corner-recovery paper): rectification from a calibration,
semi-global matching (OpenCV SGBM) restricted to the disparity band of a depth range (Z = B f / d), an
image scale factor, Q-matrix reprojection and the optional altitude stripe."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import InputError
from mapfuse.sensors.calibration import StereoCalibration


@dataclass
class SGBMConfig:
    """Tuned defaults (see tests/sensors/test_sensors.py for the Aloe numbers against OpenCV's defaults)."""

    block_size: int = 5
    min_disparity: int = 0
    num_disparities: int = 128  # rounded up to a multiple of 16
    uniqueness_ratio: int = 10
    speckle_window: int = 100
    speckle_range: int = 2
    disp12_max_diff: int = 1
    pre_filter_cap: int = 63
    mode: str = "3way"  # sgbm | hh | 3way (3way: the quality of hh at a seventh of its time on Aloe)
    p1_factor: int = 8  # P1 = factor * channels * block^2
    p2_factor: int = 32


_MODES = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "hh": cv2.STEREO_SGBM_MODE_HH, "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY}


def _gray(img: np.ndarray) -> np.ndarray:
    if img is None or img.size == 0:
        raise InputError("empty stereo image")
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)


def rectify_pair(left: np.ndarray, right: np.ndarray, calib: StereoCalibration, scale: float = 1.0,
                 return_rotation: bool = False):
    """(left_rect, right_rect, Q, P1) with the images optionally resized by ``scale``; with
    ``return_rotation`` also R1, the rotation from the left camera frame to the rectified one."""
    if left.shape[:2] != right.shape[:2]:
        raise InputError(f"image size mismatch: left {left.shape[:2]}, right {right.shape[:2]}")
    h, w = left.shape[:2]
    if calib.left.size[0] and (w, h) != calib.left.size:
        raise InputError(f"images are {w}x{h} but the calibration is for {calib.left.size[0]}x{calib.left.size[1]}")
    if not 0 < scale <= 4:
        raise InputError(f"scale must be in (0, 4], got {scale}")
    K1, K2 = calib.left.K.copy(), calib.right.K.copy()
    if calib.rectified:
        baseline = calib.baseline
        f, cx, cy = K1[0, 0], K1[0, 2], K1[1, 2]
        Q = np.array([[1, 0, 0, -cx], [0, 1, 0, -cy], [0, 0, 0, f], [0, 0, 1.0 / baseline, 0]])
        P1 = np.hstack([K1, np.zeros((3, 1))])
        R1 = np.eye(3)
        l_r, r_r = left, right
    else:
        R = calib.T_right_left[:3, :3].copy()
        T = calib.T_right_left[:3, 3].reshape(3, 1).copy()
        if calib.baseline <= 1e-9:
            raise InputError("the calibration does not give a rectifiable pair (zero baseline)")
        try:
            R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(K1, calib.left.dist, K2, calib.right.dist, (w, h), R, T,
                                                        alpha=0)
        except cv2.error as exc:
            raise InputError(f"the calibration does not give a rectifiable pair ({str(exc).strip().splitlines()[-1]})") from None
        if not np.all(np.isfinite(Q)) or abs(Q[3, 2]) < 1e-12:
            raise InputError("the calibration does not give a rectifiable pair (no horizontal baseline)")
        m1, m2 = _rectify_maps(K1, calib.left.dist, R1, P1, K2, calib.right.dist, R2, P2, (w, h))
        l_r = cv2.remap(left, m1[0], m1[1], cv2.INTER_LINEAR)
        r_r = cv2.remap(right, m2[0], m2[1], cv2.INTER_LINEAR)
    if scale != 1.0:
        size = (max(1, int(round(w * scale))), max(1, int(round(h * scale))))
        l_r = cv2.resize(l_r, size, interpolation=cv2.INTER_AREA)
        r_r = cv2.resize(r_r, size, interpolation=cv2.INTER_AREA)
        # scaled pixels and disparities (u', v', d') = scale x (u, v, d) map back through Q
        Q = Q @ np.diag([1.0 / scale, 1.0 / scale, 1.0 / scale, 1.0])
        P1 = np.diag([scale, scale, 1.0]) @ P1
    if return_rotation:
        return l_r, r_r, Q, P1, R1
    return l_r, r_r, Q, P1


_MAPS_CACHE: dict[bytes, tuple] = {}
_MAPS_CACHE_SIZE = 4


def _rectify_maps(K1, d1, R1, P1, K2, d2, R2, P2, size):
    """Both undistort-rectify maps, kept for the few calibrations in use: a keyframe sequence pays for
    them once instead of per pair (2.5 ms of a 752x480 pair on an idle core)."""
    key = b"".join(np.ascontiguousarray(a, np.float64).tobytes() for a in (K1, d1, R1, P1, K2, d2, R2, P2, size))
    maps = _MAPS_CACHE.get(key)
    if maps is None:
        maps = (cv2.initUndistortRectifyMap(K1, d1, R1, P1, size, cv2.CV_32FC1),
                cv2.initUndistortRectifyMap(K2, d2, R2, P2, size, cv2.CV_32FC1))
        if len(_MAPS_CACHE) >= _MAPS_CACHE_SIZE:
            _MAPS_CACHE.pop(next(iter(_MAPS_CACHE)))
        _MAPS_CACHE[key] = maps
    return maps


def disparity_band(focal_px: float, baseline: float, min_depth: float | None, max_depth: float | None,
                   default: int = 128) -> tuple[int, int]:
    """(min_disparity, num_disparities) for depths in [min_depth, max_depth] via d = B f / Z."""
    d_min = 0 if not max_depth else int(np.floor(baseline * focal_px / max_depth))
    d_max = default if not min_depth else int(np.ceil(baseline * focal_px / min_depth))
    num = max(16, int(np.ceil((d_max - d_min) / 16.0)) * 16)
    return d_min, num


def sgbm_disparity(left: np.ndarray, right: np.ndarray, config: SGBMConfig | None = None) -> np.ndarray:
    """Disparity in pixels (float32), NaN where SGBM found no (unique) match."""
    cfg = config or SGBMConfig()
    lg, rg = _gray(left), _gray(right)
    if lg.shape != rg.shape:
        raise InputError(f"image size mismatch: {lg.shape} vs {rg.shape}")
    if cfg.mode not in _MODES:
        raise InputError(f"unknown SGBM mode {cfg.mode!r}; use one of {', '.join(_MODES)}")
    nd = max(16, int(np.ceil(cfg.num_disparities / 16.0)) * 16)
    bs = cfg.block_size
    sgbm = cv2.StereoSGBM_create(minDisparity=cfg.min_disparity, numDisparities=nd, blockSize=bs,
                                 P1=cfg.p1_factor * bs * bs, P2=cfg.p2_factor * bs * bs,
                                 disp12MaxDiff=cfg.disp12_max_diff, preFilterCap=cfg.pre_filter_cap,
                                 uniquenessRatio=cfg.uniqueness_ratio, speckleWindowSize=cfg.speckle_window,
                                 speckleRange=cfg.speckle_range, mode=_MODES[cfg.mode])
    disp = sgbm.compute(lg, rg).astype(np.float32) / 16.0
    disp[disp < cfg.min_disparity] = np.nan  # OpenCV marks failures with min_disparity - 1
    return disp


def disparity_to_cloud(disp: np.ndarray, Q: np.ndarray, color: np.ndarray | None = None,
                       min_depth: float | None = None, max_depth: float | None = None,
                       stripe: tuple[float, float] | None = None, R_rect_left: np.ndarray | None = None) -> PointCloud:
    """Reproject valid disparities with Q; keep depths in range and, with ``stripe``, heights (camera y,
    pointing down) inside [lo, hi]. With ``R_rect_left`` (OpenCV's R1) the points are rotated back into
    the unrectified left camera frame before the limits apply."""
    valid = np.isfinite(disp) & (disp > 0)
    if not valid.any():
        raise InputError("the disparity map has no valid pixel")
    pts = cv2.reprojectImageTo3D(np.where(valid, disp, 0).astype(np.float32), Q.astype(np.float64))
    # from here on only the valid pixels: the limits below cost O(valid), not O(image)
    rows, cols = np.nonzero(valid)
    pts = pts[rows, cols].astype(np.float64)
    keep = np.all(np.isfinite(pts), axis=1)  # zero disparity reprojects to infinity
    pts[~keep] = 0.0
    if R_rect_left is not None:
        pts = pts @ np.asarray(R_rect_left, float)  # p_left = R1^T p_rect, row vectors
    keep &= np.all(np.isfinite(pts), axis=1)
    z = pts[:, 2]
    if min_depth is not None:
        keep &= z >= min_depth
    if max_depth is not None:
        keep &= z <= max_depth
    if stripe is not None:
        lo, hi = stripe
        keep &= (pts[:, 1] >= lo) & (pts[:, 1] <= hi)
    if not keep.any():
        raise InputError("no point left after the depth band / stripe limits")
    colors = None
    if color is not None:
        c = color if color.ndim == 3 else np.repeat(color[..., None], 3, axis=2)
        colors = c[rows[keep], cols[keep]][:, ::-1].astype(float) / 255.0  # OpenCV images are BGR
    return PointCloud(pts[keep], colors=colors)


def stereo_to_cloud(left: np.ndarray, right: np.ndarray, calib: StereoCalibration, config: SGBMConfig | None = None,
                    min_depth: float | None = None, max_depth: float | None = None, scale: float = 1.0,
                    stripe: tuple[float, float] | None = None) -> tuple[PointCloud, np.ndarray]:
    """Rectify, match and reproject: returns the cloud in the left camera's own frame (the rectifying
    rotation undone, so that left-camera poses apply directly) and the disparity of the rectified pair."""
    l_r, r_r, Q, P1, R1 = rectify_pair(left, right, calib, scale, return_rotation=True)
    cfg = config or SGBMConfig()
    if min_depth or max_depth:
        d0, nd = disparity_band(P1[0, 0], calib.baseline, min_depth, max_depth, cfg.num_disparities)
        from dataclasses import replace

        cfg = replace(cfg, min_disparity=d0, num_disparities=nd)
    disp = sgbm_disparity(l_r, r_r, cfg)
    return disparity_to_cloud(disp, Q, l_r, min_depth, max_depth, stripe, R_rect_left=R1), disp
