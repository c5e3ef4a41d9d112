"""Corner recovery in the planar mode (wheel odometry + 2D laser): the corner rule of ``vo.corner`` with
wheel odometry as the primary motion and scan-to-scan laser ICP as the fallback at the flagged scans.

The count that collapses is how many points of a scan the odometry motion lays onto the previous scan
(it drops where the wheels slip in a turn). At a flagged scan the laser ICP starts from the odometry step
and keeps the odometry's translation as a prior: wheel translation is good even where its yaw slips, and a
corridor leaves the ICP translation along its axis unconstrained, so the prior fills exactly that
direction while the walls fix the yaw."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from mapfuse.core.errors import InputError
from mapfuse.core.se2 import between, matrix_pose, planar_to_se3, pose_matrix
from mapfuse.core.trajectory import Trajectory
from mapfuse.mapping.planar.config import Odometry2DConfig
from mapfuse.mapping.planar.icp import knn_normals, register_planar
from mapfuse.mapping.sources.sequences import LaserLog
from mapfuse.vo.config import PlanarCornerConfig
from mapfuse.vo.corner import CornerDecision, chain, choose_motions, collapse_flags


@dataclass
class PlanarCornerResult:
    odometry_poses: np.ndarray  # (N, 3, 3) SE(2) poses of the scans lo..hi-1 chained from the odometry
    corrected_poses: np.ndarray  # (N, 3, 3) the same with the ICP motion at the flagged scans
    decision: CornerDecision
    counts: np.ndarray  # per scan: points the odometry motion lays onto the previous scan
    stamps: np.ndarray  # the scans' ipc timestamps (what the Freiburg relation files use)

    def trajectory(self, corrected: bool = True) -> Trajectory:
        """The corrected (or the odometry) chain as a Trajectory in the z = 0 plane."""
        poses = self.corrected_poses if corrected else self.odometry_poses
        return Trajectory(self.stamps, planar_to_se3(np.array([matrix_pose(T) for T in poses])))

    def to_dict(self) -> dict:
        return {**self.decision.to_dict(), "overlap_counts": self.counts.tolist()}


def overlap_count(prev: np.ndarray, cur: np.ndarray, T_prev_cur: np.ndarray, radius: float) -> int:
    """Points of ``cur`` that land within ``radius`` of ``prev`` under the motion: how well it explains them."""
    if len(prev) == 0 or len(cur) == 0:
        return 0
    moved = cur @ T_prev_cur[:2, :2].T + T_prev_cur[:2, 2]
    d, _ = cKDTree(prev).query(moved, distance_upper_bound=radius)
    return int(np.isfinite(d).sum())


def scan_to_scan_icp(prev: np.ndarray, cur: np.ndarray, odo_step: np.ndarray, cfg: PlanarCornerConfig,
                     mapping: Odometry2DConfig) -> np.ndarray | None:
    """T_prev_cur (3x3) of two laser scans (sensor frames) by mapping's point-to-line ICP, started at the
    odometry step (x, y, yaw) with its translation as a prior; None where the ICP fails."""
    if len(prev) < mapping.icp.min_correspondences or len(cur) < mapping.icp.min_correspondences:
        return None
    tree = cKDTree(prev)
    # normals from the k nearest points (as mapping's map normals): the beam-neighbour normals of a single
    # scan miss most corner and clutter points (ACES: ICP failed at 54 of 290 flagged scans with them, 2)
    nrm, valid = knn_normals(prev, tree, mapping.normal_neighbours, mapping.normal_radius, mapping.normal_max_flatness)
    if valid.sum() < mapping.icp.min_correspondences:
        return None
    nrm = np.where(valid[:, None], nrm, 0.0)  # points without a line normal take no part
    info = np.diag([1.0 / cfg.prior_translation_sigma_m ** 2] * 2 + [0.0])
    res = register_planar(cur, prev, nrm, tree, np.asarray(odo_step, float), cfg.icp_max_distance_m, mapping.icp, info)
    return None if res.failed else pose_matrix(res.pose)


def planar_corner_recovery(log: LaserLog, lo: int, hi: int, config: PlanarCornerConfig | None = None,
                           mapping: Odometry2DConfig | None = None) -> PlanarCornerResult:
    """Scans ``lo``..``hi``-1 of a laser log: the odometry chain and the chain corrected by the corner rule."""
    cfg = config or PlanarCornerConfig()
    mapping = mapping or Odometry2DConfig()
    if not 0 <= lo < hi <= len(log) or hi - lo < 2:
        raise InputError(f"scan range {lo}..{hi} is not inside the log's {len(log)} scans (two at least)")
    if log.odometry is None or len(log.odometry) != len(log):
        raise InputError(f"{log.source}: the corner rule in planar mode needs the log's wheel odometry")
    scans = [log.points(i, mapping.min_range, mapping.max_range) for i in range(lo, hi)]
    steps = [np.zeros(3)] + [between(log.odometry[i - 1], log.odometry[i]) for i in range(lo + 1, hi)]
    primary = [pose_matrix(s) for s in steps]
    counts = np.array([len(scans[0])] + [overlap_count(scans[k - 1], scans[k], primary[k], cfg.overlap_radius_m)
                                         for k in range(1, len(scans))])
    flags = collapse_flags(counts, cfg.corner)
    fallback = [scan_to_scan_icp(scans[k - 1], scans[k], steps[k], cfg, mapping) if k and flags[k] else None
                for k in range(len(scans))]
    decision = choose_motions(counts, primary, fallback, cfg.corner)
    return PlanarCornerResult(chain(primary), chain(decision.motions), decision, counts, log.stamps[lo:hi].copy())
