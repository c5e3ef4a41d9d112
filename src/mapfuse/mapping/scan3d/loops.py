"""3D loop closure: Scan Context and pose-estimate candidates, each verified by registration.

A candidate pair (query keyframe k, older keyframe j) comes from Scan Context (ring key pre-selection,
then the column-shift distance, whose best shift gives the yaw between the scans) or from the pose
estimate (j's position within a search radius that grows with the travel since j). Every candidate is
registered scan-to-scan (a wide pass, then a tight one) and accepted only when the trust checks pass:
fitness and inlier RMSE at the matching threshold (a screen only), no unconstrained direction, a pose
within the drift the odometry can have gathered since the candidate (plus a few voxels), the reverse
registration coming back to the same pose, enough of the query within half a voxel of the candidate's
points, and (sensors at their frame origins) no aligned points in space a sensor saw empty. Accepted
loops enter the pose graph with a robust kernel, so a false loop that passes cannot drag the graph alone.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.errors import InputError, MapfuseError
from mapfuse.mapping.scan3d.config import Loop3DConfig
from mapfuse.mapping.scan3d.odometry import body_covariance
from mapfuse.mapping.scan3d.scan_context import (
    ScanContext,
    ScanContextConfig,
    scan_context,
    scan_context_distance,
    shift_to_yaw,
)
from mapfuse.registration import FineConfig, PreparedCloud, register
from mapfuse.registration.kdtree import KdTree
from mapfuse.registration.visibility import alignment_violation

log = logging.getLogger(__name__)


@dataclass
class LoopCheck3D:
    query: int  # scan index
    candidate: int
    source: str  # scan_context | proximity
    sc_distance: float | None = None
    accepted: bool = False
    reason: str = ""
    fitness: float | None = None
    inlier_rmse: float | None = None
    free_space_violation: float | None = None
    relative_pose: list | None = None  # T_candidate_query
    covariance: list | None = None  # 6x6 right perturbation of T_candidate_query, rx ry rz tx ty tz
    estimate_change_m: float | None = None  # how far the verified pose is from the estimate
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "extra"} | self.extra


def _up_frame(points: np.ndarray, up_axis: int) -> np.ndarray:
    """Columns permuted so that the sensor's up axis is z (Scan Context works in the ground plane)."""
    order = [a for a in range(3) if a != up_axis] + [up_axis]
    return points[:, order]


def _yaw_about(up_axis: int, yaw: float) -> np.ndarray:
    R = tf.euler_zyx_to_matrix(0.0, 0.0, yaw)
    order = [a for a in range(3) if a != up_axis] + [up_axis]
    P = np.eye(3)[order]  # up-frame coordinates = P @ sensor coordinates
    return tf.make_transform(P.T @ R @ P)


