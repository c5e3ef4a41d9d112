"""Localisation of a 2D laser log on a prior map: scan-to-map tracking against a fixed map.

The map (e.g. the map.ply of `mapfuse map`) gets line normals once; each scan is predicted with the
log's odometry (or constant velocity), registered point-to-line against the map, and a failed or
poorly fitting registration keeps the prediction and is counted, as in the odometry.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from mapfuse.core.errors import InputError
from mapfuse.core.se2 import between, compose
from mapfuse.mapping.planar.config import Odometry2DConfig
from mapfuse.mapping.planar.icp import register_planar
from mapfuse.mapping.planar.loops import LoopCheck, line_points, verify_loop
from mapfuse.mapping.planar.odometry import adaptive_threshold_update
from mapfuse.mapping.sources.sequences import LaserLog


def _beyond_gate(pred: np.ndarray, pose: np.ndarray, cfg: Odometry2DConfig) -> bool:
    """Is ``pose`` farther from the odometry prediction than ``localize_gate_sigmas`` prior sigmas? A fixed
    gate, not one that widens while the track is held on its odometry: widened by sqrt(scans held), it let
    the corridor jumps through again (ACES, three 1,000-scan stretches; BENCHMARKS.md)."""
    e = between(pred, pose)
    return bool(np.hypot(e[0], e[1]) > cfg.localize_gate_sigmas * cfg.localize_prior_sigma_m
                or abs(e[2]) > cfg.localize_gate_sigmas * cfg.localize_prior_sigma_rad)


@dataclass
class Localization2DResult:
    poses: np.ndarray  # (N, 3) in the map frame
    inlier_fraction: np.ndarray  # (N,) scan points within the threshold of the map
    times_s: np.ndarray
    events: dict = field(default_factory=dict)
    initial_search: dict | None = None


def localize_log(log: LaserLog, map_points: np.ndarray, cfg: Odometry2DConfig, initial_pose: np.ndarray | None,
                 search_radius: float = 0.0, progress=None, global_config=None) -> Localization2DResult:
    """Track ``log`` in the map (M, 2) from ``initial_pose`` (x, y, yaw of the first scan in the map).

    With ``search_radius`` > 0 the first pose is first searched around ``initial_pose`` (correlative
    grid + ICP, the loop verification), for a rough initial guess. Without ``initial_pose`` the first
    pose is searched over the whole map (global_localize2d), which refuses rather than guess.
    """
    for key in ("localize_prior_sigma_m", "localize_prior_sigma_rad", "localize_gate_sigmas"):
        if not getattr(cfg, key) > 0:  # a zero or negative gate would hold every scan on its odometry
            raise InputError(f"Odometry2DConfig.{key}: must be > 0, got {getattr(cfg, key)!r}")
    if len(map_points) < cfg.icp.min_correspondences:
        raise InputError(f"the prior map has {len(map_points)} points; too few to localise in")
    normals, lines, tree = line_points(map_points, cfg.normal_neighbours, cfg.normal_radius, cfg.normal_max_flatness,
                                       cfg.grid_cell)
    if len(lines) < cfg.icp.min_correspondences:
        raise InputError("the prior map has no line structure to localise against")
    full_tree = cKDTree(map_points)
    n_interp = 0
    if cfg.scan_time_odometry:  # the prediction from the odometry at the scans' own stamps (odometry2d)
        from mapfuse.mapping.planar.scan_time_odometry import with_scan_time_odometry

        log, n_interp = with_scan_time_odometry(log, cfg.odometry_max_gap_s)
    n = len(log)
    poses = np.zeros((n, 3))
    frac = np.zeros(n)
    times = np.zeros(n)
    events = {"registration_failed": 0, "degenerate": 0, "retried_wide": 0, "correction_gated": 0,
              "odometry_at_scan_stamp": n_interp}
    search = None
    if initial_pose is None:
        from mapfuse.mapping.planar.global_localize import global_localize

        found = global_localize(log, map_points, cfg, global_config)
        search = {"global": True, "accepted": True, **found.to_dict()}
        start = found.pose
    else:
        start = np.asarray(initial_pose, float)
    if initial_pose is not None and search_radius > 0:
        from mapfuse.mapping.planar.config import Loop2DConfig

        chk = verify_loop(log.points(0, cfg.min_range, cfg.max_range), map_points, start, search_radius,
                          Loop2DConfig(max_search_radius=search_radius), cfg.icp, LoopCheck(0, -1, 0.0, search_radius))
        search = chk.to_dict()
        if not chk.accepted:
            raise InputError(f"the first scan was not found in the map within {search_radius} m ({chk.reason})")
        start = np.array(chk.relative_pose)
    thr = cfg.max_threshold
    dev: list[float] = []  # prediction deviations for the adaptive threshold, as in the odometry
    odo = None
    if cfg.localize_with_odometry:
        # the scan-to-local-map odometry's increments predict each scan and hold it as a prior: along a
        # corridor the fixed map cannot say where the scan is, and the wheels alone let the track slide
        from mapfuse.mapping.planar.odometry import run_odometry2d

        odo = run_odometry2d(log, cfg)
        prior_info = np.diag([1 / cfg.localize_prior_sigma_m ** 2] * 2 + [1 / cfg.localize_prior_sigma_rad ** 2])
    for i in range(n):
        t0 = time.perf_counter()
        pts = log.points(i, cfg.min_range, cfg.max_range)
        info = None
        if i == 0:
            pred = start
        elif odo is not None:
            pred = compose(poses[i - 1], between(odo.poses[i - 1], odo.poses[i]))
            info = prior_info
        elif cfg.use_odometry_prior:
            pred = compose(poses[i - 1], between(log.odometry[i - 1], log.odometry[i]))
        else:
            prev2 = poses[i - 2] if i >= 2 else poses[i - 1]
            pred = compose(poses[i - 1], between(prev2, poses[i - 1]))
        thr_i = thr if i == 0 else adaptive_threshold_update(dev, cfg)
        res = register_planar(pts, lines, normals, tree, pred, thr_i, cfg.icp, info)
        if res.failed and thr_i < cfg.max_threshold:
            # a prediction off by more than the adaptive threshold (a turn, a slip): one wider try before the
            # prediction stands in, as a failed registration would leave the track to drift on the odometry
            events["retried_wide"] += 1
            res = register_planar(pts, lines, normals, tree, pred, cfg.max_threshold, cfg.icp, info)
        if not res.failed and i > 0 and odo is not None and _beyond_gate(pred, res.pose, cfg):
            # the map pulled the scan farther from its odometry prediction than the odometry errs: along a
            # corridor a look-alike stretch of the map does this, and tracking would jump to it
            events["correction_gated"] += 1
            poses[i] = pred
        elif res.failed:
            events["registration_failed"] += 1
            poses[i] = pred
        else:
            events["degenerate"] += int(res.degenerate)
            poses[i] = res.pose
            if i > 0:
                e = between(pred, poses[i])
                step = between(poses[i - 1], poses[i])
                if np.hypot(step[0], step[1]) > cfg.min_motion_for_threshold or abs(step[2]) > 0.01:
                    dev.append(np.hypot(e[0], e[1]) + cfg.max_range / 2 * abs(np.sin(e[2] / 2)))
                    dev = dev[-200:]
        d, _ = full_tree.query(pts @ np.array([[np.cos(poses[i, 2]), np.sin(poses[i, 2])],
                                          [-np.sin(poses[i, 2]), np.cos(poses[i, 2])]]) + poses[i, :2],
                          k=1, distance_upper_bound=cfg.min_threshold)
        frac[i] = float(np.isfinite(d).mean()) if len(pts) else 0.0
        times[i] = time.perf_counter() - t0 + (odo.times_s[i] if odo is not None else 0.0)  # with its odometry
        if progress is not None:
            progress(1)
    return Localization2DResult(poses, frac, times, events, search)
