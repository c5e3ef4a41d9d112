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
from typing import TYPE_CHECKING

import numpy as np

from mapfuse.core.se2 import between, compose, wrap
from mapfuse.mapping.planar.loops import LoopCheck, submap, verify_loop
from mapfuse.mapping.planar.odometry import Odometry2DResult, run_odometry2d
from mapfuse.mapping.planar.quality import map_quality_2d
from mapfuse.mapping.planar.scan_time_odometry import (
    estimate_time_offset,
    odometry_at_scan_stamps,
    with_scan_time_odometry,
)
from mapfuse.mapping.posegraph import Edge, OptimizationResult, PoseGraph, optimize
from mapfuse.mapping.sources.sequences import LaserLog

if TYPE_CHECKING:  # the mapping section holds both mappers' settings; only its type is needed here
    from mapfuse.mapping.config import MapConfig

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
    loops_removed_after_optimisation: int = 0
    quality: dict | None = None  # map_quality2d's verdict on the final map


def _relative_information(cov_world: np.ndarray, yaw_prev: float, floor_m: float, floor_rad: float) -> np.ndarray:
    """Information of an odometry edge in the previous pose's frame, with floors on the sigmas."""
    c, s = np.cos(yaw_prev), np.sin(yaw_prev)
    R = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
    cov = R @ cov_world @ R.T
    cov = 0.5 * (cov + cov.T) + np.diag([floor_m ** 2, floor_m ** 2, floor_rad ** 2])
    return np.linalg.inv(cov)


def wheel_information(step: np.ndarray, pg, floors: tuple[float, float] | None = None) -> np.ndarray:
    """Information of one wheel-odometry increment (x, y, yaw in the previous pose's frame); ``floors``
    (m, rad) replace the config's floors (the ones measured on the log)."""
    fm, fr = (pg.wheel_sigma_floor_m, pg.wheel_sigma_floor_rad) if floors is None else floors
    st = fm + pg.wheel_sigma_per_m * np.hypot(step[0], step[1])
    sr = fr + pg.wheel_sigma_rad_per_rad * abs(step[2])
    return np.diag([1 / st ** 2, 1 / st ** 2, 1 / sr ** 2])


def measured_wheel_floors(poses: np.ndarray, wheel: np.ndarray, pg,
                          lagging: np.ndarray | None = None) -> tuple[float, float] | None:
    """The wheels' sigma floors (m, rad per scan) measured against the scan matcher (``poses``), or None when
    the log is shorter than two windows.

    Yaw: the yaw change of each ``wheel_noise_window_scans`` stretch by both, 1.4826 x the median absolute
    difference (a bias counts as well as noise: the wheel factors are independent, so only a sigma this large
    keeps a biased stretch's sum honest), over sqrt(window). Translation, only over the increments whose two
    scans have ``lagging`` odometry (a copy of the last message, up to a period old, not the odometry at the
    scan's stamp; None: none): per increment that moves, 1.4826 x the median absolute difference along the
    larger axis, less the per-metre part of the model at the median step. The odometry at the scan stamps
    keeps the configured translation floor: the scan matcher's own per-scan jitter (ACES: 11 mm against the
    interpolated wheels) is no wheel noise, and loosening the wheels there costs ACES 0.034 -> 0.036 m."""
    n = len(poses)
    w = pg.wheel_noise_window_scans
    if w < 1 or n < 2 * w + 1:
        return None
    a = np.arange(0, n - w, w)
    d = wrap(wrap(poses[a + w, 2] - poses[a, 2]) - wrap(wheel[a + w, 2] - wheel[a, 2]))
    yaw = float(1.4826 * np.median(np.abs(d)) / np.sqrt(w))
    zs = np.array([between(poses[i - 1], poses[i])[:2] for i in range(1, n)])
    zw = np.array([between(wheel[i - 1], wheel[i])[:2] for i in range(1, n)])
    step = np.hypot(zw[:, 0], zw[:, 1])
    moving = step > pg.wheel_noise_min_step_m
    moving &= np.zeros(n - 1, dtype=bool) if lagging is None else (lagging[1:] & lagging[:-1])
    if moving.sum() < w:
        return 0.0, yaw
    per_axis = 1.4826 * np.median(np.abs(zs[moving] - zw[moving]), axis=0)
    trans = float(per_axis.max() - pg.wheel_sigma_per_m * np.median(step[moving]))
    return max(trans, 0.0), yaw


