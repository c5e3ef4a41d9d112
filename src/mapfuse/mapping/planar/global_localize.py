"""Global localisation of a 2D laser scan in a prior map, without an initial pose.

The first scans (fused with the log's wheel odometry, which is accurate over a second or two) are scored
against the map's match-score field for every free position on a coarse grid and every heading (a
compiled exhaustive search, or on large maps Cartographer's branch and bound over every free cell, see
branch_bound2d); the best-separated peaks
are refined on a fine grid, and the best one must clearly beat the second (a corridor or a symmetric
room gives two as good) and pass the loop verification (point-to-line ICP, inlier fraction, rmse).
Otherwise the search refuses: a confidently wrong first pose would put the whole track in the wrong place.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapfuse.core.errors import InputError
from mapfuse.core.se2 import between, wrap
from mapfuse.mapping.planar.config import GlobalLocalization2DConfig, Loop2DConfig, Odometry2DConfig
from mapfuse.mapping.planar.loops import DistanceField, LoopCheck, submap, verify_loop
from mapfuse.mapping.sources.sequences import LaserLog


@dataclass
class GlobalSearch:
    pose: np.ndarray  # (x, y, yaw) of the first scan in the map
    score: float  # fine-grid match score of the best peak
    second_score: float  # best peak farther than the separation from it
    hypotheses: int  # coarse hypotheses scored
    verification: dict
    search: str = "exhaustive"  # or branch_and_bound (then hypotheses counts the bounds scored)

    def to_dict(self) -> dict:
        return {"pose": [float(v) for v in self.pose], "score": self.score, "second_score": self.second_score,
                "hypotheses": self.hypotheses, "search": self.search, "verification": self.verification}


def query_points(log: LaserLog, cfg: Odometry2DConfig, scans: int) -> np.ndarray:
    """The first ``scans`` scans in the first scan's frame, placed by the wheel odometry."""
    n = min(scans, len(log))
    pts = {i: log.points(i, cfg.min_range, cfg.max_range) for i in range(n)}
    if log.odometry is None:
        return pts[0]
    return submap(pts, log.odometry, np.arange(n), log.odometry[0])


def _peaks(hyps: np.ndarray, scores: np.ndarray, count: int, separation: float) -> list[int]:
    """Indices of the ``count`` best hypotheses whose positions are at least ``separation`` apart."""
    picked: list[int] = []
    for i in np.argsort(-scores):
        if all(np.hypot(*(hyps[i, :2] - hyps[j, :2])) >= separation for j in picked):
            picked.append(int(i))
            if len(picked) == count:
                break
    return picked


