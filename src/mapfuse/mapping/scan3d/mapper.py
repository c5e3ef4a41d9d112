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
from typing import TYPE_CHECKING, Callable, Iterable

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import InputError
from mapfuse.filters.grid import voxel_grid
from mapfuse.mapping.posegraph import Edge, OptimizationResult, PoseGraph, optimize
from mapfuse.mapping.scan3d.loops import LoopCheck3D, LoopDetector3D, path_travel
from mapfuse.mapping.scan3d.odometry import Odometry3D, Odometry3DResult

if TYPE_CHECKING:  # the mapping section holds both mappers' settings; only its type is needed here
    from mapfuse.mapping.config import MapConfig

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
    loop_weights: dict | None = None  # calibrate_weights' fit (None: the registration covariances were kept)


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


def _submap(odo: Odometry3DResult, j: int, half_width: int) -> np.ndarray:
    """The keyframe scans within half_width keyframes of keyframe j, placed by the odometry in j's frame."""
    kfs = [int(k) for k in odo.keyframes]
    i = kfs.index(int(j))
    Tj = tf.invert(odo.poses[j])
    return np.vstack([tf.apply(Tj @ odo.poses[m], odo.keyframe_points[m])
                      for m in kfs[max(i - half_width, 0):i + half_width + 1]])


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
            det.refine(chk, odo.keyframe_points[int(k)], j, lambda j=j: _submap(odo, j, lc.refine_submap_keyframes))
            checks.append(chk)
            if chk.accepted:
                cov = np.array(chk.covariance) * lc.covariance_inflation
                info = _information(cov, lc.sigma_floor_m, np.deg2rad(lc.sigma_floor_deg))
                accepted.append(Edge(j, int(k), np.array(chk.relative_pose), info, "loop", lc.uncalibrated_kernel,
                                     lc.uncalibrated_scale))
        if accepted:
            graph.edges.extend(accepted)
            online.add_loops(accepted)
    return checks


