"""SE(2) poses as (x, y, yaw) arrays: compose, invert-compose, wrap angles, lift to SE(3)."""

from __future__ import annotations

import numpy as np


def pose_matrix(p: np.ndarray) -> np.ndarray:
    c, s = np.cos(p[2]), np.sin(p[2])
    return np.array([[c, -s, p[0]], [s, c, p[1]], [0.0, 0.0, 1.0]])


def matrix_pose(T: np.ndarray) -> np.ndarray:
    return np.array([T[0, 2], T[1, 2], np.arctan2(T[1, 0], T[0, 0])])


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a (+) b for (x, y, yaw) poses."""
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap(a[2] + b[2])])


def between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a^-1 (+) b: pose b in the frame of a."""
    c, s = np.cos(a[2]), np.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy, wrap(b[2] - a[2])])


def wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def planar_to_se3(poses: np.ndarray) -> np.ndarray:
    """(N, 3) x, y, yaw -> (N, 4, 4) poses in the z = 0 plane."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    T = np.tile(np.eye(4), (len(poses), 1, 1))
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
    T[:, 0, 3], T[:, 1, 3] = poses[:, 0], poses[:, 1]
    return T
