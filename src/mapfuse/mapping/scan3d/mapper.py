"""3D mapping of a scan sequence: odometry, loop search over the keyframes (iSAM2), pose-graph optimisation (LM).

The pose graph has one vertex per scan (the trajectory keeps one pose per input scan), odometry edges
between consecutive scans weighted by their registration covariances, and robust loop edges between
verified keyframe pairs; Levenberg-Marquardt (gtsam) optimises it and the map is rebuilt from the
optimised keyframe poses.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import InputError
from mapfuse.filters.grid import voxel_grid
from mapfuse.mapping.config import MapConfig
from mapfuse.mapping.posegraph import Edge, OptimizationResult, PoseGraph, optimize
from mapfuse.mapping.scan3d.loops import LoopCheck3D, LoopDetector3D, path_travel
from mapfuse.mapping.scan3d.odometry import Odometry3D, Odometry3DResult

log = logging.getLogger(__name__)

_G2O = np.r_[3, 4, 5, 0, 1, 2]  # (r, t) -> g2o's (t, r)


@dataclass
class Mapping3DResult:
    stamps: np.ndarray
    odometry_poses: np.ndarray  # (N, 4, 4) odometry only
    poses: np.ndarray  # (N, 4, 4) after loop closure
    odometry: Odometry3DResult
    loops: list[LoopCheck3D]
    graph: PoseGraph
    optimization: OptimizationResult | None
    timings_s: dict = field(default_factory=dict)
    skipped: list[dict] = field(default_factory=list)  # scans that could not be used: index and why
    keyframe_colors: dict[int, PointCloud] = field(default_factory=dict)  # keyframe -> its coloured scan (sensor frame)


class KeyframeColors:
    """The colours of the keyframe scans, kept beside the odometry (whose map holds geometry only): each
    keyframe's scan, cropped to the odometry's range and voxelised at its map voxel with the mean colour."""

    def __init__(self, cfg):
        self.cfg = cfg
        self.voxel: float | None = None
        self.max_range = 0.0
        self.clouds: dict[int, PointCloud] = {}
        self.uncoloured = 0

    def observe(self, cloud: PointCloud, keyframes: list, count_before: int) -> None:
        if len(keyframes) == count_before:  # not a keyframe
            return
        if cloud.colors is None:
            self.uncoloured += 1
            return
        pts = cloud.points
        r = np.linalg.norm(pts, axis=1)
        if self.voxel is None:  # the odometry's rule on the first scan (always a keyframe)
            self.max_range = float(self.cfg.max_range or np.percentile(r, 99))
            self.voxel = float(self.cfg.voxel_size or self.max_range / 100.0)
        keep = (r >= self.cfg.min_range) & (r <= self.max_range)
        self.clouds[int(keyframes[-1])] = voxel_grid(PointCloud(pts[keep], colors=cloud.colors[keep]),
                                                     self.cfg.map_voxel_factor * self.voxel)


def _information(cov_rt: np.ndarray, floor_m: float, floor_rad: float) -> np.ndarray:
    cov = 0.5 * (cov_rt + cov_rt.T) + np.diag([floor_rad ** 2] * 3 + [floor_m ** 2] * 3)
    return np.linalg.inv(cov[np.ix_(_G2O, _G2O)])


def odometry_graph(poses: np.ndarray, covs: np.ndarray, cfg: MapConfig) -> PoseGraph:
    pg = cfg.posegraph3d
    g = PoseGraph(3, {i: poses[i].copy() for i in range(len(poses))})
    for i in range(1, len(poses)):
        info = _information(covs[i], pg.odometry_sigma_floor_m, np.deg2rad(pg.odometry_sigma_floor_deg))
        g.edges.append(Edge(i - 1, i, tf.invert(poses[i - 1]) @ poses[i], info))
    return g


def run_odometry(scans: Iterable[tuple[PointCloud | None, str | None]], cfg: MapConfig,
                 prior: np.ndarray | None = None, progress: Callable[[int], None] | None = None):
    """Feed the scans one by one; a scan given as (None, why) or refused is skipped and stands at the prediction."""
    odo = Odometry3D(cfg.odometry3d)
    colors = KeyframeColors(cfg.odometry3d)
    skipped = []
    for i, (cloud, why) in enumerate(scans):
        inc = None if prior is None or i == 0 else tf.invert(prior[i - 1]) @ prior[i]
        if cloud is not None:
            try:
                before = len(odo.keyframes)
                odo.add(cloud, inc)
                colors.observe(cloud, odo.keyframes, before)
                why = None
            except InputError as exc:
                if i == 0:
                    raise InputError(f"scan 0: {exc}") from None
                why = str(exc)
        if why is not None:
            log.warning("scan %d skipped: %s", i, why)
            skipped.append({"scan": i, "reason": why})
            odo.skip(inc)
        if progress:
            progress(1)
    if colors.clouds and colors.uncoloured:
        log.warning("%d keyframe scan(s) without colour: the map is written without colours", colors.uncoloured)
        colors.clouds = {}
    return odo.result(), skipped, colors.clouds


class _OnlineGraph:
    """iSAM2 over the graph as far as the loop search has come: accepted loops move the estimate the next
    candidates are searched around (the odometry's drift would otherwise widen every later search)."""

    def __init__(self, graph: PoseGraph):
        import gtsam

        from mapfuse.mapping.posegraph import _prior_noise

        self.gtsam, self.graph = gtsam, graph
        self.est = np.array([graph.poses[i] for i in range(len(graph.poses))])
        self.isam = gtsam.ISAM2(gtsam.ISAM2Params())
        fg, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        fg.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(self.est[0]), _prior_noise(gtsam, 3)))
        v.insert(0, gtsam.Pose3(self.est[0]))
        self.isam.update(fg, v)
        self.added = 0

    def _factor(self, e: Edge):
        from mapfuse.mapping.posegraph import _noise

        return self.gtsam.BetweenFactorPose3(e.i, e.j, self.gtsam.Pose3(e.measurement), _noise(self.gtsam, e, 3))

    def extend(self, k: int) -> None:
        """Odometry factors up to vertex k (edge m - 1 joins m - 1 and m), new vertices chained from the estimate."""
        if k <= self.added:
            return
        fg, v = self.gtsam.NonlinearFactorGraph(), self.gtsam.Values()
        for m in range(self.added + 1, k + 1):
            e = self.graph.edges[m - 1]
            fg.add(self._factor(e))
            self.est[m] = self.est[m - 1] @ e.measurement
            v.insert(m, self.gtsam.Pose3(self.est[m]))
        self.isam.update(fg, v)
        self.added = k

    def add_loops(self, edges: list[Edge]) -> None:
        fg = self.gtsam.NonlinearFactorGraph()
        for e in edges:
            fg.add(self._factor(e))
        self.isam.update(fg, self.gtsam.Values())
        self.isam.update()
        cur = self.isam.calculateEstimate()
        for m in range(self.added + 1):
            self.est[m] = cur.atPose3(m).matrix()