def odometry_graph(poses: np.ndarray, covs: np.ndarray, cfg: MapConfig, wheel: np.ndarray | None = None,
                   wheel_floors: tuple[float, float] | None = None, events: dict | None = None) -> PoseGraph:
    """The chain of scan increments; with ``wheel`` (N, 3 wheel odometry poses) each edge is the
    information-weighted fusion of the scan match and the wheel increment (the optimum of the two parallel
    factors; ``wheel_floors`` (m, rad) replace the config's wheel floors), and the vertices start at the fused
    chain. A wheel increment beyond ``wheel_gate_sigmas`` of its scan match is left out of its edge (counted
    in ``events["wheel_increments_gated"]``)."""
    pg = cfg.posegraph
    edges = []
    chain = poses.copy()
    gated = 0
    n = len(poses)
    infos = [None] + [_relative_information(covs[i], poses[i - 1, 2], pg.odometry_sigma_floor_m,
                                            pg.odometry_sigma_floor_rad) for i in range(1, n)]
    contradicted = np.zeros(n, dtype=bool)
    if wheel is not None:
        contradicted = _wheels_contradicted(poses, wheel, infos, pg, wheel_floors)
    for i in range(1, n):
        info = infos[i]
        z = between(poses[i - 1], poses[i])
        if wheel is not None:
            zw = between(wheel[i - 1], wheel[i])
            iw = wheel_information(zw, pg, wheel_floors)
            dz = zw - z
            dz[2] = wrap(dz[2])
            if contradicted[i]:
                gated += 1
                edges.append(Edge(i - 1, i, z, info))
                chain[i] = compose(chain[i - 1], z)
                continue
            z = z + np.linalg.solve(info + iw, iw @ dz)
            z[2] = wrap(z[2])
            info = info + iw
            chain[i] = compose(chain[i - 1], z)
        edges.append(Edge(i - 1, i, z, info))
    if events is not None and wheel is not None:
        events["wheel_increments_gated"] = gated
    return PoseGraph(2, {i: chain[i].copy() for i in range(len(poses))}, edges)


def _wheels_contradicted(poses: np.ndarray, wheel: np.ndarray, infos: list, pg, floors) -> np.ndarray:
    """(N,) True at the scan increments whose wheels contradict the scan matcher: the motion over the
    ``wheel_gate_window_scans`` increments on each side, by the scans and by the wheels, further apart than
    ``wheel_gate_sigmas`` under the sum of both chains' per-increment covariances. Over a window a scan
    matcher's one-scan jitter cancels (ACES, Intel: +0.13 m then -0.04 m where the wheels say +0.07 twice),
    a wheel that counts the wrong way does not (fr079 backing up)."""
    n = len(poses)
    h = pg.wheel_gate_window_scans
    step_cov = np.zeros((n, 3, 3))
    for i in range(1, n):
        zw = between(wheel[i - 1], wheel[i])
        step_cov[i] = np.linalg.inv(infos[i]) + np.linalg.inv(wheel_information(zw, pg, floors))
    csum = np.cumsum(step_cov, axis=0)
    out = np.zeros(n, dtype=bool)
    for i in range(1, n):
        a, b = max(0, i - 1 - h), min(n - 1, i + h)
        d = between(wheel[a], wheel[b]) - between(poses[a], poses[b])
        d[2] = wrap(d[2])
        # both chains' motion in frame a: the per-increment covariances are in their own frames; their sum is
        # the windowed covariance to first order over a few scans
        window = float(d @ np.linalg.solve(csum[b] - csum[a], d)) > pg.wheel_gate_sigmas ** 2
        # ... and the increment itself disagrees (half the gate): a window holding one recovered scan's jump
        # does not take out its neighbours' wheels
        e = between(wheel[i - 1], wheel[i]) - between(poses[i - 1], poses[i])
        e[2] = wrap(e[2])
        out[i] = window and float(e @ np.linalg.solve(step_cov[i], e)) > (pg.wheel_gate_sigmas / 2) ** 2
    return out


