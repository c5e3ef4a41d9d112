"""Localisation of a 3D scan sequence on a fixed prior map (the panoramic-camera thesis's localisation mode, in 3D).

The prior map (e.g. the map.ply of `mapfuse map`) is prepared for registration once (PreparedCloud:
tree and surface covariances) and never changes. The first pose comes from the coarse-to-fine
pipeline (global registration with its trust checks; a given initial pose is one more start) and is
refused when not trusted; every later scan is predicted by constant velocity and registered against
the map inside the adaptive correspondence threshold of the odometry. A registration that fails, is
degenerate or explains too little of the scan is never accepted: the prediction bridges it with the
failed covariance and the event is counted; after ``relocalize_after`` such scans in a row the pose is
searched over the whole map again.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.cloud import PointCloud, as_points
from mapfuse.core.errors import InputError, MapfuseError, RegistrationError
from mapfuse.geometry.voxel import voxel_downsample
from mapfuse.mapping.scan3d.config import Localize3DConfig, Odometry3DConfig
from mapfuse.mapping.scan3d.deskew import deskew, normalized_stamps
from mapfuse.mapping.scan3d.odometry import MIN_SCAN_POINTS, body_covariance, check_config, scales_from_first_scan
from mapfuse.registration import FineConfig, GlobalConfig, PreparedCloud, register, register_coarse_to_fine

log = logging.getLogger(__name__)


@dataclass
class Localization3DResult:
    poses: np.ndarray  # (N, 4, 4) T_map_sensor, one per input scan
    covariances: np.ndarray  # (N, 6, 6) right perturbation (body frame), rx ry rz tx ty tz
    fitness: np.ndarray  # (N,) fraction of the scan within map_fitness_voxels of the map; 0 where bridged
    localised: np.ndarray  # (N,) bool: the scan's own registration was accepted
    times_s: np.ndarray
    events: dict = field(default_factory=dict)
    initial: dict | None = None  # the first pose's search: the pipeline's verdict
    relocalisations: list[dict] = field(default_factory=list)
    skipped: list[dict] = field(default_factory=list)
    voxel_size: float = 0.0
    max_range: float = 0.0
    map_points: int = 0


def _failed_covariance(cfg: Odometry3DConfig) -> np.ndarray:
    r, t = np.deg2rad(cfg.failed_sigma_deg) ** 2, cfg.failed_sigma_m ** 2
    return np.diag([r, r, r, t, t, t])


class Localizer3D:
    """Scan-to-map tracking against a fixed map, fed one scan at a time."""

    def __init__(self, map_points: PointCloud | np.ndarray, cfg: Odometry3DConfig | None = None,
                 loc_cfg: Localize3DConfig | None = None, initial_pose: np.ndarray | None = None):
        self.cfg = cfg or Odometry3DConfig()
        self.loc = loc_cfg or Localize3DConfig()
        check_config(self.cfg)
        pts = np.asarray(as_points(map_points), float)
        if len(pts) < MIN_SCAN_POINTS or not np.all(np.isfinite(pts)):
            raise InputError(f"the prior map has {len(pts)} finite points; too few to localise in")
        self.map_raw = pts
        self.initial_pose = None if initial_pose is None else np.asarray(initial_pose, float)
        if self.initial_pose is not None and self.initial_pose.shape != (4, 4):
            raise InputError(f"the initial pose must be 4 x 4, got {self.initial_pose.shape}")
        self.target: PreparedCloud | None = None
        self.poses: list[np.ndarray] = []
        self.covs: list[np.ndarray] = []
        self.fitness: list[float] = []
        self.ok: list[bool] = []
        self.times: list[float] = []
        self.delta = np.eye(4)
        self.failed_run = 0
        self.initial: dict | None = None
        self.relocalisations: list[dict] = []
        self.events = {"registration_failed": 0, "degenerate": 0, "low_fitness": 0, "off_map": 0, "not_converged": 0,
                       "skipped_scans": 0, "relocalisations": 0, "relocalisations_untrusted": 0, "deskewed_scans": 0}

    # ------------------------------------------------------------ set-up from the first scan
    def _init(self, scan: np.ndarray) -> None:
        cfg = self.cfg
        self.max_range, self.voxel, self.threshold = scales_from_first_scan(cfg, scan)
        # the map is prepared once: tree and covariances serve every scan
        self.target = PreparedCloud.prepare(self.map_raw, cfg.source_voxel_factor * self.voxel,
                                            k_neighbors=cfg.k_neighbors, num_threads=cfg.num_threads)
        if len(self.target) < cfg.k_neighbors:
            raise InputError(f"the prior map has {len(self.target)} points at voxel {self.voxel:.3g} m; too few")
        self.map_global = voxel_downsample(self.map_raw, self.voxel)  # the global search's (features are coarse)

    def map_fitness(self, pts: np.ndarray, pose: np.ndarray) -> float:
        """Fraction of ``pts`` (sensor frame) that lands within map_fitness_voxels x voxel of the map at ``pose``."""
        _, d2 = self.target.tree.nearest(tf.apply(pose, pts) - self.target.offset)
        return float(np.mean(d2 <= (self.loc.map_fitness_voxels * self.voxel) ** 2))

    def _crop(self, pts: np.ndarray) -> np.ndarray:
        r2 = np.einsum("ij,ij->i", pts, pts)
        return pts[(r2 >= self.cfg.min_range ** 2) & (r2 <= self.max_range ** 2)]

    # ------------------------------------------------------------ the whole-map search
    def search(self, pts: np.ndarray, init: np.ndarray | None):
        """Coarse-to-fine against the whole map: (pose, covariance, verdict dict); the pose None unless trusted."""
        cfg = self.cfg
        gcfg = GlobalConfig(num_threads=cfg.num_threads,
                            source_viewpoint=(0.0, 0.0, 0.0) if cfg.sensor_at_origin else None)
        try:
            r = register_coarse_to_fine(voxel_downsample(pts, self.voxel), self.map_global, init=init,
                                        with_scale=False, global_config=gcfg,
                                        fine_config=FineConfig(method=cfg.method, num_threads=cfg.num_threads,
                                                               max_iterations=cfg.global_max_iterations),
                                        min_fitness=self.loc.min_initial_fitness)
        except MapfuseError as exc:
            return None, None, {"trusted": False, "reason": str(exc)}
        verdict = {"trusted": bool(r.trustworthy), "reason": r.reason, "chosen": r.chosen,
                   "fitness": r.fine_result.fitness, "inlier_rmse": r.fine_result.inlier_rmse,
                   "T_map_sensor": r.T_target_source.tolist()}
        if r.global_result is not None:
            verdict["global"] = {k: getattr(r.global_result, k) for k in ("fitness", "coverage", "consensus",
                                                                          "ambiguity", "reason")}
        if not r.trustworthy:
            return None, None, verdict
        fit = self.map_fitness(voxel_downsample(pts, self.cfg.source_voxel_factor * self.voxel), r.T_target_source)
        verdict["map_fitness"] = fit
        if fit < self.loc.min_map_fitness:
            verdict.update(trusted=False, reason=f"{fit:.2f} of the scan within {self.loc.map_fitness_voxels:g} voxel "
                           f"of the map (need {self.loc.min_map_fitness:g})")
            return None, None, verdict
        return r.T_target_source, body_covariance(r.fine_result, r.T_target_source), verdict

    # ------------------------------------------------------------ one scan
    def skip(self) -> None:
        """A scan that could not be read stands at the prediction (one pose per input scan)."""
        if not self.poses:
            raise InputError("the first scan of the sequence is unusable")
        self._append(self.poses[-1] @ self.delta, _failed_covariance(self.cfg), 0.0, False, time.perf_counter())
        self.events["skipped_scans"] += 1

    def add(self, cloud: PointCloud | np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        raw = np.asarray(as_points(cloud), float)
        if self.target is None:
            self._init(raw)
        # per-point stamps: the sweep moved to its middle with the velocity of the last two localised scans
        s = normalized_stamps(raw, cloud.timestamps if isinstance(cloud, PointCloud) else None, self.cfg.deskew)
        if s is not None and len(self.ok) >= 2 and self.ok[-1] and self.ok[-2]:
            raw = deskew(raw, s, self.delta)
            self.events["deskewed_scans"] += 1
        pts = self._crop(raw)
        if len(pts) < MIN_SCAN_POINTS:
            raise InputError(f"scan has {len(pts)} points within range {self.cfg.min_range}..{self.max_range:.3g} m "
                             f"(need {MIN_SCAN_POINTS})")
        if not self.poses:
            pose, cov, verdict = self.search(pts, self.initial_pose)
            self.initial = verdict
            if pose is None:
                where = "at the initial pose" if self.initial_pose is not None else "anywhere in the map"
                raise RegistrationError(f"the first scan was not localised {where}: {verdict['reason']}")
            self._append(pose, cov, float(verdict["map_fitness"]), True, t0)
            return pose
        pred = self.poses[-1] @ self.delta
        pose, cov, fit, ok = self._track(pts, pred)
        if ok:
            self.threshold.update(tf.invert(pred) @ pose, tf.invert(self.poses[-1]) @ pose)
            self.failed_run = 0
        else:
            self.failed_run += 1
            if self.failed_run >= self.loc.relocalize_after:
                pose, cov, fit, ok = self._relocalise(pts, pred, pose, cov)
        self._append(pose, cov, fit, ok, t0)
        return pose

    def _append(self, pose, cov, fit, ok, t0) -> None:
        # the velocity is learnt from two localised scans in a row only: the step from a bridged pose to a
        # recovered one is the bridge's error, not the motion (the body-frame step before the gap still is)
        if self.poses and ok and self.ok[-1]:
            self.delta = tf.invert(self.poses[-1]) @ pose
        self.poses.append(pose)
        self.covs.append(cov)
        self.fitness.append(fit)
        self.ok.append(ok)
        self.times.append(time.perf_counter() - t0)

    def _relocalise(self, pts, pred, pose, cov):
        self.events["relocalisations"] += 1
        found, fcov, verdict = self.search(pts, pred)
        self.relocalisations.append({"scan": len(self.poses), **verdict})
        if found is None:
            self.events["relocalisations_untrusted"] += 1
            return pose, cov, 0.0, False
        self.failed_run = 0
        return found, fcov, float(verdict["map_fitness"]), True

    def _track(self, pts: np.ndarray, pred: np.ndarray):
        cfg = self.cfg
        fcfg = FineConfig(method=cfg.method, max_correspondence_distance=self.threshold.value, voxel_size=None,
                          kernel="none", max_iterations=cfg.max_iterations, k_neighbors=cfg.k_neighbors,
                          translation_tolerance=cfg.convergence_translation_factor * self.voxel,
                          rotation_tolerance_rad=float(np.deg2rad(cfg.convergence_rotation_deg)),
                          num_threads=cfg.num_threads)
        failed = (pred, _failed_covariance(cfg), 0.0, False)
        try:
            src = PreparedCloud.prepare(pts, cfg.source_voxel_factor * self.voxel, k_neighbors=cfg.k_neighbors,
                                        num_threads=cfg.num_threads)
            if len(src) < max(cfg.k_neighbors, MIN_SCAN_POINTS // 5):
                raise InputError(f"{len(src)} points after downsampling")
            r = register(src, self.target, init=pred, config=fcfg)
        except MapfuseError as exc:
            log.info("scan %d: registration failed (%s); the prediction stands in", len(self.poses), exc)
            self.events["registration_failed"] += 1
            return failed
        if r.degenerate:
            self.events["degenerate"] += 1
            return failed
        if r.fitness < cfg.min_fitness:
            self.events["low_fitness"] += 1
            return failed
        fit = self.map_fitness(src.points + src.offset, r.T_target_source)
        if fit < self.loc.min_map_fitness:  # slid into a wrong basin that only the wide threshold accepts
            self.events["off_map"] += 1
            return failed
        if not r.converged:
            self.events["not_converged"] += 1
        return r.T_target_source, body_covariance(r, r.T_target_source), fit, True

    def result(self) -> Localization3DResult:
        return Localization3DResult(np.array(self.poses), np.array(self.covs), np.array(self.fitness),
                                    np.array(self.ok, bool), np.array(self.times), dict(self.events), self.initial,
                                    list(self.relocalisations), [], getattr(self, "voxel", 0.0),
                                    getattr(self, "max_range", 0.0), 0 if self.target is None else len(self.target))


def localize_scans(scans: Iterable[tuple[PointCloud | None, str | None]], map_points: PointCloud | np.ndarray,
                   cfg: Odometry3DConfig | None = None, loc_cfg: Localize3DConfig | None = None,
                   initial_pose: np.ndarray | None = None,
                   progress: Callable[[int], None] | None = None) -> Localization3DResult:
    """Track the scans (sensor frame, as `scan_sequence` / `rgbd_sequence` yield them) in the map.

    A scan given as (None, why) or with too few points is skipped (the prediction stands in) and
    listed; the first scan must localise, or the whole run is refused."""
    loc = Localizer3D(map_points, cfg, loc_cfg, initial_pose)
    skipped = []
    for i, (cloud, why) in enumerate(scans):
        if cloud is not None:
            try:
                loc.add(cloud)
                why = None
            except InputError as exc:
                if i == 0:
                    raise InputError(f"scan 0: {exc}") from None
                why = str(exc)
        elif i == 0:
            raise InputError(f"scan 0: {why}")
        if why is not None:
            log.warning("scan %d skipped: %s", i, why)
            skipped.append({"scan": i, "reason": why})
            loc.skip()
        if progress:
            progress(1)
    res = loc.result()
    res.skipped = skipped
    return res