def search_loops(odo: Odometry3DResult, graph: PoseGraph, cfg: MapConfig) -> list[LoopCheck3D]:
    lc = cfg.loops3d
    det = LoopDetector3D(lc, odo.voxel_size, odo.max_range, cfg.odometry3d.num_threads)
    online = _OnlineGraph(graph)
    dist, rot = path_travel(odo.poses)
    kfs = odo.keyframes
    checks: list[LoopCheck3D] = []
    for qn, k in enumerate(kfs):
        det.describe(int(k), odo.keyframe_points[int(k)])
        old = kfs[:max(qn - lc.min_keyframe_gap, 0)]
        far = (dist[k] - dist[old] >= max(lc.min_travel, 1e-12)) | (rot[k] - rot[old] >= lc.min_rotation_travel_deg)
        old = old[far]
        if not len(old):
            continue
        online.extend(int(k))
        est = online.est
        accepted = []
        for j, source, d, T0 in det.candidates(int(k), old, est, dist):
            chk = det.verify(int(k), j, odo.keyframe_points[int(k)], odo.keyframe_points[j], T0, source, d,
                             tf.invert(est[j]) @ est[k], float(dist[k] - dist[j]))
            checks.append(chk)
            if chk.accepted:
                cov = np.array(chk.covariance) * lc.covariance_inflation
                info = _information(cov, lc.sigma_floor_m, np.deg2rad(lc.sigma_floor_deg))
                accepted.append(Edge(j, int(k), np.array(chk.relative_pose), info, "loop", lc.robust_kernel,
                                     lc.robust_scale))
        if accepted:
            graph.edges.extend(accepted)
            online.add_loops(accepted)
    return checks


def map_scans(scans: Iterable[tuple[PointCloud | None, str | None]], stamps: np.ndarray, cfg: MapConfig,
              prior: np.ndarray | None = None, progress=None) -> Mapping3DResult:
    t0 = time.perf_counter()
    odo, skipped, keyframe_colors = run_odometry(scans, cfg, prior, progress)
    if len(odo.poses) != len(stamps):
        raise InputError(f"{len(odo.poses)} scans but {len(stamps)} stamps")
    t1 = time.perf_counter()
    graph = odometry_graph(odo.poses, odo.covariances, cfg)
    loops = search_loops(odo, graph, cfg) if cfg.loops3d.enabled and len(odo.keyframes) > 2 else []
    t2 = time.perf_counter()
    opt, poses = None, odo.poses.copy()
    if any(e.kind == "loop" for e in graph.edges):
        pg = cfg.posegraph
        opt = optimize(graph, "lm", pg.max_iterations, pg.relative_error_tol, pg.absolute_error_tol)
        poses = np.array([opt.graph.poses[i] for i in range(len(poses))])
    t3 = time.perf_counter()
    return Mapping3DResult(np.asarray(stamps, float), odo.poses, poses, odo, loops,
                           opt.graph if opt is not None else graph, opt,
                           {"odometry": t1 - t0, "loop_search": t2 - t1, "optimisation": t3 - t2}, skipped,
                           keyframe_colors)


def map_cloud_3d(result: Mapping3DResult, voxel: float) -> PointCloud:
    """The keyframe scans placed by the final poses, voxelised (mean colour per voxel when the scans have colour)."""
    kfs = [int(k) for k in result.odometry.keyframes]
    cols = result.keyframe_colors
    if cols and all(k in cols for k in kfs):
        pts = np.vstack([tf.apply(result.poses[k], cols[k].points) for k in kfs])
        return voxel_grid(PointCloud(pts, colors=np.vstack([cols[k].colors for k in kfs])), voxel)
    kp = result.odometry.keyframe_points
    pts = np.vstack([tf.apply(result.poses[k], kp[k]) for k in kfs])
    return voxel_grid(PointCloud(pts), voxel)
