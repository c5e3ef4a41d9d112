"""Stereo VO with corner recovery (the corner-recovery paper): the stereo VO runs over every frame; frames
whose tracked-feature count collapses against its running median, or where the VO lost tracking, take the
motion of an ICP between consecutive SGBM clouds (the existing stereo front end, depth band, clusters
filtered) instead; the VO's own motions are kept everywhere else."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import InputError, RegistrationError
from mapfuse.core.trajectory import Trajectory
from mapfuse.sensors.calibration import StereoCalibration
from mapfuse.sensors.stereo import stereo_to_cloud
from mapfuse.vo.config import VOConfig
from mapfuse.vo.corner import CornerDecision, chain, choose_motions
from mapfuse.vo.pipeline import run_stereo_frames
from mapfuse.vo.tracker import VOResult

log = logging.getLogger(__name__)


@dataclass
class RecoveryConfig:
    min_depth_m: float = 1.0  # sets SGBM's disparity range: its left margin of that many columns is lost
    max_depth_m: float = 10.0
    stripe_m: tuple[float, float] | None = None  # keep camera heights (y, down) in this band: drops floor/ceiling
    voxel_m: float = 0.15  # ICP voxel
    # Euclidean clusters (the corner-recovery study's segmentation) on the voxelised cloud
    cluster_tolerance_m: float = 0.3
    min_cluster_points: int = 20  # smaller clusters (SGBM speckles, streaks at depth edges) are dropped
    max_correspondence_m: float = 0.3
    yaw_starts_deg: tuple[float, ...] = (0.0, -20.0, 20.0, -40.0, 40.0, -60.0, 60.0)  # ICP starts around the prior
    min_fitness: float = 0.5  # an ICP below this is not trusted (the frame keeps the VO motion)


@dataclass
class RecoveryResult:
    vo: VOResult  # the plain stereo VO
    trajectory: Trajectory  # corrected: VO motions with ICP motions at the flagged frames
    decision: CornerDecision
    icp: dict  # frame -> {"fitness", "rmse", "yaw_start_deg"}

    def metrics(self) -> dict:
        return {"corner_recovery": {**self.decision.to_dict(), "icp": self.icp}}


def _vo_motions(vo: VOResult, n: int) -> list[np.ndarray | None]:
    """T_(i-1)_i of the VO per frame; None where either frame has no pose or the VO restarted in between."""
    pose_of = {int(i): p for i, p in zip(vo.posed, vo.trajectory.poses)}
    status = [f.status for f in vo.frames]
    out: list[np.ndarray | None] = [np.eye(4)]
    for i in range(1, n):
        if i in pose_of and i - 1 in pose_of and status[i] not in ("reinitialized", "initialized", "lost"):
            out.append(tf.invert(pose_of[i - 1]) @ pose_of[i])
        else:
            out.append(None)
    return out


def _cloud(left, right, calib, cfg: RecoveryConfig) -> PointCloud:
    from mapfuse.filters.grid import voxel_grid
    from mapfuse.filters.segmentation import euclidean_clusters

    cloud, _ = stereo_to_cloud(left, right, calib, min_depth=cfg.min_depth_m, max_depth=cfg.max_depth_m,
                               stripe=cfg.stripe_m)
    cloud = voxel_grid(cloud, cfg.voxel_m)
    labels = euclidean_clusters(cloud, cfg.cluster_tolerance_m, cfg.min_cluster_points)
    if not (labels >= 0).any():
        raise InputError("no cluster of stereo points large enough to register")
    return cloud.select(labels >= 0)


def icp_motion(prev: PointCloud, cur: PointCloud, prior: np.ndarray, cfg: RecoveryConfig) -> tuple[np.ndarray, dict]:
    """T_prev_cur by GICP of the current cloud onto the previous one, started at the prior turned by each of
    a few yaw offsets (about the camera's vertical axis, y); the best fitness wins."""
    from mapfuse.registration import register

    best = None
    for yaw in cfg.yaw_starts_deg:
        init = prior @ tf.make_transform(tf.so3_exp([0.0, np.radians(yaw), 0.0]))
        try:
            r = register(cur, prev, method="gicp", init=init, voxel_size=0.0,
                         max_correspondence_distance=cfg.max_correspondence_m)
        except RegistrationError:
            continue
        if best is None or r.fitness > best[1].fitness + 1e-9:
            best = (yaw, r)
    if best is None:
        raise RegistrationError("ICP between consecutive stereo clouds failed from every start")
    yaw, r = best
    return r.T_target_source, {"fitness": r.fitness, "rmse": r.inlier_rmse, "yaw_start_deg": yaw}


def split_motion(T: np.ndarray, steps: int) -> np.ndarray:
    """The constant per-step motion m with m^steps = T (rotation angle split evenly about one axis)."""
    R_step = tf.so3_exp(tf.so3_log(T[:3, :3]) / steps)
    A = sum(np.linalg.matrix_power(R_step, j) for j in range(steps))
    return tf.make_transform(R_step, np.linalg.solve(A, T[:3, 3]))


def recover_corners(frames: Sequence[tuple[float, np.ndarray, np.ndarray]], calib: StereoCalibration,
                    config: VOConfig | None = None, recovery: RecoveryConfig | None = None) -> RecoveryResult:
    """``frames`` must allow random access (a list, or a lazy sequence): the ICP revisits flagged frames."""
    cfg = config or VOConfig()
    rc = recovery or RecoveryConfig()
    n = len(frames)
    if n < 2:
        raise InputError("corner recovery needs at least two stereo frames")
    from dataclasses import replace

    # the count the rule watches must see blur: every track, map point or not, takes the backward check
    cfg = replace(cfg, features=replace(cfg.features, fb_map_tracks_skip=False))
    vo = run_stereo_frames(frames, calib, cfg)
    counts = [f.tracked_features for f in vo.frames]
    primary = _vo_motions(vo, n)
    from mapfuse.vo.corner import collapse_flags

    collapsed = collapse_flags(counts, cfg.corner)
    flags = collapsed | np.array([m is None for m in primary])
    flags[0] = False
    fallback: list[np.ndarray | None] = [None] * n
    icp: dict = {}
    last = np.eye(4)
    i = 1
    while i < n:  # each run of flagged frames is bridged by one ICP from the last good frame to its end
        if not flags[i]:
            if primary[i] is not None:
                last = primary[i]
            i += 1
            continue
        s = i
        while i + 1 < n and (flags[i + 1] or collapsed[i]):  # end on a frame whose features are back
            i += 1
        e = i
        flags[s:e + 1] = True
        steps = e - s + 1
        prior = np.linalg.matrix_power(last, steps)
        try:
            T, info = icp_motion(_cloud(*frames[s - 1][1:], calib, rc), _cloud(*frames[e][1:], calib, rc), prior, rc)
        except (RegistrationError, InputError) as exc:
            icp[f"{s - 1}->{e}"] = {"error": str(exc)}
            i += 1
            continue
        icp[f"{s - 1}->{e}"] = info
        if info["fitness"] >= rc.min_fitness:
            step = split_motion(T, steps)
            for k in range(s, e + 1):
                fallback[k] = step
            last = step
        i += 1
    # the bridged frames take the ICP motion even where their own count had not collapsed
    primary = [None if flags[k] and fallback[k] is not None else primary[k] for k in range(n)]
    decision = choose_motions(counts, primary, fallback, cfg.corner)
    poses = chain(decision.motions, vo.trajectory.poses[0] if len(vo.posed) and vo.posed[0] == 0 else None)
    stamps = np.array([f.timestamp for f in vo.frames])
    return RecoveryResult(vo, Trajectory(stamps, poses), decision, icp)
