"""Depth-image filters (panoramic-camera thesis): range, median decimation, spatial edge-preserving EMA."""

from __future__ import annotations

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from mapfuse.core.errors import InputError


def _check_depth(depth: np.ndarray) -> np.ndarray:
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2 or d.size == 0:
        raise InputError(f"depth image must be a non-empty 2-D array, got shape {d.shape}")
    if not np.any(d > 0):
        raise InputError("depth image has no valid (positive) pixels")
    return d


def depth_range(depth: np.ndarray, min_depth: float = 0.0, max_depth: float = np.inf) -> np.ndarray:
    """Zero (invalid) every pixel outside [min_depth, max_depth]."""
    d = _check_depth(depth).copy()
    d[(d < min_depth) | (d > max_depth)] = 0.0
    return d


def decimate_depth(depth: np.ndarray, kernel: int = 3, stride: int = 3) -> np.ndarray:
    """Median of each kernel x kernel patch (valid pixels only), moved by ``stride``; invalid = 0."""
    d = _check_depth(depth)
    if kernel < 1 or stride < 1:
        raise InputError("decimation kernel and stride must be >= 1")
    if d.shape[0] < kernel or d.shape[1] < kernel:
        raise InputError(f"depth image {d.shape} smaller than the decimation kernel {kernel}")
    win = sliding_window_view(d, (kernel, kernel))[::stride, ::stride]
    patches = win.reshape(win.shape[0], win.shape[1], -1)
    masked = np.where(patches > 0, patches, np.nan)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            out = np.nanmedian(masked, axis=2)
    return np.nan_to_num(out, nan=0.0)


def _ema_pass(img: np.ndarray, alpha: float, delta: float, reverse: bool) -> np.ndarray:
    """Eq. (2.3) along axis 1 for all rows at once: S_t = a Z_t + (1 - a) S_{t-1} unless |Z_t - S_{t-1}|
    exceeds delta (an edge) or either value is invalid, then S_t = Z_t."""
    z = img[:, ::-1] if reverse else img
    s = np.empty_like(z)
    s[:, 0] = z[:, 0]
    for t in range(1, z.shape[1]):  # recursive along the scan; vectorised over rows
        prev, cur = s[:, t - 1], z[:, t]
        smooth = (np.abs(cur - prev) < delta) & (cur > 0) & (prev > 0)
        s[:, t] = np.where(smooth, alpha * cur + (1 - alpha) * prev, cur)
    return s[:, ::-1] if reverse else s


def spatial_edge_preserving(depth: np.ndarray, alpha: float = 0.5, delta: float = 20.0, iterations: int = 1) -> np.ndarray:
    """The 4-pass edge-preserving exponential moving average of the panoramic-camera thesis (as in
    RealSense's spatial filter): left-to-right, right-to-left, top-to-bottom, bottom-to-top, the four results
    averaged per pixel.
    ``delta`` is in the depth image's units (that thesis uses 20 with millimetre depth)."""
    d = _check_depth(depth)
    if not 0 < alpha <= 1:
        raise InputError(f"alpha must be in (0, 1], got {alpha}")
    out = d
    for _ in range(iterations):
        passes = [
            _ema_pass(out, alpha, delta, False),
            _ema_pass(out, alpha, delta, True),
            _ema_pass(out.T, alpha, delta, False).T,
            _ema_pass(out.T, alpha, delta, True).T,
        ]
        out = np.mean(passes, axis=0)
        out[d <= 0] = 0.0  # holes stay holes
    return out
