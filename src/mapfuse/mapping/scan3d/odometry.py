"""3D LiDAR / depth odometry: scan-to-local-map registration (KISS-ICP's pipeline, FGICP by default).

Per scan: deskew with the last motion, crop to the sensor's range, downsample, predict the pose
(constant velocity, or an odometry prior's increment when one is given), register the scan against
the voxel-hashed local map with mapfuse's registration inside an adaptive correspondence threshold
(3 sigma of the prediction's past errors), and at keyframes add the scan to the map and forget the far
voxels. A failed or degenerate registration is never accepted: the prediction stands in with a large
covariance and the event is counted.

FGICP (the default) runs on the voxel hash itself (hashed_fgicp, point_hash): the correspondence is the
nearest map point in the 27 cells around the moved scan point, the scan's normals come from a hash k-NN
each scan, and a map point's normal is estimated when it enters the map (``refresh_map_normals``: also
re-estimated wherever a keyframe changed its k nearest): no k-d tree is built, for the scan or the map.
GICP and point-to-plane register through mapfuse's ``register`` against a PreparedCloud of the map (a
k-d tree rebuilt at keyframes).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import InputError, MapfuseError
from mapfuse.geometry.voxel import voxel_downsample
from mapfuse.mapping.local_map import MapCovariances, MapNormals, VoxelHashMap, voxel_keys
from mapfuse.mapping.point_hash import PointHash
from mapfuse.mapping.scan3d.config import Odometry3DConfig
from mapfuse.mapping.scan3d.deskew import deskew, normalized_stamps
from mapfuse.mapping.scan3d.hashed_fgicp import HashedTarget, register_hashed_fgicp
from mapfuse.registration import FineConfig, GlobalConfig, PreparedCloud, register, register_coarse_to_fine
from mapfuse.registration.downsample import voxel_downsample as compiled_voxel_downsample
from mapfuse.registration.kdtree import KdTree

log = logging.getLogger(__name__)

METHODS_3D = ("fgicp", "gicp", "p2plane")
GLOBAL_MODES = ("never", "on_failure", "always")
MIN_SCAN_POINTS = 50


@dataclass
class Odometry3DResult:
    poses: np.ndarray  # (N, 4, 4) T_world_sensor, one per input scan
    covariances: np.ndarray  # (N, 6, 6) right-perturbation (body frame), order rx ry rz tx ty tz
    keyframes: np.ndarray  # indices of the scans that entered the map
    keyframe_points: dict[int, np.ndarray]  # keyframe index -> its scan in the sensor frame (map voxel)
    times_s: np.ndarray  # per-scan wall time
    events: dict = field(default_factory=dict)
    max_map_points: int = 0
    voxel_size: float = 0.0
    max_range: float = 0.0
    thresholds: np.ndarray | None = None  # the correspondence threshold each scan used
    stage_s: dict = field(default_factory=dict)  # wall seconds per stage, summed over the scans
    # [first, last] scan of each run of lost_after or more doubtful scans in a row (tracking lost: the pose
    # stood at the last trusted one, not predicted forward)
    lost_spans: list = field(default_factory=list)


class AdaptiveThreshold:
    """KISS-ICP: the correspondence distance is 3 sigma of how far the prediction has been off."""

    def __init__(self, initial: float, minimum: float, maximum: float, min_motion: float, max_range: float):
        self.initial, self.minimum, self.maximum = initial, minimum, maximum
        self.min_motion, self.max_range = min_motion, max_range
        self.sse, self.n = 0.0, 0

    def update(self, correction: np.ndarray, motion: np.ndarray) -> None:
        if np.linalg.norm(motion[:3, 3]) < self.min_motion and _angle(motion) * self.max_range < self.min_motion:
            return
        err = 2.0 * self.max_range * np.sin(_angle(correction) / 2.0) + np.linalg.norm(correction[:3, 3])
        self.sse += err * err
        self.n += 1

    @property
    def value(self) -> float:
        if self.n == 0:
            return self.initial
        return float(np.clip(3.0 * np.sqrt(self.sse / self.n), self.minimum, self.maximum))


def orthonormalized(T: np.ndarray) -> np.ndarray:
    """``T`` with its rotation replaced by the nearest rotation matrix (SVD): products of poses lose
    orthogonality in the last bits each time, and unchecked the error doubles with each scan (GICP's poses
    reached a non-positive determinant after ~300 scans)."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] = -U[:, -1]
        R = U @ Vt
    out = np.array(T, dtype=float, copy=True)
    out[:3, :3] = R
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def one_per_cell(points: np.ndarray, cell: float) -> np.ndarray:
    """Indices of the first point in each occupied cubic cell of ``cell`` (ascending)."""
    _, first = np.unique(voxel_keys(points, cell), return_index=True)
    return np.sort(first)


