"""2D mapping of a laser log: odometry, online loop search with iSAM2, final batch LM, the map.

The pose graph has one vertex per scan (so the trajectory keeps one pose per input scan), odometry
edges between consecutive scans weighted by their registration covariance, and robust loop edges
between keyframes that passed verification.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field

import numpy as np

from mapfuse.mapping.config import MapConfig
from mapfuse.mapping.loops2d import LoopCheck, submap, verify_loop
from mapfuse.mapping.odometry2d import Odometry2DResult, run_odometry2d
from mapfuse.mapping.planar_icp import between, compose, wrap
from mapfuse.mapping.posegraph import Edge, OptimizationResult, PoseGraph, optimize
from mapfuse.mapping.scan_time_odometry import estimate_time_offset, odometry_at_scan_stamps, with_scan_time_odometry
from mapfuse.mapping.sequences import LaserLog

log = logging.getLogger(__name__)


@dataclass
class Mapping2DResult:
    stamps: np.ndarray
    odometry_poses: np.ndarray  # (N, 3) odometry only
    poses: np.ndarray  # (N, 3) after loop closure
    odometry: Odometry2DResult
    loops: list[LoopCheck]
    graph: PoseGraph
    optimization: OptimizationResult | None
    timings_s: dict = field(default_factory=dict)


def _relative_information(cov_world: np.ndarray, yaw_prev: float, floor_m: float, floor_rad: float) -> np.ndarray:
    """Information of an odometry edge in the previous pose's frame, with floors on the sigmas."""
    c, s = np.cos(yaw_prev), np.sin(yaw_prev)
    R = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
    cov = R @ cov_world @ R.T
    cov = 0.5 * (cov + cov.T) + np.diag([floor_m ** 2, floor_m ** 2, floor_rad ** 2])
    return np.linalg.inv(cov)


def wheel_information(step: np.ndarray, pg) -> np.ndarray:
    """Information of one wheel-odometry increment (x, y, yaw in the previous pose's frame)."""
    st = pg.wheel_sigma_floor_m + pg.wheel_sigma_per_m * np.hypot(step[0], step[1])
    sr = pg.wheel_sigma_floor_rad + pg.wheel_sigma_rad_per_rad * abs(step[2])
    return np.diag([1 / st ** 2, 1 / st ** 2, 1 / sr ** 2])


def odometry_graph(poses: np.ndarray, covs: np.ndarray, cfg: MapConfig, wheel: np.ndarray | None = None) -> PoseGraph:
    """The chain of scan increments; with ``wheel`` (N, 3 wheel odometry poses) each edge is the
    information-weighted fusion of the scan match and the wheel increment (the optimum of the two parallel
    factors), and the vertices start at the fused chain."""
    pg = cfg.posegraph
    edges = []
    chain = poses.copy()
    for i in range(1, len(poses)):
        info = _relative_information(covs[i], poses[i - 1, 2], pg.odometry_sigma_floor_m, pg.odometry_sigma_floor_rad)
        z = between(poses[i - 1], poses[i])
        if wheel is not None:
            zw = between(wheel[i - 1], wheel[i])
            iw = wheel_information(zw, pg)
            dz = zw - z
            dz[2] = wrap(dz[2])
            z = z + np.linalg.solve(info + iw, iw @ dz)
            z[2] = wrap(z[2])
            info = info + iw
            chain[i] = compose(chain[i - 1], z)
        edges.append(Edge(i - 1, i, z, info))
    return PoseGraph(2, {i: chain[i].copy() for i in range(len(poses))}, edges)


def _path_length(poses: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(poses[:, :2], axis=0).T))])


