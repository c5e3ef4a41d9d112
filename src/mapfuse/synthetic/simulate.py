"""Sensor simulation on a known environment: what a sensor at a pose sees, monocular-SLAM-like maps
(sparse, noisy, own frame, unknown scale) and drifting trajectories. Used by the demo and by tests that
build geo-referencing cases from real scans."""

from __future__ import annotations

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.cloud import PointCloud
from mapfuse.core.trajectory import Trajectory


def look_rotation(forward: np.ndarray, up_hint: np.ndarray | None = None) -> np.ndarray:
    """Camera-to-world rotation with camera z = forward, x = right, y = down (OpenCV convention)."""
    up_hint = np.array([0.0, 0.0, 1.0]) if up_hint is None else np.asarray(up_hint, float)
    z = np.asarray(forward, float)
    z = z / np.linalg.norm(z)
    x = np.cross(z, up_hint)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def visible_points(env: PointCloud, T_world_sensor: np.ndarray, max_range: float, fov_deg: tuple[float, float],
                   angular_res_deg: float = 0.3, min_range: float = 0.3) -> np.ndarray:
    """Indices of environment points a pinhole-like sensor sees: in range and field of view, facing it,
    and the closest in their angular cell (a z-buffer, so hidden surfaces stay hidden)."""
    c = T_world_sensor[:3, 3]
    R = T_world_sensor[:3, :3]
    local = (env.points - c) @ R  # sensor frame, z forward
    r = np.linalg.norm(local, axis=1)
    z = local[:, 2]
    ok = (r > min_range) & (r < max_range) & (z > 0)
    hx = np.degrees(np.arctan2(local[:, 0], np.maximum(z, 1e-9)))
    hy = np.degrees(np.arctan2(local[:, 1], np.maximum(z, 1e-9)))
    ok &= (np.abs(hx) < fov_deg[0] / 2) & (np.abs(hy) < fov_deg[1] / 2)
    if env.normals is not None:
        ok &= np.einsum("ij,ij->i", env.normals, c - env.points) > 0
    idx = np.nonzero(ok)[0]
    if len(idx) == 0:
        return idx
    bx = np.floor(hx[idx] / angular_res_deg).astype(np.int64)
    by = np.floor(hy[idx] / angular_res_deg).astype(np.int64)
    cell = (bx - bx.min()) * (by.max() - by.min() + 1) + (by - by.min())
    order = np.lexsort((r[idx], cell))
    first = np.concatenate([[True], np.diff(cell[order]) != 0])
    return idx[order[first]]


def scan_along(env: PointCloud, poses: np.ndarray, max_range: float, fov_deg, angular_res_deg: float,
               noise: float, rng: np.random.Generator) -> PointCloud:
    """Union of what the sensor sees from every pose, with Gaussian range-like noise."""
    seen = np.unique(np.concatenate([visible_points(env, T, max_range, fov_deg, angular_res_deg) for T in poses]))
    sub = env.select(seen)
    pts = sub.points + rng.normal(scale=noise, size=sub.points.shape)
    return PointCloud(pts, colors=sub.colors)


def drifting(traj: Trajectory, sigma_per_sqrt_m: float, rng: np.random.Generator) -> Trajectory:
    """Trajectory with a random-walk position drift that grows with the distance travelled."""
    steps = np.linalg.norm(np.diff(traj.positions, axis=0), axis=1)
    incr = rng.normal(size=(len(steps), 3)) * (sigma_per_sqrt_m * np.sqrt(np.maximum(steps, 1e-12)))[:, None]
    drift = np.vstack([np.zeros(3), np.cumsum(incr, axis=0)])
    poses = traj.poses.copy()
    poses[:, :3, 3] += drift
    return Trajectory(traj.timestamps.copy(), poses)


def monocular_map(seen: PointCloud, T_slam_world: np.ndarray, max_points: int, noise: float,
                  outlier_fraction: float, rng: np.random.Generator) -> PointCloud:
    """Sparse, noisy map in the SLAM frame (its own origin, rotation and scale), with outliers."""
    n = min(max_points, len(seen))
    pick = rng.choice(len(seen), n, replace=False)
    pts = seen.points[pick] + rng.normal(scale=noise, size=(n, 3))
    n_out = int(outlier_fraction * n)
    if n_out:
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        pts[rng.choice(n, n_out, replace=False)] = rng.uniform(lo, hi, size=(n_out, 3))
    colors = seen.colors[pick] if seen.colors is not None else None
    return PointCloud(tf.apply(T_slam_world, pts), colors=colors)


def random_similarity(rng: np.random.Generator, max_angle_rad: float, max_translation: float,
                      scale_range: tuple[float, float]) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R = tf.so3_exp(axis * rng.uniform(0, max_angle_rad))
    s = float(np.exp(rng.uniform(np.log(scale_range[0]), np.log(scale_range[1]))))
    return tf.make_transform(R, rng.uniform(-max_translation, max_translation, 3), scale=s)