def _is_identity(T: np.ndarray) -> bool:
    return bool(np.allclose(T, np.eye(4), atol=1e-12))


def _angle(T: np.ndarray) -> float:
    return float(np.arccos(np.clip((np.trace(T[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))


def body_covariance(result, T_world_sensor: np.ndarray) -> np.ndarray:
    """The registration's covariance (left, world axes, about a point) as a right perturbation of the pose."""
    cov = result.covariance_at(T_world_sensor[:3, 3])[:6, :6]
    B = np.zeros((6, 6))
    B[:3, :3] = B[3:, 3:] = T_world_sensor[:3, :3].T
    return B @ cov @ B.T


def _failed_covariance(cfg: Odometry3DConfig) -> np.ndarray:
    r, t = np.deg2rad(cfg.failed_sigma_deg) ** 2, cfg.failed_sigma_m ** 2
    return np.diag([r, r, r, t, t, t])


def check_config(cfg: Odometry3DConfig) -> None:
    if cfg.method not in METHODS_3D:
        raise InputError(f"odometry3d.method: unknown {cfg.method!r}; use one of {', '.join(METHODS_3D)}")
    if cfg.global_registration not in GLOBAL_MODES:
        raise InputError(f"odometry3d.global_registration: unknown {cfg.global_registration!r}; "
                         f"use one of {', '.join(GLOBAL_MODES)}")
    for name in ("voxel_size", "max_range", "keyframe_distance", "initial_threshold"):
        v = getattr(cfg, name)
        if v is not None and not (np.isfinite(v) and v > 0):
            raise InputError(f"odometry3d.{name} must be a positive number, got {v!r}")


def scales_from_first_scan(cfg: Odometry3DConfig, pts: np.ndarray) -> tuple[float, float, AdaptiveThreshold]:
    """What the config leaves to the data, from the first scan (sensor frame): the range (99th percentile),
    the voxel (1 % of it) and the adaptive correspondence threshold built on them."""
    max_range = float(cfg.max_range or np.percentile(np.linalg.norm(pts, axis=1), 99))
    if max_range <= 0:
        raise InputError("the first scan has all its points at the sensor origin")
    voxel = float(cfg.voxel_size or max_range / 100.0)
    threshold = AdaptiveThreshold(float(cfg.initial_threshold or 2.0 * voxel), cfg.min_threshold_factor * voxel,
                                  cfg.max_threshold_factor * voxel, float(cfg.min_motion_for_threshold or 0.1 * voxel),
                                  max_range)
    return max_range, voxel, threshold


class Odometry3D:
    """Scan-to-map odometry, fed one scan at a time (memory is the local map and the keyframe scans)."""

    def __init__(self, cfg: Odometry3DConfig | None = None):
        self.cfg = cfg or Odometry3DConfig()
        check_config(self.cfg)
        self.poses: list[np.ndarray] = []
        self.covs: list[np.ndarray] = []
        self.keyframes: list[int] = []
        self.keyframe_points: dict[int, np.ndarray] = {}
        self.times: list[float] = []
        self.thresholds: list[float] = []
        self.events = {"global_registrations": 0, "global_untrusted": 0, "registration_failed": 0, "degenerate": 0,
                       "low_fitness": 0, "not_converged": 0,
                       "skipped_scans": 0, "deskewed_scans": 0, "kept_out_of_map": 0, "doubtful": 0,
                       "tracking_lost": 0}
        self.failures_in_a_row = 0
        self.lost_spans: list[list[int]] = []  # [first, last] scan of each run of lost_after+ doubtful scans
        self._trusted_fitness: list[float] = []
        self.max_map_points = 0
        self.map: VoxelHashMap | None = None
        self._target: PreparedCloud | None = None
        self._last_kf = np.eye(4)
        self.delta = np.eye(4)
        self.threshold: AdaptiveThreshold | None = None
        self._map_covs = MapCovariances(self.cfg.k_neighbors)
        # FGICP reads the map from a voxel hash (no tree, normals kept across keyframes); the other
        # methods from a PreparedCloud for mapfuse's register
        self.hashed = self.cfg.method == "fgicp"
        self._map_normals = MapNormals(self.cfg.k_neighbors, self.cfg.refresh_map_normals)
        self._htarget: HashedTarget | None = None
        self._ctarget: HashedTarget | None = None  # the same map hashed at the coarse level's cell
        self.stage_s = dict.fromkeys(("deskew_crop", "downsample", "source_prep", "registration", "map_insert",
                                      "map_prep"), 0.0)

    # ------------------------------------------------------------ set-up from the first scan
    def _init(self, pts: np.ndarray) -> None:
        cfg = self.cfg
        self.max_range, self.voxel, self.threshold = scales_from_first_scan(cfg, pts)
        self.kf_distance = float(cfg.keyframe_distance or 3.0 * self.voxel)
        self.map = VoxelHashMap(3, self.voxel, cfg.max_points_per_voxel, cfg.map_radius_factor * self.max_range)

    def _crop(self, pts: np.ndarray) -> np.ndarray:
        r2 = np.einsum("ij,ij->i", pts, pts)
        return pts[(r2 >= self.cfg.min_range ** 2) & (r2 <= self.max_range ** 2)]

    def _fine_config(self, thr: float) -> FineConfig:
        cfg = self.cfg
        # voxel None: the prepared clouds' own (both carry the source voxel), no re-sampling, no spacing estimate
        return FineConfig(method=cfg.method, max_correspondence_distance=thr, voxel_size=None, kernel="none",
                          max_iterations=cfg.max_iterations, k_neighbors=cfg.k_neighbors,
                          translation_tolerance=cfg.convergence_translation_factor * self.voxel,
                          rotation_tolerance_rad=float(np.deg2rad(cfg.convergence_rotation_deg)),
                          num_threads=cfg.num_threads)

    # ------------------------------------------------------------ one scan
    def skip(self, prior_increment: np.ndarray | None = None) -> None:
        """A scan that could not be read stands at the prediction (one pose per input scan)."""
        t0 = time.perf_counter()
        if not self.poses:
            raise InputError("the first scan of the sequence is unusable")
        inc = self._forward_increment(prior_increment)
        self.poses.append(orthonormalized(self.poses[-1] @ inc))
        self.covs.append(_failed_covariance(self.cfg))
        self.thresholds.append(self.threshold.value)
        self.events["skipped_scans"] += 1
        self.times.append(time.perf_counter() - t0)

    def add(self, cloud: PointCloud | np.ndarray, prior_increment: np.ndarray | None = None) -> np.ndarray:
        """Register one scan (sensor frame); ``prior_increment`` (T_prev_current) replaces constant velocity."""
        t0 = time.perf_counter()
        cfg = self.cfg
        pts = cloud.points if isinstance(cloud, PointCloud) else np.asarray(cloud, float)
        stamps_raw = cloud.timestamps if isinstance(cloud, PointCloud) else None
        if self.map is None:
            self._init(pts)
        inc = self._forward_increment(prior_increment)
        s = normalized_stamps(pts, stamps_raw, cfg.deskew)
        if s is not None and self.poses and not _is_identity(inc):
            pts = deskew(pts, s, inc)
            self.events["deskewed_scans"] += 1
        pts = self._crop(pts)
        t1 = time.perf_counter()
        self.stage_s["deskew_crop"] += t1 - t0
        if len(pts) < MIN_SCAN_POINTS:
            raise InputError(f"scan has {len(pts)} points within range {cfg.min_range}..{self.max_range:.3g} m "
                             f"(need {MIN_SCAN_POINTS})")
        # compiled centroids (one hash pass, GIL released) instead of small_gicp's sort: ~4x faster per scan
        map_pts = compiled_voxel_downsample(pts, cfg.map_voxel_factor * self.voxel)
        self.stage_s["downsample"] += time.perf_counter() - t1
        if not self.poses:  # the first scan defines the map frame
            pose, cov, ok = np.eye(4), np.diag([1e-8] * 3 + [1e-8] * 3), True
        else:
            pred = orthonormalized(self.poses[-1] @ inc)
            thr = self.threshold.value
            pose, cov, ok = self._register(map_pts, self._predictions(pred), thr)
            if ok:  # a fallback's zero correction would shrink the threshold towards the next failure
                self.threshold.update(tf.invert(pred) @ pose, tf.invert(self.poses[-1]) @ pose)
            self._count_failure(not ok)
        pose = orthonormalized(pose)
        self.thresholds.append(self.threshold.value)
        i = len(self.poses)
        if self.poses:
            self.delta = orthonormalized(tf.invert(self.poses[-1]) @ pose)
        self.poses.append(pose)
        self.covs.append(cov)
        rel = tf.invert(self._last_kf) @ pose
        if not self.keyframes or np.linalg.norm(rel[:3, 3]) >= self.kf_distance or \
                np.degrees(_angle(rel)) >= cfg.keyframe_angle_deg:
            if ok:  # a doubtful scan would corrupt the map every later scan registers against
                self._insert(i, map_pts, pose)
            else:
                self.events["kept_out_of_map"] += 1
        self.times.append(time.perf_counter() - t0)
        return pose

    # ------------------------------------------------------------ predictions and their judgement
    def _forward_increment(self, prior_increment: np.ndarray | None) -> np.ndarray:
        """The motion predicted for the next scan: the prior's, else the last one (constant velocity), but
        none at all once ``lost_after`` scans in a row failed: their motion is not known, and repeating it
        runs the pose away while the scans stay out of the map."""
        if prior_increment is not None:
            return prior_increment
        return np.eye(4) if self.failures_in_a_row >= self.cfg.lost_after else self.delta

    def _predictions(self, pred: np.ndarray) -> list[np.ndarray]:
        """Where the registration starts: the prediction and, unless it is that already, no motion since the
        last pose (hand-held keyframes turn ~7 deg a step and reverse: constant velocity is then the worse one)."""
        out = [pred]
        if self.cfg.zero_motion_hypothesis and not np.allclose(pred, self.poses[-1], atol=1e-9):
            out.append(self.poses[-1].copy())
        return out

    def _count_failure(self, failed: bool) -> None:
        i = len(self.poses)
        if not failed:
            self.failures_in_a_row = 0
            return
        self.failures_in_a_row += 1
        if self.failures_in_a_row == self.cfg.lost_after:
            log.warning("scan %d: %d registrations in a row doubtful: the motion is no longer predicted forward",
                        i, self.failures_in_a_row)
            self.lost_spans.append([i - self.cfg.lost_after + 1, i])
            self.events["tracking_lost"] += 1
        elif self.failures_in_a_row > self.cfg.lost_after:
            self.lost_spans[-1][1] = i

    def _register(self, pts: np.ndarray, preds: list[np.ndarray], thr: float) -> tuple[np.ndarray, np.ndarray, bool]:
        """``pts``: the scan at the map's insertion voxel (finer than either registration needs). Trusted only
        when the best start's tight fitness says the scan fits as this sequence's scans usually do."""
        cfg = self.cfg
        if cfg.global_registration == "always":
            found = self._register_global(pts, preds[0])
            if found is not None:
                return (*found, True)
        t0 = time.perf_counter()
        try:
            src = self._prepare_source(pts)
        except MapfuseError as exc:
            return self._failed(exc, preds[0])
        self.stage_s["source_prep"] += time.perf_counter() - t0
        fit, pose, cov, ok = self._best_start(src, preds, thr)
        usual = self._usual_tight_fitness()
        floor = cfg.min_tight_fitness if usual is None else max(cfg.min_tight_fitness, cfg.doubtful_ratio * usual)
        trusted = ok and fit >= floor
        if ok and not trusted:
            self.events["doubtful"] += 1
        if not trusted and cfg.global_registration == "on_failure":
            found = self._register_global(pts, preds[0])
            if found is not None:
                found_fit = self._tight_fitness(src[0], found[0])
                if found_fit >= max(fit, floor):
                    self._trusted_fitness.append(found_fit)
                    return (*found, True)
        if trusted:
            self._trusted_fitness.append(fit)
            return pose, cov, True
        return pose, _failed_covariance(cfg), False

    def _best_start(self, src: tuple, preds: list[np.ndarray], thr: float):
        """(tight fitness, pose, covariance, registered) of the best registration from the predictions; the
        best prediction itself where none registers."""
        probe = src[0]
        fits = [self._tight_fitness(probe, p) for p in preds]
        best_fit, best_pose = max(zip(fits, preds), key=lambda fp: fp[0])
        best_cov, best_ok = _failed_covariance(self.cfg), False
        usual = self._usual_tight_fitness()
        coarse_first = True
        # before the usual is known (the first scans) a prediction that fits that share of the whole scan counts
        if fits[0] >= self.cfg.close_prediction_ratio * (usual if usual is not None else 1.0):
            # the prediction fits as the scans usually do before any registration: it is close, and
            # neither another start nor the coarse level's reach is needed (smooth motion: the cut-scan case;
            # a stationary stereo frame: 2.4 mm at a 0.24 m voxel, 5.1 mm through the coarse level)
            preds, coarse_first = preds[:1], False
        for pred in preds:
            pose, cov, ok = self._register_local(src, pred, thr, coarse_first)
            if not ok:
                continue
            fit = self._tight_fitness(probe, pose)
            if fit > best_fit or not best_ok:
                best_fit, best_pose, best_cov, best_ok = fit, pose, cov, True
        return best_fit, best_pose, best_cov, best_ok

    def _usual_tight_fitness(self) -> float | None:
        """The median tight fitness of the last trusted scans (None before there are enough): how well this
        sequence's scans fit its map (overlap and noise differ between sensors and places)."""
        recent = self._trusted_fitness[-self.cfg.usual_fitness_scans:]
        return float(np.median(recent)) if len(recent) >= self.cfg.usual_fitness_scans else None

    def _tight_fitness(self, probe: np.ndarray, pose: np.ndarray) -> float:
        """Fraction of ``probe`` (sensor frame) within ``tight_fitness_factor`` voxels of the map at ``pose``."""
        reach = self.cfg.tight_fitness_factor * self.voxel
        world = tf.apply(pose, probe)
        if self.hashed:
            if self._htarget is None:
                return 0.0
            _, d2 = self._htarget.hash.nearest(world, reach)
        else:
            if self._target is None:
                return 0.0
            _, d2 = self._target.tree.nearest(world - self._target.offset)
        return float(np.mean(d2 <= reach * reach))

    def _register_global(self, pts: np.ndarray, pred: np.ndarray):
        """Coarse-to-fine against the local map, the prediction one more start; None unless trusted."""
        cfg = self.cfg
        self.events["global_registrations"] += 1
        src = voxel_downsample(pts, self.voxel)  # the global stage's features need no finer cloud
        gcfg = GlobalConfig(num_threads=cfg.num_threads)
        if cfg.sensor_at_origin:  # the map's sensor: the last keyframe's (the nearest view of the map)
            gcfg = GlobalConfig(num_threads=cfg.num_threads, source_viewpoint=(0.0, 0.0, 0.0),
                                target_viewpoint=tuple(float(x) for x in self._last_kf[:3, 3]))
        try:
            r = register_coarse_to_fine(src, voxel_downsample(self.map.points, self.voxel), init=pred, with_scale=False,
                                        global_config=gcfg,
                                        fine_config=FineConfig(method=cfg.method, num_threads=cfg.num_threads,
                                                               max_iterations=cfg.global_max_iterations))
        except MapfuseError as exc:
            log.info("scan %d: global registration failed (%s)", len(self.poses), exc)
            self.events["global_untrusted"] += 1
            return None
        if not r.trustworthy:
            self.events["global_untrusted"] += 1
            return None
        return r.T_target_source, body_covariance(r.fine_result, r.T_target_source)

    def _prepare_source(self, pts: np.ndarray) -> tuple:
        """The scan as the registrations read it, once for all predictions: (points at the source voxel,
        their normals (FGICP) or the PreparedCloud (GICP, point-to-plane), a function giving the indices of
        one point per coarse cell)."""
        cfg = self.cfg
        v = cfg.source_voxel_factor * self.voxel
        if self.hashed:
            src = compiled_voxel_downsample(pts, v)
            if len(src) < max(cfg.k_neighbors, MIN_SCAN_POINTS // 5):
                raise InputError(f"{len(src)} points after downsampling")
            if self._htarget is None or len(self._htarget) < cfg.k_neighbors:
                raise InputError(f"the local map has {0 if self._htarget is None else len(self._htarget)} points")
            extra = PointHash(src, cfg.normal_cell_factor * v, cfg.num_threads).normals(np.arange(len(src)),
                                                                                     cfg.k_neighbors)[0]
        else:
            extra = PreparedCloud.prepare(pts, v, k_neighbors=cfg.k_neighbors, num_threads=cfg.num_threads)
            src = extra.original_points  # (PreparedCloud keeps its points centred)
            if len(src) < max(cfg.k_neighbors, MIN_SCAN_POINTS // 5):
                raise InputError(f"{len(src)} points after downsampling")
            if cfg.method != "p2plane":  # (p2plane needs no source surface)
                extra.raw_normals
        cell, cache = cfg.coarse_factor * self.voxel, {}

        def coarse_indices() -> np.ndarray:  # only when a coarse level runs (FGICP): a close prediction needs none
            if "sub" not in cache:
                cache["sub"] = one_per_cell(src, cell)
            return cache["sub"]

        return src, extra, coarse_indices

    def _register_local(self, src: tuple, pred: np.ndarray, thr: float, coarse_first: bool = True):
        """Coarse to fine from ``pred``: one point per coarse cell matched within the coarse cell (the reach a
        prediction 10-19 deg off needs), then the whole scan within ``thr``. (Fine only, from the same
        predictions, never fit better by more than 0.02 on hku2: 266 scans, bench/suites/mapping3d.py.)"""
        cfg = self.cfg
        t0 = time.perf_counter()
        coarse = cfg.coarse_factor * self.voxel
        try:
            if self.hashed:
                pts, normals, coarse_indices = src
                if coarse_first:
                    sub = coarse_indices()
                    start = self._fgicp(pts[sub], normals[sub], self._ctarget, pred, coarse).T_target_source
                else:
                    start = pred
                r = self._fgicp(pts, normals, self._htarget, start, thr)
            else:
                start = register(src[1], self._target, init=pred, config=self._fine_config(coarse)).T_target_source \
                    if coarse_first else pred
                r = register(src[1], self._target, init=start, config=self._fine_config(thr))
        except MapfuseError as exc:
            return self._failed(exc, pred)
        finally:
            self.stage_s["registration"] += time.perf_counter() - t0
        return self._judge(r, pred)

    def _fgicp(self, pts: np.ndarray, normals: np.ndarray, target: HashedTarget, init: np.ndarray, reach: float):
        cfg = self.cfg
        return register_hashed_fgicp(
            pts, normals, target, init, max_distance=reach, epsilon=cfg.fgicp_epsilon,
            max_iterations=cfg.max_iterations,
            translation_tolerance=cfg.convergence_translation_factor * self.voxel,
            rotation_tolerance_rad=float(np.deg2rad(cfg.convergence_rotation_deg)),
            degeneracy_ratio=cfg.degeneracy_ratio, min_correspondences=cfg.min_correspondences,
            num_threads=cfg.num_threads)

    def _failed(self, exc: MapfuseError, pred: np.ndarray):
        log.info("scan %d: registration failed (%s); the prediction stands in", len(self.poses), exc)
        self.events["registration_failed"] += 1
        return pred, _failed_covariance(self.cfg), False

    def _judge(self, r, pred: np.ndarray):
        cfg = self.cfg
        if r.degenerate:
            self.events["degenerate"] += 1
            return pred, _failed_covariance(cfg), False
        if r.fitness < cfg.min_fitness:
            self.events["low_fitness"] += 1
            return pred, _failed_covariance(cfg), False
        if not r.converged:
            self.events["not_converged"] += 1
        return r.T_target_source, body_covariance(r, r.T_target_source), True

    def _insert(self, i: int, map_pts: np.ndarray, pose: np.ndarray) -> None:
        t0 = time.perf_counter()
        cfg = self.cfg
        self.keyframes.append(i)
        self.keyframe_points[i] = map_pts
        self._last_kf = pose
        w = cfg.window_keyframes
        if w > 0:  # a sliding window: the map is made again from the last w keyframes
            self.map = VoxelHashMap(3, self.voxel, cfg.max_points_per_voxel, self.map.max_distance)
            for k in self.keyframes[-w:][::-1]:  # newest first: a full voxel keeps the newest points
                self.map.add(tf.apply(self.poses[k], self.keyframe_points[k]))
            self._map_covs.reset()
        else:
            world = tf.apply(pose, map_pts)
            # KISS-ICP's map resolution: a point nearer than the insertion voxel to one already in the
            # map adds nothing but work (the map stays ~4x smaller than with duplicates up to the cap)
            min_d2 = self.voxel ** 2 / cfg.max_points_per_voxel
            if self.hashed and self._htarget is not None and len(self.map):
                _, d2 = self._htarget.hash.nearest(world, np.sqrt(min_d2))
                world = world[d2 >= min_d2]
            elif self._target is not None and len(self.map):
                _, d2 = self._target.tree.nearest(world - self._target.offset)
                world = world[d2 >= min_d2]
            n_old = len(self.map)
            self.map.add(world)
        points_before = self.map.points
        self.map.forget_far(pose[:3, 3])
        kept = None if w > 0 else self.map.last_kept
        self.max_map_points = max(self.max_map_points, len(self.map))
        t1 = time.perf_counter()
        self.stage_s["map_insert"] += t1 - t0
        if self.hashed:
            if w > 0:
                n_old, removed = 0, np.empty((0, 3))
                self._map_normals.reset()
            else:
                removed = points_before[~kept] if kept is not None else np.empty((0, 3))
            hashed = PointHash(self.map.points, self.voxel, cfg.num_threads)
            normals = self._map_normals.update(hashed, self.map.points, n_old, kept, removed)
            self._htarget = HashedTarget(hashed, normals)
            # one map point per voxel: the coarse level's cells would otherwise hold ~100 points each
            sub = one_per_cell(self.map.points, self.voxel)
            self._ctarget = HashedTarget(PointHash(self.map.points[sub], cfg.coarse_factor * self.voxel,
                                                   cfg.num_threads), normals[sub])
            self.stage_s["map_prep"] += time.perf_counter() - t1
            return
        self._target = PreparedCloud(self.map.points, k_neighbors=cfg.k_neighbors, num_threads=cfg.num_threads,
                                     voxel_size=cfg.source_voxel_factor * self.voxel)
        if len(self.map) >= cfg.k_neighbors:
            # the unchanged part of the map keeps its covariances: a keyframe re-estimates only what it touched
            t = self._target
            covs = self._map_covs.update(t.points, t.tree, kept, pose[:3, 3] - t.offset, self.map.max_distance,
                                         lambda p: KdTree(p, cfg.num_threads))
            t.set_covariances(covs)
        else:  # too few points for k-NN: the registration says so; the next keyframe estimates all
            self._map_covs.reset()
        self.stage_s["map_prep"] += time.perf_counter() - t1

    def result(self) -> Odometry3DResult:
        return Odometry3DResult(np.array(self.poses), np.array(self.covs), np.array(self.keyframes, int),
                                self.keyframe_points, np.array(self.times), dict(self.events), self.max_map_points,
                                getattr(self, "voxel", 0.0), getattr(self, "max_range", 0.0),
                                np.array(self.thresholds), dict(self.stage_s), [list(s) for s in self.lost_spans])