def global_localize(log: LaserLog, map_points: np.ndarray, cfg: Odometry2DConfig,
                    gcfg: GlobalLocalization2DConfig | None = None) -> GlobalSearch:
    """The first scan's pose in the map, or InputError when the map does not say it unambiguously."""
    g = gcfg or GlobalLocalization2DConfig()
    q = query_points(log, cfg, g.query_scans)
    if len(q) < cfg.icp.min_correspondences:
        raise InputError(f"the first scans have {len(q)} points; too few to search the map with")
    sub = q[:: max(1, len(q) // g.query_points)]
    stride = g.field_subdivision
    coarse = DistanceField(map_points, g.coarse_step_m / stride, margin=g.coarse_step_m)
    # candidate positions: free cells (the sensor stands in free space), on the coarse grid
    ii, jj = np.meshgrid(np.arange(0, coarse.shape[0], stride), np.arange(0, coarse.shape[1], stride), indexing="ij")
    free = coarse.dist[ii, jj] >= g.min_clearance_m
    xy = np.column_stack([ii[free], jj[free]]) * coarse.res + coarse.origin + coarse.res / 2
    yaws = np.deg2rad(np.arange(-180.0, 180.0, g.coarse_step_deg))
    search = g.search
    if search == "auto":
        search = "branch_and_bound" if len(xy) * len(yaws) > g.branch_bound_min_hypotheses else "exhaustive"
    if search == "branch_and_bound":
        # every free cell of the coarse field (not every stride-th), bounded instead of scored one by one;
        # the best and the best rival go on to the refinement, the rival far enough that refining both
        # (each moves up to a coarse step) keeps them the peak separation apart for the ambiguity test
        from mapfuse.mapping.planar.branch_bound import branch_and_bound

        grid = coarse.score_grid(g.coarse_step_m)
        best, bs, rival, rs, n_scored = branch_and_bound(grid, coarse.origin, coarse.res,
                                                         coarse.dist >= g.min_clearance_m, sub, yaws,
                                                         g.branch_bound_levels,
                                                         g.peak_separation_m + 2 * g.coarse_step_m)
        if best is None:
            raise InputError("global localisation: no free cell in the map to search")
        hyps = np.array([best] + ([rival] if rival is not None else []))
        scores = np.array([bs] + ([rs] if rival is not None else []))
        n_hyps = n_scored
    else:
        hyps = np.column_stack([np.repeat(xy, len(yaws), axis=0), np.tile(yaws, len(xy))])
        scores = coarse.score(sub, hyps, g.coarse_step_m)
        n_hyps = len(hyps)
    # refine the best-separated coarse peaks on a fine grid
    fine = DistanceField(map_points, g.fine_step_m / stride, margin=g.coarse_step_m)
    fs = np.arange(-g.coarse_step_m, g.coarse_step_m + 1e-9, g.fine_step_m)
    fy = np.deg2rad(np.arange(-g.coarse_step_deg, g.coarse_step_deg + 1e-9, g.fine_step_deg))
    dx, dy, dyaw = (a.ravel() for a in np.meshgrid(fs, fs, fy, indexing="ij"))
    best_pose, refined = [], []
    for p in _peaks(hyps, scores, g.refine_peaks, g.peak_separation_m):
        fh = np.column_stack([hyps[p, 0] + dx, hyps[p, 1] + dy, wrap(hyps[p, 2] + dyaw)])
        fsc = fine.score(q, fh, g.fine_step_m)
        k = int(np.argmax(fsc))
        best_pose.append(fh[k])
        refined.append(float(fsc[k]))
    order = np.argsort(refined)[::-1]
    top = best_pose[order[0]]
    first = refined[order[0]]
    rivals = [i for i in order[1:] if np.hypot(*(best_pose[i][:2] - top[:2])) >= g.peak_separation_m]
    second = refined[rivals[0]] if rivals else 0.0
    apart = float(np.hypot(*(best_pose[rivals[0]][:2] - top[:2]))) if rivals else 0.0
    loop_cfg = Loop2DConfig(max_search_radius=g.fine_step_m * 2, coarse_step_m=g.fine_step_m,
                            coarse_yaw_range_deg=g.fine_step_deg * 2, coarse_step_deg=g.fine_step_deg,
                            fine_step_m=g.fine_step_m / 2, fine_step_deg=g.fine_step_deg / 2,
                            max_ambiguity=1.0, min_inlier_fraction=g.min_inlier_fraction)
    # the fused query placed the search; the first scan alone is what the pose is of (the wheel yaw over
    # the query's second drifts by a degree or more)
    first_scan = log.points(0, cfg.min_range, cfg.max_range)
    chk = verify_loop(first_scan, map_points, top, g.fine_step_m * 2, loop_cfg, cfg.icp, LoopCheck(0, -1, 0.0, 0.0))
    result = GlobalSearch(np.array(chk.relative_pose) if chk.relative_pose else top, first, second, n_hyps,
                          chk.to_dict(), search)
    if first < g.min_score:
        raise InputError(f"global localisation: the first scans match nowhere in the map (best score {first:.2f} "
                         f"< {g.min_score}); give --initial")
    if second > g.max_ambiguity * first:
        raise InputError(f"global localisation is ambiguous: two places {apart:.0f} m apart match "
                         f"as well ({second:.2f} vs {first:.2f}); give --initial")
    if not chk.accepted:
        raise InputError(f"global localisation: the best place did not verify ({chk.reason}); give --initial")
    return result
