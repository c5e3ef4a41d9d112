"""Scan sequences cut from real geometry along a path, for the 3D mapping tests and benchmarks.

No real 3D LiDAR sequence with ground truth ships with the test data; a virtual sensor moved along a
known path through a real scanned environment (the outdoor LiDAR pair fused in one frame) sees the
real surfaces within its range. Each scan draws its own random subset of the points in range, so
consecutive scans do not share identical points; the cut poses are the ground truth.
"""

from __future__ import annotations

import numpy as np

from mapfuse.core import transforms as tf


def loop_path(n: int, radius: float, turns: float = 1.0, height: float = 0.0, center=(0.0, 0.0)) -> np.ndarray:
    """(n, 4, 4) T_world_sensor on a circle, heading along the tangent (x forward, z up)."""
    a = np.linspace(0.0, 2 * np.pi * turns, n, endpoint=False)
    out = np.empty((n, 4, 4))
    for i, ang in enumerate(a):
        p = np.array([center[0] + radius * np.cos(ang), center[1] + radius * np.sin(ang), height])
        out[i] = tf.make_transform(tf.euler_zyx_to_matrix(0.0, 0.0, ang + np.pi / 2), p)
    return out


def cut_scans(environment: np.ndarray, poses: np.ndarray, max_range: float, points_per_scan: int,
              seed: int = 0) -> list[np.ndarray]:
    """The environment points within ``max_range`` of each pose, in the sensor frame, subsampled."""
    rng = np.random.default_rng(seed)
    scans = []
    for T in poses:
        local = tf.apply(tf.invert(T), environment)
        inside = np.flatnonzero(np.linalg.norm(local, axis=1) <= max_range)
        if len(inside) > points_per_scan:
            inside = rng.choice(inside, points_per_scan, replace=False)
        scans.append(local[np.sort(inside)])
    return scans