def _path_length(poses: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(poses[:, :2], axis=0).T))])


class _OnlineGraph:
    """iSAM2 over the growing pose graph: odometry edges as vertices arrive, loops added and removed by edge.

    iSAM2's Cholesky can report an indeterminate system on a long graph with robust loops (fr-clinic, after
    6,681 vertices); then the solver restarts from the current estimate with QR factorisation, which is slower
    and does not fail that way."""

    def __init__(self, graph: PoseGraph, first_pose: np.ndarray):
        self.graph, self.est = graph, None
        self.added = 0  # highest vertex in iSAM2
        self.index: dict[int, int] = {}  # id(edge) -> iSAM2 factor index
        self.qr = False
        self._start({0: first_pose})

    def _start(self, values: dict) -> None:
        import gtsam

        from mapfuse.mapping.posegraph import _noise, _prior_noise

        params = gtsam.ISAM2Params()
        if self.qr:
            params.setFactorization("QR")
        self.isam = gtsam.ISAM2(params)
        fg, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        fg.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(*values[0]), _prior_noise(gtsam, 2)))
        live = [e for e in self.graph.edges if max(e.i, e.j) <= self.added]
        for e in live:
            fg.add(gtsam.BetweenFactorPose2(e.i, e.j, gtsam.Pose2(*e.measurement), _noise(gtsam, e, 2)))
        for k in range(self.added + 1):
            v.insert(k, gtsam.Pose2(*values[k]))
        self.isam.update(fg, v)
        self.index = {id(e): f + 1 for f, e in enumerate(live)}

    def _update(self, edges: list[Edge], values: dict, remove: list[int] = ()) -> None:
        import gtsam

        from mapfuse.mapping.posegraph import _noise

        fg, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for e in edges:
            fg.add(gtsam.BetweenFactorPose2(e.i, e.j, gtsam.Pose2(*e.measurement), _noise(gtsam, e, 2)))
        for k, p in values.items():
            v.insert(k, gtsam.Pose2(*p))
        try:
            idx = self.isam.update(fg, v, list(remove)).getNewFactorsIndices()
            self.index.update({id(e): int(f) for e, f in zip(edges, idx)})
        except RuntimeError as exc:
            if "Indeterminate" not in str(exc) or self.qr:
                raise
            log.warning("iSAM2 reported an indeterminate system at %d vertices: restarting it with QR", self.added)
            self.qr = True
            self._start({k: self.est[k] for k in range(self.added + 1)})

    def add_until(self, k: int, est: np.ndarray) -> None:
        """Vertices up to ``k`` with their odometry edges (edge m - 1 joins m - 1 and m), chained in ``est``."""
        if k <= self.added:
            return
        first = self.added + 1
        for m in range(first, k + 1):
            est[m] = compose(est[m - 1], self.graph.edges[m - 1].measurement)
        self.est = est
        self.added = k
        self._update(self.graph.edges[first - 1:k], {m: est[m] for m in range(first, k + 1)})

    def add_loop(self, e: Edge) -> None:
        self.graph.edges.append(e)
        self._update([e], {})

    def remove_loops(self, edges: list[Edge]) -> None:
        drop = {id(e) for e in edges}
        self.graph.edges[:] = [x for x in self.graph.edges if id(x) not in drop]
        factors = [self.index.pop(id(e)) for e in edges if id(e) in self.index]
        self._update([], {}, factors)

    def relax(self, updates: int, est: np.ndarray) -> None:
        """A few more iSAM2 steps (relinearisation, the robust weights), then the estimate into ``est``."""
        for _ in range(updates):
            self._update([], {})
        cur = self.isam.calculateEstimate()
        for m in range(self.added + 1):
            p = cur.atPose2(m)
            est[m] = (p.x(), p.y(), p.theta())


