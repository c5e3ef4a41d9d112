"""3D scans as a 2D laser log: a height band around the sensor projected onto the ground plane, the nearest return
per bearing, so the 2D mapper runs on 3D LiDAR and on depth cameras (config: Projection2DConfig)."""

from __future__ import annotations

import numpy as np

from mapfuse.core.errors import InputError
from mapfuse.mapping.sources.carmen import LaserLog
from mapfuse.mapping.sources.config import Projection2DConfig

# sensor axes -> (forward, left, up)
_AXES = {"lidar": np.eye(3), "camera": np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])}
_FOV_SCANS = 20  # scans that set the bearing span when fov_deg is not given


def band_points(points: np.ndarray, cfg: Projection2DConfig) -> np.ndarray:
    """(M, 2) forward / left coordinates of the points in the height band and the range limits."""
    p = np.asarray(points, float)[:, :3] @ _AXES[cfg.frame].T
    r = np.hypot(p[:, 0], p[:, 1])
    keep = (p[:, 2] >= cfg.band_min) & (p[:, 2] <= cfg.band_max) & (r >= cfg.min_range) & (r <= cfg.max_range)
    return p[keep, :2]


def bearing_span(clouds: list[np.ndarray], cfg: Projection2DConfig) -> tuple[float, int]:
    """(first bearing, number of bins): fov_deg centred ahead, or the span the first scans' returns cover."""
    step = np.deg2rad(cfg.angle_step_deg)
    if cfg.fov_deg is not None:
        half = np.deg2rad(cfg.fov_deg) / 2
    else:
        b = np.concatenate([np.arctan2(q[:, 1], q[:, 0]) for q in (band_points(c, cfg) for c in clouds)] or [[]])
        if len(b) == 0:
            raise InputError("no point of the first scans lies in the height band "
                             f"[{cfg.band_min:g}, {cfg.band_max:g}] m; set projection2d.band_min / band_max")
        # a symmetric span: the 2D mapper's scans run from -fov/2 to +fov/2 (beyond 350 deg, the full circle)
        half = float(np.max(np.abs(b))) + step / 2
        if half > np.deg2rad(175):
            half = np.pi
    n = int(round(2 * half / step))
    return -n * step / 2, n


def project_scan(points: np.ndarray, cfg: Projection2DConfig, start: float, n: int) -> np.ndarray:
    """(n,) the nearest range per bearing bin from ``start`` in steps of angle_step_deg; 0 where no return."""
    q = band_points(points, cfg)
    step = np.deg2rad(cfg.angle_step_deg)
    k = np.floor((np.arctan2(q[:, 1], q[:, 0]) - start) / step).astype(np.int64)
    if n * step >= 2 * np.pi - 1e-9:
        k %= n  # the full circle: the last bin meets the first
    inside = (k >= 0) & (k < n)
    ranges = np.full(n, np.inf)
    np.minimum.at(ranges, k[inside], np.hypot(q[inside, 0], q[inside, 1]))
    ranges[~np.isfinite(ranges)] = 0.0
    return ranges


def projected_log(clouds, stamps: np.ndarray, cfg: Projection2DConfig, source: str) -> LaserLog:
    """The whole sequence as a LaserLog without wheel odometry: every cloud projected (read once, in order).

    ``clouds`` yields (cloud, error) as the sequence readers do; an unreadable scan is refused, naming it."""
    head, ranges = [], []
    start = n = None
    for i, (cloud, error) in enumerate(clouds):
        if cloud is None:
            raise InputError(f"{source}: scan {i}: {error}")
        pts = cloud.points
        if start is None:
            head.append(pts)
            if len(head) < min(_FOV_SCANS, len(stamps)):
                continue
            start, n = bearing_span(head, cfg)
            ranges.extend(project_scan(h, cfg, start, n) for h in head)
            continue
        ranges.append(project_scan(pts, cfg, start, n))
    if start is None:  # fewer clouds than stamps: the sequence ended early
        raise InputError(f"{source}: {len(head)} clouds for {len(stamps)} stamps")
    R = np.vstack(ranges)
    if len(R) != len(stamps):
        raise InputError(f"{source}: {len(R)} clouds for {len(stamps)} stamps")
    empty = int(np.sum(~(R > 0).any(axis=1)))
    if empty == len(R):
        raise InputError(f"{source}: no scan has a return in the height band [{cfg.band_min:g}, {cfg.band_max:g}] m")
    return LaserLog(source, np.asarray(stamps, float), R, None, kind=f"projected {cfg.frame}",
                    angle_start=np.full(len(R), start), angle_step=np.full(len(R), np.deg2rad(cfg.angle_step_deg)))