def calibrate_weights(graph: PoseGraph, poses: np.ndarray, cfg: MapConfig) -> dict | None:
    """Loop and odometry covariances from the accepted loops themselves: each loop's disagreement with the
    odometry between its ends is the loop's own error plus the odometry's drift over the path between them,
    so the squared disagreement (translation, rotation) against that path gives the loop variance (where
    the path is shortest) and the odometry's drift variance per metre (the growth beyond). The registration
    covariances are far too confident for both (hku2 / hkumb: the reference's increments sit at a chi-square
    median of 40-72 per step, its loops at 15-23 after a x4 inflation; a scan registered to the map is not
    a sum of independent point residuals) and their ratio decides where a loop's correction goes. With
    them, loops made the ATE worse on both shared sequences at every inflation tried (1-1024). The graph's
    loop and odometry edges get isotropic covariances from the fit (a failed or bridged step keeps its
    stand-in covariance), never below loops3d.calibrated_floor_m / _deg. bench/suites/mapping3d_real.py on
    one odometry: hku2 ATE 0.0596 -> 0.0567 m (odometry alone 0.0566), hkumb 0.0906 -> 0.0760 (0.0762);
    a synthetic two-lap drift of 1.45 m with 5 wrong loops: 0.18 m (tests/mapping/test_mapping3d.py).
    Returns the fit, or None (graph unchanged) with fewer than loops3d.calibrate_min_loops loops."""
    lc = cfg.loops3d
    loops = [e for e in graph.edges if e.kind == "loop"]
    if lc.calibrate_min_loops <= 0 or len(loops) < lc.calibrate_min_loops:
        return None
    dist, _ = path_travel(poses)
    rows = []
    for e in loops:
        E = tf.invert(tf.invert(poses[e.i]) @ poses[e.j]) @ e.measurement
        rows.append((abs(dist[e.j] - dist[e.i]), float(E[:3, 3] @ E[:3, 3]), float(np.sum(tf.so3_log(E[:3, :3]) ** 2))))
    rows = np.array(rows)
    A = np.c_[np.ones(len(rows)), rows[:, 0]]
    span = rows[:, 0]
    short = span <= np.percentile(span, 25)
    fits, inliers = [], []
    for d2 in (rows[:, 1], rows[:, 2]):
        # medians, not least squares: a wrong loop that passed the checks (metres off) would dominate a fit
        # of squares, and a drift that is not a random walk (a rotation error moving positions by the lever
        # of the path) bends the line until the intercept, the loops' own error, goes to zero. The loop
        # variance: the median over the shortest quarter of the loops (their drift is least); the drift: the
        # median of the remainder per metre. Loops beyond the 99 % chi-square (3 axes) of that model are
        # left out of the next estimate until the set settles
        keep = d2 <= 10.0 * np.median(d2) + 1e-18
        for _ in range(10):
            a = float(np.median(d2[keep & short])) if np.any(keep & short) else float(np.median(d2[keep]))
            rest = keep & ~short & (span > 0)
            b = float(np.median(np.maximum(d2[rest] - a, 0.0) / span[rest])) if np.any(rest) else 0.0
            c = np.array([a, b])
            new = d2 <= (11.34 / 3.0) * np.maximum(A @ c, 1e-18)
            if new.sum() < 3 or np.array_equal(new, keep):
                break
            keep = new
        fits.append(c / 3.0)  # per axis
        inliers.append(keep)
    ct, cr = fits
    consistent = inliers[0] & inliers[1]
    fm, fr = lc.calibrated_floor_m ** 2, np.deg2rad(lc.calibrated_floor_deg) ** 2
    loop_cov = np.diag([max(cr[0], fr)] * 3 + [max(ct[0], fm)] * 3)
    loop_info = np.linalg.inv(loop_cov[np.ix_(_G2O, _G2O)])
    failed = (0.5 * cfg.odometry3d.failed_sigma_m) ** 2
    n = 0
    for e in graph.edges:
        if e.kind == "loop":
            e.information = loop_info.copy()
            # the robust kernel judges the loop's residual in its own sigmas, where the drift the loop is there
            # to correct already counts many: a loop the fit explains (within its 99 % bound) keeps full
            # weight at the odometry's poses, the others start at robust_scale
            chi2 = rows[n, 1] / loop_cov[3, 3] + rows[n, 2] / loop_cov[0, 0]
            e.robust = lc.robust_kernel
            e.robust_scale = max(lc.robust_scale, 2.0 * chi2) if consistent[n] else lc.robust_scale
            n += 1
            continue
        if np.linalg.inv(e.information)[0, 0] >= failed:  # a bridged or failed step keeps its stand-in
            continue
        step = float(np.linalg.norm(e.measurement[:3, 3]))
        e.information = np.diag(1.0 / np.r_[[max(ct[1] * step, fm)] * 3, [max(cr[1] * step, fr)] * 3])
    return {"loops": len(loops), "consistent_loops": int(consistent.sum()),
            "loop_sigma_m": float(np.sqrt(loop_cov[3, 3])),
            "loop_sigma_deg": float(np.degrees(np.sqrt(loop_cov[0, 0]))),
            "odometry_drift_m_per_sqrt_m": float(np.sqrt(ct[1])),
            "odometry_drift_deg_per_sqrt_m": float(np.degrees(np.sqrt(cr[1])))}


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
    opt, poses, weights = None, odo.poses.copy(), None
    if any(e.kind == "loop" for e in graph.edges):
        weights = calibrate_weights(graph, odo.poses, cfg)
        if weights is not None:
            log.info("loop and odometry weights from %d loops: %s", weights["loops"], weights)
        pg = cfg.posegraph
        opt = optimize(graph, "lm", pg.max_iterations, pg.relative_error_tol, pg.absolute_error_tol)
        poses = np.array([opt.graph.poses[i] for i in range(len(poses))])
    t3 = time.perf_counter()
    return Mapping3DResult(np.asarray(stamps, float), odo.poses, poses, odo, loops,
                           opt.graph if opt is not None else graph, opt,
                           {"odometry": t1 - t0, "loop_search": t2 - t1, "optimisation": t3 - t2}, skipped,
                           keyframe_colors, weights)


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
