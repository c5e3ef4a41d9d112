"""Planar scan-to-local-map odometry for 2D laser logs (x, y, yaw).

Per scan: predict (wheel odometry increment, else constant velocity), register point-to-line against
the voxel-hashed local map with a KISS-ICP-style adaptive threshold, keep the 3x3 covariance, and
insert the scan into the map at keyframes. A failed registration never silently passes: the
prediction stands in with a large covariance and the event is counted.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from mapfuse.core.se2 import between, compose
from mapfuse.mapping.local_map import VoxelHashMap
from mapfuse.mapping.planar.config import Odometry2DConfig
from mapfuse.mapping.planar.grid import PointGrid2D
from mapfuse.mapping.planar.icp import knn_normals, register_planar
from mapfuse.mapping.sources.keyframes import KeyframeScans
from mapfuse.mapping.sources.sequences import LaserLog


@dataclass
class Odometry2DResult:
    poses: np.ndarray  # (N, 3) x, y, yaw per scan
    covariances: np.ndarray  # (N, 3, 3) of each scan's registration (map frame increments)
    keyframes: np.ndarray  # indices of the scans that entered the map
    scan_points: KeyframeScans  # keyframe index -> its (M, 2) points in the sensor frame (loops, the map)
    times_s: np.ndarray  # per scan processing time
    events: dict = field(default_factory=dict)  # counted failures, degeneracies, skipped scans
    max_map_points: int = 0


def adaptive_threshold_update(deviations: list, cfg: Odometry2DConfig) -> float:
    if not deviations:
        return cfg.initial_threshold
    sigma = np.sqrt(np.mean(np.square(deviations)))
    return float(np.clip(3.0 * sigma, cfg.min_threshold, cfg.max_threshold))


def odometry_information(odo_a: np.ndarray, odo_b: np.ndarray, yaw_world: float, cfg: Odometry2DConfig) -> np.ndarray:
    """Information (3x3, map-frame increments) of a wheel-odometry increment: noise grows with motion."""
    d = between(odo_a, odo_b)
    dist = np.hypot(d[0], d[1])
    st = cfg.odometry_sigma_floor_m + cfg.odometry_sigma_per_m * dist
    sr = cfg.odometry_sigma_floor_rad + cfg.odometry_sigma_rad_per_rad * abs(d[2]) + cfg.odometry_sigma_rad_per_m * dist
    return np.diag([1 / st ** 2, 1 / st ** 2, 1 / sr ** 2])


def run_odometry2d(log: LaserLog, cfg: Odometry2DConfig, progress=None,
                   odometry_at_stamp: np.ndarray | None = None) -> Odometry2DResult:
    """``odometry_at_stamp`` (N,) marks the scans whose wheel odometry is at the scan's own stamp
    (scan_time_odometry); only their increments enter the registration as a prior (``odometry_prior``)."""
    n = len(log)
    poses = np.zeros((n, 3))
    covs = np.zeros((n, 3, 3))
    times = np.zeros(n)
    keyframes = []
    scans = KeyframeScans(2)
    grid = None  # the local map's search grid, rebuilt when the map changes (at keyframes)
    last_forget = None
    events = {"registration_failed": 0, "degenerate": 0, "too_few_points": 0}
    lmap = VoxelHashMap(2, cfg.voxel_size, cfg.max_points_per_voxel, cfg.map_radius)
    deviations: list[float] = []
    max_range_seen = cfg.max_range
    have_odo = cfg.use_odometry_prior and log.odometry is not None
    last_kf = None
    max_map = 0
    for i in range(n):
        t0 = time.perf_counter()
        pts = log.points(i, cfg.min_range, cfg.max_range)
        if i == 0:
            poses[0] = log.odometry[0] if have_odo else 0.0
            pred = poses[0]
        elif have_odo:
            pred = compose(poses[i - 1], between(log.odometry[i - 1], log.odometry[i]))
        else:
            prev2 = poses[i - 2] if i >= 2 else poses[i - 1]
            pred = compose(poses[i - 1], between(prev2, poses[i - 1]))
        if i > 0:
            if len(pts) < cfg.icp.min_correspondences or len(lmap) == 0:
                events["too_few_points"] += 1
                poses[i], covs[i] = pred, np.diag([0.05, 0.05, 0.01]) ** 2
            else:
                thr = adaptive_threshold_update(deviations, cfg)
                use_prior = (have_odo and cfg.odometry_prior and odometry_at_stamp is not None
                             and odometry_at_stamp[i] and odometry_at_stamp[i - 1])
                info = odometry_information(log.odometry[i - 1], log.odometry[i], pred[2], cfg) if use_prior else None
                res = register_planar(pts, lmap.points, lmap.normals, grid, pred, thr, cfg.icp, info)
                if cfg.recovery:
                    alt = recover_registration(pts, lmap, grid, pred, thr, cfg, res)
                    if alt is not None:
                        res = alt
                        events["recovered"] = events.get("recovered", 0) + 1
                if res.failed:
                    events["registration_failed"] += 1
                    poses[i], covs[i] = pred, np.diag([0.05, 0.05, 0.01]) ** 2
                else:
                    events["degenerate"] += int(res.degenerate)
                    poses[i], covs[i] = res.pose, res.covariance
                    d = between(pred, poses[i])
                    step = between(poses[i - 1], poses[i])
                    if np.hypot(step[0], step[1]) > cfg.min_motion_for_threshold or abs(step[2]) > 0.01:
                        # KISS-ICP's model deviation: translation plus the arc a far point sweeps
                        deviations.append(np.hypot(d[0], d[1]) + 2 * max_range_seen / 4 * abs(np.sin(d[2] / 2)))
                        if len(deviations) > 200:
                            deviations.pop(0)
        else:
            covs[0] = np.diag([1e-6, 1e-6, 1e-8])
        is_kf = last_kf is None
        if not is_kf:
            d = between(poses[last_kf], poses[i])
            is_kf = np.hypot(d[0], d[1]) >= cfg.keyframe_distance or abs(d[2]) >= np.deg2rad(cfg.keyframe_angle_deg)
        if is_kf and len(pts):
            c, s = np.cos(poses[i, 2]), np.sin(poses[i, 2])
            R = np.array([[c, -s], [s, c]])
            lmap.add(pts @ R.T + poses[i, :2])  # new points arrive with zero normals
            # forgetting needs a pass over the whole map: only after some travel (the radius is a bound anyway)
            if last_forget is None or np.hypot(*(poses[i, :2] - last_forget)) >= cfg.forget_step_m:
                lmap.forget_far(poses[i, :2])
                last_forget = poses[i, :2].copy()
            grid = PointGrid2D(lmap.points, cfg.grid_cell)
            # normals of the new points from the map around them (denser than one scan's neighbours)
            new = (lmap.normals[:, 0] == 0) & (lmap.normals[:, 1] == 0)
            if new.any():
                nn, nv = knn_normals(lmap.points[new], grid, cfg.normal_neighbours, cfg.normal_radius,
                                     cfg.normal_max_flatness)
                nn[~nv] = np.nan  # marks "no line here" so it is not recomputed as new next time
                lmap.normals[new] = nn
            # only points on a line are matched, so a point without a direction never hides a good one
            grid.usable = lmap.normals[:, 0] ** 2 + lmap.normals[:, 1] ** 2 > 0.5
            scans.add(i, pts)
            max_map = max(max_map, len(lmap))
            keyframes.append(i)
            last_kf = i
        times[i] = time.perf_counter() - t0
        if progress is not None:
            progress(1)
    return Odometry2DResult(poses, covs, np.asarray(keyframes, dtype=int), scans, times, events, max_map)


def explained_fraction(pts: np.ndarray, pose: np.ndarray, grid: PointGrid2D, distance: float) -> float:
    """The share of the scan's points (sensor frame) placed at ``pose`` within ``distance`` of a map line."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    idx, _ = grid.nearest(pts @ np.array([[c, s], [-s, c]]) + pose[:2], distance)
    return float(np.mean(idx >= 0)) if len(idx) else 0.0


