"""Loop closure for 2D laser scans: place search by the pose estimate, verified by registration.

Candidates are earlier keyframes within a search radius that grows with the path travelled since
them (the odometry's drift); each is verified by a correlative grid search on a distance field
(robust to a poor initial guess) followed by point-to-line ICP against a submap, and enters the
graph only when the scan is explained (inlier fraction, rmse), the match is unambiguous (a second
peak as good means a corridor) and the geometry constrains all three degrees of freedom.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy import ndimage

from mapfuse.core.se2 import between, compose, wrap
from mapfuse.mapping.planar.config import Loop2DConfig
from mapfuse.mapping.planar.grid import PointGrid2D
from mapfuse.mapping.planar.icp import PlanarICPConfig, knn_normals, register_planar


@dataclass
class LoopCheck:
    query: int  # scan index of the newer keyframe
    candidate: int  # scan index of the older keyframe
    distance_m: float  # between the current estimates
    search_radius_m: float
    coarse_score: float = 0.0
    second_score: float = 0.0
    inlier_fraction: float = 0.0
    rmse_m: float = float("inf")
    correction_m: float = 0.0  # how far the verified pose is from the estimate
    accepted: bool = False
    reason: str = ""
    relative_pose: tuple = ()  # (x, y, yaw): query scan in the candidate's frame
    covariance: tuple = ()

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


def submap(points: list, poses: np.ndarray, members: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """Points of the scans ``members`` (sensor frames, placed by ``poses``) expressed in ``frame``."""
    out = []
    for m in members:
        T = between(frame, poses[m])
        c, s = np.cos(T[2]), np.sin(T[2])
        p = points[m]
        out.append(np.column_stack([c * p[:, 0] - s * p[:, 1] + T[0], s * p[:, 0] + c * p[:, 1] + T[1]]))
    return np.vstack(out) if out else np.empty((0, 2))


class DistanceField:
    """Distance to the nearest target point on a grid, for scoring many pose hypotheses at once."""

    def __init__(self, target: np.ndarray, resolution: float, margin: float):
        self.res = resolution
        self.origin = target.min(axis=0) - margin
        shape = np.ceil((target.max(axis=0) + margin - self.origin) / resolution).astype(int) + 1
        occ = np.ones(shape, dtype=bool)
        ij = np.floor((target - self.origin) / resolution).astype(int)
        occ[ij[:, 0], ij[:, 1]] = False
        self.dist = ndimage.distance_transform_edt(occ) * resolution
        self.shape = shape
        self._score_grids: dict[float, np.ndarray] = {}

    def score_grid(self, sigma: float) -> np.ndarray:
        """The per-cell Gaussian match score exp(-d^2 / 2 sigma^2), computed once per sigma."""
        if sigma not in self._score_grids:
            self._score_grids[sigma] = np.exp(-0.5 * (self.dist / sigma) ** 2)
        return self._score_grids[sigma]

    def score(self, source: np.ndarray, hyps: np.ndarray, sigma: float) -> np.ndarray:
        """Mean Gaussian match score of ``source`` under each hypothesis (H, 3), compiled (grid2d)."""
        from mapfuse.mapping.planar.grid import field_scores

        if sigma not in self._score_grids:  # the per-cell score once, so each hypothesis only looks up
            self._score_grids[sigma] = np.exp(-0.5 * (self.dist / sigma) ** 2)
        return field_scores(self._score_grids[sigma], float(self.origin[0]), float(self.origin[1]), self.res,
                            np.ascontiguousarray(source, dtype=np.float64),
                            np.ascontiguousarray(hyps, dtype=np.float64))

    def score_numpy(self, source: np.ndarray, hyps: np.ndarray, sigma: float) -> np.ndarray:
        """The same score in one vectorised numpy pass (reference for the compiled one)."""
        c, s = np.cos(hyps[:, 2])[:, None], np.sin(hyps[:, 2])[:, None]
        x = c * source[None, :, 0] - s * source[None, :, 1] + hyps[:, 0:1]
        y = s * source[None, :, 0] + c * source[None, :, 1] + hyps[:, 1:2]
        i = np.floor((x - self.origin[0]) / self.res).astype(np.int64)
        j = np.floor((y - self.origin[1]) / self.res).astype(np.int64)
        inside = (i >= 0) & (j >= 0) & (i < self.shape[0]) & (j < self.shape[1])
        d = self.dist[np.clip(i, 0, self.shape[0] - 1), np.clip(j, 0, self.shape[1] - 1)]
        return np.where(inside, np.exp(-0.5 * (d / sigma) ** 2), 0.0).mean(axis=1)


def line_points(points: np.ndarray, k: int, radius: float, max_flatness: float, cell: float = Loop2DConfig.grid_cell):
    """(normals, points, search grid) of the points that lie on a line; ICP matches only those, so a point
    without a direction never hides a good neighbour."""
    grid = PointGrid2D(points, cell)
    n, valid = knn_normals(points, grid, k, radius, max_flatness)
    pts = np.ascontiguousarray(points[valid], dtype=np.float64)
    return n[valid], pts, PointGrid2D(pts, cell)


def verify_loop(query_pts: np.ndarray, target_pts: np.ndarray, initial: np.ndarray, radius: float,
                cfg: Loop2DConfig, icp: PlanarICPConfig, check: LoopCheck) -> LoopCheck:
    """Register the query points (query frame) to the target submap (candidate frame) near ``initial``."""
    if len(query_pts) < icp.min_correspondences or len(target_pts) < icp.min_correspondences:
        check.reason = "too few points"
        return check
    r = min(radius, cfg.max_search_radius)
    # crop the target to where the query can land, so the fields stay small
    lo = query_pts.min(axis=0) - r - 1.0
    hi = query_pts.max(axis=0) + r + 1.0
    c0, s0 = np.cos(initial[2]), np.sin(initial[2])
    centre = np.array([c0 * query_pts[:, 0].mean() - s0 * query_pts[:, 1].mean(),
                       s0 * query_pts[:, 0].mean() + c0 * query_pts[:, 1].mean()]) + initial[:2]
    half = np.linalg.norm(hi - lo) / 2
    crop = target_pts[np.all(np.abs(target_pts - centre) <= half, axis=1)]
    if len(crop) < icp.min_correspondences:
        check.reason = "too few points"
        return check
    sub = query_pts[:: max(1, len(query_pts) // cfg.coarse_points)]
    # coarse: a grid of hypotheses over the whole search disc
    coarse = DistanceField(crop, cfg.coarse_step_m, margin=1.0)
    steps = np.arange(-r, r + 1e-9, cfg.coarse_step_m)
    yaws = np.deg2rad(np.arange(-cfg.coarse_yaw_range_deg, cfg.coarse_yaw_range_deg + 1e-9, cfg.coarse_step_deg))
    dx, dy, dyaw = np.meshgrid(steps, steps, yaws, indexing="ij")
    keep = dx ** 2 + dy ** 2 <= r ** 2
    hyps = np.column_stack([initial[0] + dx[keep], initial[1] + dy[keep], wrap(initial[2] + dyaw[keep])])
    scores = coarse.score(sub, hyps, cfg.coarse_step_m)
    best = int(np.argmax(scores))
    far = np.hypot(hyps[:, 0] - hyps[best, 0], hyps[:, 1] - hyps[best, 1]) > cfg.ambiguity_distance_m
    check.second_score = float(scores[far].max()) if far.any() else 0.0
    # fine: a dense grid around the coarse peak on a fine field
    fine = DistanceField(crop, cfg.fine_step_m, margin=1.0)
    fs = np.arange(-cfg.coarse_step_m, cfg.coarse_step_m + 1e-9, cfg.fine_step_m)
    fy = np.deg2rad(np.arange(-cfg.coarse_step_deg, cfg.coarse_step_deg + 1e-9, cfg.fine_step_deg))
    dx, dy, dyaw = (a.ravel() for a in np.meshgrid(fs, fs, fy, indexing="ij"))
    fh = np.column_stack([hyps[best, 0] + dx, hyps[best, 1] + dy, wrap(hyps[best, 2] + dyaw)])
    fscore = fine.score(sub, fh, cfg.coarse_step_m)
    fbest = int(np.argmax(fscore))
    check.coarse_score = float(scores[best])
    if check.coarse_score < cfg.min_coarse_score:
        check.reason = "no coarse match"
        return check
    if check.second_score > cfg.max_ambiguity * check.coarse_score:
        check.reason = "ambiguous (a second match as good)"
        return check
    normals, lines, tree = line_points(crop, cfg.normal_neighbours, cfg.normal_radius, cfg.normal_max_flatness,
                                       cfg.grid_cell)
    pose = fh[fbest]
    # partial overlap is normal for a loop: the loop's own inlier test below decides, not ICP's
    icp = replace(icp, min_inlier_fraction=cfg.icp_min_inlier_fraction)
    for thr in (cfg.coarse_step_m * 1.5, cfg.inlier_distance):
        res = register_planar(query_pts, lines, normals, tree, pose, thr, icp)
        if res.failed:
            check.reason = "ICP failed"
            return check
        pose = res.pose
    # inliers: query points with a target point within the inlier distance at the verified pose
    c, s = np.cos(pose[2]), np.sin(pose[2])
    moved = query_pts @ np.array([[c, s], [-s, c]]) + pose[:2]
    near, _ = PointGrid2D(crop, cfg.inlier_distance).nearest(moved, cfg.inlier_distance)
    check.inlier_fraction = float((near >= 0).mean())
    check.rmse_m = res.rmse
    check.relative_pose = tuple(float(v) for v in pose)
    check.covariance = tuple(float(v) for v in res.covariance.ravel())
    check.correction_m = float(np.hypot(*(pose[:2] - initial[:2])))
    if res.degenerate:
        check.reason = "degenerate geometry"
    elif check.inlier_fraction < cfg.min_inlier_fraction:
        check.reason = "inlier fraction too low"
    elif res.rmse > cfg.max_rmse:
        check.reason = "rmse too high"
    else:
        check.accepted = True
        check.reason = "accepted"
    return check