def search_loops(odo: Odometry2DResult, graph: PoseGraph, cfg: MapConfig) -> list[LoopCheck]:
    """Online loop search over the keyframes: iSAM2 keeps the estimate current as loops are accepted."""
    import gtsam

    lc = cfg.loops2d
    icp = cfg.odometry2d.icp
    poses = odo.poses
    n = len(poses)
    travel = _path_length(poses)
    kfs = odo.keyframes
    est = poses.copy()
    isam = gtsam.ISAM2(gtsam.ISAM2Params())
    from mapfuse.mapping.posegraph import _noise, _prior_noise

    first = gtsam.NonlinearFactorGraph()
    first.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(*poses[0]), _prior_noise(gtsam, 2)))
    vals = gtsam.Values()
    vals.insert(0, gtsam.Pose2(*poses[0]))
    isam.update(first, vals)
    added = 0  # highest vertex in iSAM2
    checks: list[LoopCheck] = []
    edges = graph.edges  # edge i-1 joins vertices i-1 and i

    def add_until(k: int):
        nonlocal added
        if k <= added:
            return
        fg = gtsam.NonlinearFactorGraph()
        v = gtsam.Values()
        for m in range(added + 1, k + 1):
            e = edges[m - 1]
            fg.add(gtsam.BetweenFactorPose2(m - 1, m, gtsam.Pose2(*e.measurement), _noise(gtsam, e, 2)))
            est[m] = compose(est[m - 1], e.measurement)
            v.insert(m, gtsam.Pose2(*est[m]))
        isam.update(fg, v)
        added = k

    kf_pos = {int(k): p for p, k in enumerate(kfs)}
    for qn, k in enumerate(kfs):
        if qn % lc.every_keyframes or qn == 0:
            continue
        add_until(int(k))
        old = kfs[:qn][travel[k] - travel[kfs[:qn]] > lc.min_travel]
        if not len(old):
            continue
        dist = np.hypot(*(est[old, :2] - est[k, :2]).T)
        radius = np.minimum(lc.search_radius + lc.drift_per_metre * (travel[k] - travel[old]), lc.max_search_radius)
        near = np.flatnonzero(dist < radius)
        if not len(near):
            continue
        picked = []
        for c in near[np.argsort(dist[near])]:
            if all(abs(kf_pos[int(old[c])] - kf_pos[int(old[p])]) > lc.submap_keyframes for p in picked):
                picked.append(c)
            if len(picked) >= lc.max_candidates:
                break
        qpos = kf_pos[int(k)]
        qmembers = kfs[max(0, qpos - lc.query_keyframes):qpos + 1]
        qpts = submap(odo.scan_points, est, qmembers, est[k])
        accepted_any = False
        for c in picked:
            j = int(old[c])
            jpos = kf_pos[j]
            members = kfs[max(0, jpos - lc.submap_keyframes):jpos + lc.submap_keyframes + 1]
            members = members[travel[k] - travel[members] > lc.min_travel]
            tpts = submap(odo.scan_points, est, members, est[j])
            chk = LoopCheck(int(k), j, float(dist[c]), float(radius[c]))
            verify_loop(qpts, tpts, between(est[j], est[k]), float(radius[c]), lc, icp, chk)
            checks.append(chk)
            if chk.accepted:
                cov = np.array(chk.covariance).reshape(3, 3) * lc.covariance_inflation
                cov += np.diag([cfg.posegraph.odometry_sigma_floor_m, cfg.posegraph.odometry_sigma_floor_m,
                                cfg.posegraph.odometry_sigma_floor_rad]) ** 2
                e = Edge(j, int(k), np.array(chk.relative_pose), np.linalg.inv(cov), "loop", lc.robust_kernel,
                         lc.robust_scale)
                graph.edges.append(e)
                fg = gtsam.NonlinearFactorGraph()
                fg.add(gtsam.BetweenFactorPose2(j, int(k), gtsam.Pose2(*e.measurement), _noise(gtsam, e, 2)))
                isam.update(fg, gtsam.Values())
                accepted_any = True
        if accepted_any:
            isam.update()
            cur = isam.calculateEstimate()
            for m in range(added + 1):
                p = cur.atPose2(m)
                est[m] = (p.x(), p.y(), p.theta())
    return checks