class LoopDetector3D:
    def __init__(self, cfg: Loop3DConfig, voxel: float, max_range: float, num_threads: int = 2):
        self.cfg, self.voxel, self.max_range, self.num_threads = cfg, voxel, max_range, num_threads
        if cfg.robust_kernel not in ("none", "cauchy", "huber"):
            raise InputError(f"loops3d.robust_kernel: unknown {cfg.robust_kernel!r}; use none, cauchy or huber")
        if cfg.up_axis not in (0, 1, 2):
            raise InputError(f"loops3d.up_axis must be 0, 1 or 2, got {cfg.up_axis!r}")
        self.sc_cfg = ScanContextConfig(rings=cfg.sc_rings, sectors=cfg.sc_sectors,
                                        max_range=float(cfg.sc_max_range or max_range), min_points=cfg.sc_min_points)
        self.descriptors: dict[int, ScanContext] = {}
        self._prepared: dict[int, PreparedCloud] = {}
        self._trees: dict[int, KdTree] = {}  # of each keyframe's points as given (the tight fitness's target)

    def describe(self, k: int, points: np.ndarray) -> None:
        if self.cfg.scan_context:
            try:
                self.descriptors[k] = scan_context(_up_frame(points, self.cfg.up_axis), self.sc_cfg)
            except InputError:
                pass  # too few points for a descriptor: this keyframe is found by proximity only

    def _cloud(self, k: int, points: np.ndarray) -> PreparedCloud:
        if k not in self._prepared:
            # at the odometry's voxel: the loop's accuracy needs no more, the verification's time does
            self._prepared[k] = PreparedCloud.prepare(points, self.cfg.verify_voxel_factor * self.voxel, k_neighbors=self.cfg.verify_k_neighbors,
                                                    num_threads=self.num_threads)
        return self._prepared[k]

    def candidates(self, k: int, old: np.ndarray, est: np.ndarray,
                   travel: np.ndarray) -> list[tuple[int, str, float | None, np.ndarray]]:
        """(j, source, Scan Context distance, initial T_j_k) for the older keyframes ``old`` of query k."""
        cfg = self.cfg
        out: dict[int, tuple] = {}
        if cfg.scan_context and k in self.descriptors:
            have = [j for j in old if j in self.descriptors]
            if have:
                q = self.descriptors[k]
                rk = np.array([self.descriptors[j].ring_key for j in have])
                near = np.argsort(np.linalg.norm(rk - q.ring_key, axis=1))[:cfg.sc_ring_key_candidates]
                scored = []
                for n in near:
                    d, shift = scan_context_distance(self.descriptors[have[n]], q)
                    if d <= cfg.sc_max_distance:
                        scored.append((d, have[n], shift))
                for d, j, shift in sorted(scored)[:cfg.max_candidates]:
                    # position from the estimate would carry the drift; the yaw from the shift does not
                    T0 = _yaw_about(cfg.up_axis, shift_to_yaw(shift, self.sc_cfg.sectors))
                    out[int(j)] = (int(j), "scan_context", float(d), T0)
        if cfg.proximity:
            radius0 = float(cfg.search_radius or 10.0 * self.voxel)
            dist = np.linalg.norm(est[old, :3, 3] - est[k, :3, 3], axis=1)
            radius = radius0 + cfg.drift_per_metre * (travel[k] - travel[old])
            taken = 0
            for n in np.argsort(dist):
                if taken >= cfg.max_candidates:
                    break
                if dist[n] > radius[n]:  # an older keyframe farther away may still lie within its larger radius
                    continue
                j = int(old[n])
                taken += 1
                if j not in out:
                    out[j] = (j, "proximity", None, tf.invert(est[j]) @ est[k])
        return list(out.values())

    def _tree(self, k: int, points: np.ndarray) -> KdTree:
        if k not in self._trees:
            self._trees[k] = KdTree(np.asarray(points, float), self.num_threads)
        return self._trees[k]

    def verify(self, k: int, j: int, pts_k: np.ndarray, pts_j: np.ndarray, T0: np.ndarray, source: str,
               sc_distance: float | None, T_est: np.ndarray, travel: float | None = None) -> LoopCheck3D:
        """``T_est``: the pose estimate's T_j_k; ``travel``: the path between the two (m), which bounds how far
        the verified pose may be from the estimate (None: not checked, e.g. no estimate at all)."""
        cfg = self.cfg
        chk = LoopCheck3D(int(k), int(j), source, sc_distance)
        tree_j = self._tree(j, pts_j)
        src, tgt = self._cloud(k, pts_k), self._cloud(j, pts_j)
        pts_k, pts_j = src.original_points, tgt.original_points
        fine = FineConfig(method="gicp", voxel_size=0.0, k_neighbors=cfg.verify_k_neighbors,
                          num_threads=self.num_threads, translation_tolerance=cfg.verify_tolerance_factor * self.voxel,
                          max_iterations=cfg.verify_max_iterations)
        try:
            r = register(src, tgt, init=T0, config=fine, max_correspondence_distance=cfg.coarse_factor * self.voxel)
            r = register(src, tgt, init=r.T_target_source, config=fine,
                         max_correspondence_distance=cfg.correspondence_factor * self.voxel)
        except MapfuseError as exc:
            chk.reason = f"registration failed: {exc}"
            return chk
        T = r.T_target_source
        chk.fitness, chk.inlier_rmse = float(r.fitness), float(r.inlier_rmse)
        chk.relative_pose = T.tolist()
        chk.estimate_change_m = float(np.linalg.norm((tf.invert(T_est) @ T)[:3, 3]))
        problems = []
        if r.fitness < cfg.min_fitness:
            problems.append(f"fitness {r.fitness:.3f} below {cfg.min_fitness}")
        if r.inlier_rmse > cfg.max_rmse_factor * self.voxel:
            problems.append(f"inlier RMSE {r.inlier_rmse:.4g} above {cfg.max_rmse_factor * self.voxel:.4g}")
        if r.degenerate:
            problems.append(f"geometry leaves {len(r.degenerate_directions)} direction(s) unconstrained")
        if travel is not None and not problems:
            allowed = cfg.max_estimate_change_factor * self.voxel + cfg.drift_per_metre * travel
            chk.extra["allowed_change_m"] = float(allowed)
            if chk.estimate_change_m > allowed:
                problems.append(f"{chk.estimate_change_m:.3g} m from the pose estimate (drift allows {allowed:.3g})")
        if not problems:
            reach = cfg.tight_fitness_factor * self.voxel
            _, d2 = tree_j.nearest(tf.apply(T, pts_k), reach)
            tight = float(np.mean(np.isfinite(d2)))
            chk.extra["tight_fitness"] = tight
            if tight < cfg.min_tight_fitness:
                problems.append(f"{tight:.0%} of the scan within {reach:.3g} m (need {cfg.min_tight_fitness:.0%})")
        if not problems:
            problems += self._reverse_check(chk, src, tgt, T, fine)
        if cfg.free_space and not problems:
            v = alignment_violation(T, pts_k, pts_j, np.zeros(3), np.zeros(3), tolerance=cfg.free_space_tolerance_factor * self.voxel)
            chk.free_space_violation = float(v)
            if v > cfg.max_free_space_violation:
                problems.append(f"{v:.0%} of the aligned points lie where a sensor saw empty space")
        chk.accepted = not problems
        chk.reason = "; ".join(problems) if problems else "verified"
        if chk.accepted:
            chk.covariance = body_covariance(r, T).tolist()
        return chk

    def _reverse_check(self, chk: LoopCheck3D, src: PreparedCloud, tgt: PreparedCloud, T: np.ndarray,
                       fine: FineConfig) -> list[str]:
        """The candidate registered onto the query from the inverse: a loop at a true pose comes back to it, one
        slid into a local minimum along repeated structure mostly does not."""
        cfg = self.cfg
        try:
            rr = register(tgt, src, init=tf.invert(T), config=fine,
                          max_correspondence_distance=cfg.correspondence_factor * self.voxel)
        except MapfuseError as exc:
            return [f"reverse registration failed: {exc}"]
        E = T @ rr.T_target_source
        dt, dr = float(np.linalg.norm(E[:3, 3])), float(np.degrees(np.linalg.norm(tf.so3_log(E[:3, :3]))))
        chk.extra["reverse_disagreement_m"], chk.extra["reverse_disagreement_deg"] = dt, dr
        if dt > cfg.max_reverse_factor * self.voxel or dr > cfg.max_reverse_deg:
            return [f"the reverse registration disagrees by {dt:.3g} m / {dr:.2g} deg"]
        return []


def path_travel(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative distance (m) and rotation (deg) along the trajectory."""
    steps = [tf.invert(a) @ b for a, b in zip(poses[:-1], poses[1:])]
    dist = np.concatenate([[0.0], np.cumsum([np.linalg.norm(s[:3, 3]) for s in steps])])
    rot = np.concatenate([[0.0], np.cumsum([np.degrees(np.linalg.norm(tf.so3_log(s[:3, :3]))) for s in steps])])
    return dist, rot
