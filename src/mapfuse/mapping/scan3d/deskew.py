"""Per-scan motion compensation (deskewing) under the constant-velocity model, as KISS-ICP does.

A spinning LiDAR takes its points over one sweep while it moves; each point is moved by the fraction
of the last inter-scan motion that had passed when it was taken, relative to the sweep's middle (the
pose the registration estimates). Stamps come from the scan (per-point times) or, for formats without
them (KITTI .bin), from each beam's azimuth.
"""

from __future__ import annotations

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.errors import InputError

DESKEW_MODES = ("auto", "azimuth", "none")


def normalized_stamps(points: np.ndarray, timestamps: np.ndarray | None, mode: str) -> np.ndarray | None:
    """Per-point sweep fractions in [0, 1], or None when the scan is taken as instantaneous."""
    if mode not in DESKEW_MODES:
        raise InputError(f"unknown deskew mode {mode!r}; known: {', '.join(DESKEW_MODES)}")
    if mode == "none":
        return None
    if mode == "auto":
        if timestamps is None:
            return None
        t = np.asarray(timestamps, float)
        span = t.max() - t.min()
        if not np.isfinite(span) or span <= 0:
            return None  # one stamp per scan (a bag's message time): nothing to compensate
        return (t - t.min()) / span
    # azimuth: a clockwise sweep seen from above (Velodyne heads such as KITTI's HDL-64 turn clockwise;
    # KISS-ICP's KITTI loader uses the same -atan2), starting behind the sensor
    az = -np.arctan2(points[:, 1], points[:, 0])
    return 0.5 * (az / np.pi + 1.0)


def deskew(points: np.ndarray, stamps: np.ndarray | None, delta: np.ndarray) -> np.ndarray:
    """Points moved to the sweep's middle with the motion ``delta`` (T_prev_current over one sweep)."""
    if stamps is None:
        return points
    _, R, t = tf.sim3_decompose(delta)
    w, v = tf.so3_log(R), t
    if np.linalg.norm(w) < 1e-12 and np.linalg.norm(v) < 1e-12:
        return points
    # first-order screw per point: R(s w) p + s t, with s the offset from the sweep's middle
    s = (np.asarray(stamps, float) - 0.5)[:, None]
    theta = np.linalg.norm(w)
    if theta < 1e-9:
        return points + s * v
    k = w / theta
    a = s * theta  # per-point rotation angle about k (Rodrigues, vectorised)
    cos, sin = np.cos(a), np.sin(a)
    kxp = np.cross(k, points)
    kdp = (points @ k)[:, None]
    rotated = points * cos + kxp * sin + k[None, :] * kdp * (1.0 - cos)
    return rotated + s * v