def search_loops(odo: Odometry2DResult, graph: PoseGraph, cfg: MapConfig) -> list[LoopCheck]:
    """Online loop search over the keyframes: iSAM2 keeps the estimate current as loops are accepted, and a
    loop that the odometry and the earlier loops do not let close is taken out again."""
    lc = cfg.loops2d
    icp = cfg.odometry2d.icp
    poses = odo.poses
    travel = _path_length(poses)
    kfs = odo.keyframes
    est = poses.copy()
    online = _OnlineGraph(graph, poses[0])
    checks: list[LoopCheck] = []
    kf_pos = {int(k): p for p, k in enumerate(kfs)}
    for qn, k in enumerate(kfs):
        if qn % lc.every_keyframes or qn == 0:
            continue
        online.add_until(int(k), est)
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
        new_loops = []  # (check, edge) accepted for this query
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
                e = loop_edge(chk, cfg)
                online.add_loop(e)
                new_loops.append((chk, e))
        if new_loops:
            online.relax(lc.consistency_updates, est)
            bad = _inconsistent_loops(new_loops, est, lc.max_entry_residual_sigmas)
            if bad:
                online.remove_loops(bad)
                online.relax(1, est)
    return checks


def loop_edge(chk: LoopCheck, cfg: MapConfig) -> Edge:
    """The graph edge of a verified loop: its registration covariance inflated, floored like the odometry's."""
    lc, pg = cfg.loops2d, cfg.posegraph
    cov = np.array(chk.covariance).reshape(3, 3) * lc.covariance_inflation
    cov += np.diag([pg.odometry_sigma_floor_m, pg.odometry_sigma_floor_m, pg.odometry_sigma_floor_rad]) ** 2
    return Edge(chk.candidate, chk.query, np.array(chk.relative_pose), np.linalg.inv(cov), "loop", lc.robust_kernel,
                lc.robust_scale)


def edge_residual_sigmas(edges: list[Edge], poses) -> np.ndarray:
    """Each edge's whitened residual at ``poses`` (sqrt of its chi-square, no robust kernel): how many of its
    own sigmas the graph keeps it from."""
    out = np.empty(len(edges))
    for k, e in enumerate(edges):
        d = between(e.measurement, between(poses[e.i], poses[e.j]))
        d[2] = wrap(d[2])
        out[k] = np.sqrt(max(float(d @ e.information @ d), 0.0))
    return out


def _inconsistent_loops(new_loops: list, est: np.ndarray, gate: float) -> list[Edge]:
    """The loops just added that the odometry and the earlier loops do not let close: their residual after
    the update beyond ``gate`` sigmas (the robust kernel had to give up on them); their checks say so."""
    res = edge_residual_sigmas([e for _, e in new_loops], est)
    bad = []
    for (chk, e), r in zip(new_loops, res):
        if r > gate:
            chk.accepted = False
            chk.reason = f"inconsistent with the odometry and the other loops ({r:.0f} sigma)"
            bad.append(e)
    return bad