def map_laser_log(log_: LaserLog, cfg: MapConfig, progress=None) -> Mapping2DResult:
    t0 = time.perf_counter()
    log_, at_stamp, offset_events = time_aligned_log(log_, cfg)
    odo = run_odometry2d(log_, cfg.odometry2d, progress, at_stamp)
    odo.events["odometry_at_scan_stamp"] = int(at_stamp.sum())
    odo.events.update(offset_events)
    res = map_from_odometry(log_, odo, cfg)
    res.timings_s = {"odometry": time.perf_counter() - t0 - sum(res.timings_s.values()), **res.timings_s}
    return res


def scan_time_log(log_: LaserLog, cfg: MapConfig) -> tuple[LaserLog, np.ndarray]:
    """The log with its wheel odometry at the scans' stamps when the config asks for it (scan_time_odometry),
    and the (N,) mask of the scans that got it."""
    if not cfg.odometry2d.scan_time_odometry:
        return log_, np.zeros(len(log_), dtype=bool)
    return with_scan_time_odometry(log_, cfg.odometry2d.odometry_max_gap_s, return_mask=True)


def time_aligned_log(log_: LaserLog, cfg: MapConfig) -> tuple[LaserLog, np.ndarray, dict]:
    """The log with its wheel odometry at the scans' stamps, shifted by the laser-to-odometry time offset
    when the config asks for its estimate: the odometry runs once over the first ``time_offset_scans``
    scans, the offset is where its yaw increments and the odometry's agree best (estimate_time_offset).
    Returns the log, the (N,) mask of scans with interpolated odometry, and the events to report."""
    oc = cfg.odometry2d
    log_, at_stamp = scan_time_log(log_, cfg)
    if not (oc.scan_time_odometry and oc.estimate_time_offset and at_stamp.any()):
        return log_, at_stamp, {}
    k = min(len(log_), oc.time_offset_scans)
    head = log_.subset(slice(0, k))
    pre = run_odometry2d(head, oc, None, at_stamp[:k])
    off, rms, rms0 = estimate_time_offset(head, pre.poses, oc.time_offset_max_s, oc.time_offset_step_s,
                                          oc.odometry_max_gap_s)
    if not (np.isfinite(rms) and np.isfinite(rms0) and rms < (1.0 - oc.time_offset_min_gain) * rms0):
        # too short or too straight a start to say: the stamps as they are
        return log_, at_stamp, {"odometry_time_offset_s": 0.0, "odometry_time_offset_scans": k}
    events = {"odometry_time_offset_s": round(off, 4), "odometry_time_offset_scans": k,
              "odometry_yaw_rms_deg": {"at_offset": round(float(np.degrees(rms)), 4),
                                       "at_zero": round(float(np.degrees(rms0)), 4)}}
    shifted, at_stamp = odometry_at_scan_stamps(dataclasses.replace(log_, stamps=log_.stamps + off),
                                                oc.odometry_max_gap_s, return_mask=True)
    return dataclasses.replace(log_, odometry=shifted), at_stamp, events


def map_from_odometry(log_: LaserLog, odo: Odometry2DResult, cfg: MapConfig) -> Mapping2DResult:
    """The stages after the odometry: the graph, the loop search, the batch optimisation."""
    t1 = time.perf_counter()
    wheel = log_.odometry if cfg.posegraph.wheel_odometry and log_.odometry is not None else None
    graph = odometry_graph(odo.poses, odo.covariances, cfg, wheel)
    loops: list[LoopCheck] = []
    opt = None
    odometry_poses = np.array([graph.poses[i] for i in range(len(odo.poses))])  # fused with the wheels when given
    poses = odometry_poses.copy()
    if cfg.loops2d.enabled:
        loops = search_loops(odo, graph, cfg)
    t2 = time.perf_counter()
    if any(e.kind == "loop" for e in graph.edges):
        pg = cfg.posegraph
        opt = optimize(graph, "lm", pg.max_iterations, pg.relative_error_tol, pg.absolute_error_tol)
        poses = np.array([opt.graph.poses[i] for i in range(len(poses))])
    t3 = time.perf_counter()
    out_graph = opt.graph if opt is not None else graph
    return Mapping2DResult(log_.stamps, odometry_poses, poses, odo, loops, out_graph, opt,
                           {"loop_search": t2 - t1, "optimisation": t3 - t2})