def recover_registration(pts: np.ndarray, lmap, grid: PointGrid2D, pred: np.ndarray, thr: float,
                         cfg: Odometry2DConfig, res):
    """A registration that explains the scan poorly searched again: every pose of a grid around the
    prediction scored on the local map's distance field, the best refined by ICP (no prior: the prediction is
    what failed). Returns the new result when it explains ``recovery_min_gain`` more of the scan, else None."""
    from mapfuse.core.se2 import wrap
    from mapfuse.mapping.planar.loops import DistanceField

    before = explained_fraction(pts, res.pose, grid, cfg.recovery_distance_m) if not res.failed else 0.0
    if before >= cfg.recovery_min_fraction:
        return None
    reach = float(np.max(np.hypot(pts[:, 0], pts[:, 1]))) + cfg.recovery_radius_m + 1.0
    near = lmap.points[np.all(np.abs(lmap.points - pred[:2]) <= reach, axis=1)]
    if len(near) < cfg.icp.min_correspondences:
        return None
    field = DistanceField(near, cfg.recovery_step_m, margin=1.0)
    steps = np.arange(-cfg.recovery_radius_m, cfg.recovery_radius_m + 1e-9, cfg.recovery_step_m)
    yaws = np.deg2rad(np.arange(-cfg.recovery_yaw_deg, cfg.recovery_yaw_deg + 1e-9, cfg.recovery_yaw_step_deg))
    dx, dy, dyaw = (a.ravel() for a in np.meshgrid(steps, steps, yaws, indexing="ij"))
    keep = dx ** 2 + dy ** 2 <= cfg.recovery_radius_m ** 2 + 1e-9
    hyps = np.column_stack([pred[0] + dx[keep], pred[1] + dy[keep], wrap(pred[2] + dyaw[keep])])
    sub = pts[:: max(1, len(pts) // cfg.recovery_points)]
    best = hyps[int(np.argmax(field.score(sub, hyps, cfg.recovery_step_m)))]
    alt = register_planar(pts, lmap.points, lmap.normals, grid, best, thr, cfg.icp, None)
    if alt.failed:
        return None
    after = explained_fraction(pts, alt.pose, grid, cfg.recovery_distance_m)
    return alt if after >= before + cfg.recovery_min_gain else None