def optimise_with_loop_check(graph: PoseGraph, cfg: MapConfig, loops: list[LoopCheck]):
    """Batch LM; a loop whose residual then lies beyond ``max_final_residual_sigmas`` is removed and the graph
    solved again from its initial poses (a wrong loop bends its neighbours: the worst go first).
    Returns the result and how many loops were removed."""
    pg, lc = cfg.posegraph, cfg.loops2d
    checks = {(c.candidate, c.query): c for c in loops if c.accepted}
    removed = 0
    while True:
        opt = optimize(graph, "lm", pg.max_iterations, pg.relative_error_tol, pg.absolute_error_tol)
        loop_edges = [e for e in graph.edges if e.kind == "loop"]
        res = edge_residual_sigmas(loop_edges, opt.graph.poses)
        if not len(res) or res.max() <= lc.max_final_residual_sigmas or removed >= lc.max_removed_loops:
            return opt, removed
        # the worst, and any nearly as bad: one round per wrong loop would re-solve the graph many times
        cut = max(lc.max_final_residual_sigmas, lc.removal_fraction_of_worst * float(res.max()))
        drop = {id(e) for e, r in zip(loop_edges, res) if r > cut}
        graph.edges[:] = [x for x in graph.edges if id(x) not in drop]
        for e, r in zip(loop_edges, res):
            if r > cut:
                removed += 1
                chk = checks.get((e.i, e.j))
                if chk is not None:
                    chk.accepted = False
                    chk.reason = f"removed after optimisation ({r:.0f} sigma)"


def map_laser_log(log_: LaserLog, cfg: MapConfig, progress=None) -> Mapping2DResult:
    t0 = time.perf_counter()
    log_, at_stamp, offset_events = time_aligned_log(log_, cfg)
    odo = run_odometry2d(log_, cfg.odometry2d, progress, at_stamp)
    odo.events["odometry_at_scan_stamp"] = int(at_stamp.sum())
    odo.events.update(offset_events)
    res = map_from_odometry(log_, odo, cfg, at_stamp)
    t1 = time.perf_counter()
    res.quality = map_quality_2d(log_, res.poses, odo.keyframes, cfg.quality2d, cfg.odometry2d.min_range,
                                 cfg.odometry2d.max_range)
    if res.quality["poor"]:
        log.warning("%s: %s", log_.source, res.quality["warning"])
    res.timings_s = {"odometry": t1 - t0 - sum(res.timings_s.values()), **res.timings_s,
                     "map_quality": time.perf_counter() - t1}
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


def map_from_odometry(log_: LaserLog, odo: Odometry2DResult, cfg: MapConfig,
                      at_stamp: np.ndarray | None = None) -> Mapping2DResult:
    """The stages after the odometry: the graph, the loop search, the batch optimisation. ``at_stamp`` (N,)
    marks the scans whose wheel odometry is at their stamp (the others' is a lagging copy)."""
    t1 = time.perf_counter()
    wheel = log_.odometry if cfg.posegraph.wheel_odometry and log_.odometry is not None else None
    floors = None
    pg = cfg.posegraph
    if wheel is not None and pg.wheel_noise_from_log:
        measured = measured_wheel_floors(odo.poses, wheel, pg, None if at_stamp is None else ~at_stamp)
        if measured is not None:
            floors = (max(pg.wheel_sigma_floor_m, measured[0]), max(pg.wheel_sigma_floor_rad, measured[1]))
            odo.events["wheel_sigma_floors"] = {"measured_m": round(measured[0], 5),
                                                "measured_deg": round(float(np.degrees(measured[1])), 4),
                                                "used_m": round(floors[0], 5),
                                                "used_deg": round(float(np.degrees(floors[1])), 4)}
    graph = odometry_graph(odo.poses, odo.covariances, cfg, wheel, floors, odo.events)
    loops: list[LoopCheck] = []
    opt = None
    odometry_poses = np.array([graph.poses[i] for i in range(len(odo.poses))])  # fused with the wheels when given
    poses = odometry_poses.copy()
    if cfg.loops2d.enabled:
        loops = search_loops(odo, graph, cfg)
    t2 = time.perf_counter()
    removed = 0
    if any(e.kind == "loop" for e in graph.edges):
        opt, removed = optimise_with_loop_check(graph, cfg, loops)
        poses = np.array([opt.graph.poses[i] for i in range(len(poses))])
    t3 = time.perf_counter()
    out_graph = opt.graph if opt is not None else graph
    res = Mapping2DResult(log_.stamps, odometry_poses, poses, odo, loops, out_graph, opt,
                          {"loop_search": t2 - t1, "optimisation": t3 - t2})
    res.loops_removed_after_optimisation = removed
    return res
