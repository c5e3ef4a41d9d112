"""Depth image to point cloud with a pinhole model (RGB-D)."""

from __future__ import annotations

import numpy as np

from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import InputError


def depth_to_cloud(depth: np.ndarray, K: np.ndarray, depth_scale: float = 1000.0, color: np.ndarray | None = None,
                   min_depth: float = 0.0, max_depth: float = np.inf, stride: int = 1) -> PointCloud:
    """Back-project every valid pixel: z = depth / depth_scale, x = (u - cx) z / fx, y = (v - cy) z / fy.
    ``color`` is an RGB (or BGR from OpenCV: pass it converted) image of the same size."""
    d = np.asarray(depth)
    if d.ndim != 2 or d.size == 0:
        raise InputError(f"depth image must be 2-D and non-empty, got shape {d.shape}")
    if color is not None and color.shape[:2] != d.shape:
        raise InputError(f"colour image {color.shape[:2]} and depth image {d.shape} differ in size")
    z = d[::stride, ::stride].astype(np.float64) / depth_scale
    v, u = np.mgrid[0:d.shape[0]:stride, 0:d.shape[1]:stride]
    ok = (z > max(min_depth, 0.0)) & (z <= max_depth) & np.isfinite(z)
    if not ok.any():
        raise InputError("depth image has no valid pixel in range")
    K = np.asarray(K, float)
    zz = z[ok]
    x = (u[ok] - K[0, 2]) * zz / K[0, 0]
    y = (v[ok] - K[1, 2]) * zz / K[1, 1]
    colors = None
    if color is not None:
        colors = color[::stride, ::stride][ok].astype(float) / 255.0
    return PointCloud(np.column_stack([x, y, zz]), colors=colors)
