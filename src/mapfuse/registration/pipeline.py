"""Coarse-to-fine: global registration (no guess, unknown scale) then fine ICP with scale refinement.

A user's initial guess (a rough GNSS/compass fix) is one more candidate, not a constraint: both the
guess and the global solution are refined, and the one the data supports better (fitness, then
inlier RMSE) wins. A bad guess therefore cannot drag the result away from a good global solution.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.cloud import PointCloud, as_points
from mapfuse.core.errors import MapfuseError, RegistrationError
from mapfuse.registration.config import FineConfig, GlobalConfig, both_viewpoints
from mapfuse.registration.fine import gicp_covariance_for, neighbours_for, register, voxel_downsample
from mapfuse.registration.global_search import default_voxel, distinct_poses, register_global
from mapfuse.registration.result import GlobalResult, RegistrationResult, jsonable
from mapfuse.registration.trust import (
    free_space,
    scale_not_pinned,
    scale_not_settled,
    scale_profile,
    sensor_below_surface,
)
from mapfuse.registration.visibility import alignment_violation

log = logging.getLogger(__name__)


@dataclass
class PipelineResult:
    T_target_source: np.ndarray
    scale: float
    trustworthy: bool
    reason: str
    chosen: str  # "global" or "initial_guess"
    global_result: GlobalResult | None
    fine_result: RegistrationResult
    time_per_stage_s: dict[str, float] = field(default_factory=dict)
    candidates: list[dict] = field(default_factory=list)
    free_space_violation: float | None = None  # at the final pose; None when no viewpoint was given
    derived: dict = field(default_factory=dict)  # fine settings the user left None, as the pipeline set them
    # with a scale: the overlap-symmetric cost around the refined scale (trust.scale_profile); None: not measured
    scale_profile: dict | None = None

    def to_dict(self) -> dict:
        return jsonable({
            "T_target_source": self.T_target_source,
            "scale": self.scale,
            "trustworthy": self.trustworthy,
            "reason": self.reason,
            "chosen": self.chosen,
            "global": self.global_result.to_dict() if self.global_result else None,
            "fine": self.fine_result.to_dict(),
            "time_per_stage_s": self.time_per_stage_s,
            "candidates": self.candidates,
            "free_space_violation": self.free_space_violation,
            "derived": self.derived,
            "scale_profile": self.scale_profile,
        })


def _kept_in_place(fine, g, src: np.ndarray, gcfg: GlobalConfig) -> bool:
    """No source point moved by the refinement farther than the global stage's inlier threshold."""
    pts = voxel_downsample(src, g.voxel_size_target / g.scale)
    moved = np.linalg.norm(tf.apply(fine.T_target_source, pts) - tf.apply(g.T_target_source, pts), axis=1)
    return bool(moved.max() <= gcfg.inlier_factor * g.voxel_size_target)


def register_coarse_to_fine(source: PointCloud | np.ndarray, target: PointCloud | np.ndarray,
                            init: np.ndarray | None = None, with_scale: bool = True,
                            global_config: GlobalConfig | None = None,
                            fine_config: FineConfig | None = None, min_fitness: float = 0.2,
                            source_positions: np.ndarray | None = None, up_axis: int = 2) -> PipelineResult:
    """``source_positions``: where the source's sensor was (its trajectory, source frame), checked against
    the target's surface along ``up_axis`` of the target frame (trust.sensor_below_surface)."""
    src, tgt = as_points(source), as_points(target)
    gcfg = replace(global_config or GlobalConfig(), with_scale=with_scale)
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    try:
        g = register_global(src, tgt, gcfg)
    except RegistrationError as exc:
        if init is None:
            raise
        log.warning("global registration failed (%s); refining the initial guess alone", exc)
        g = None
    times["global_s"] = time.perf_counter() - t0
    user_fcfg = fcfg = fine_config or FineConfig(method="gicp")
    if fcfg.source_viewpoint is None and fcfg.target_viewpoint is None:  # known sensors orient the normals
        fcfg = replace(fcfg, source_viewpoint=gcfg.source_viewpoint, target_viewpoint=gcfg.target_viewpoint)
    fcfg = replace(fcfg, with_scale=with_scale and fcfg.method != "fgicp")
    # the global stage's voxel, or the same rule (RMS radius / 30) when it did not run to the end
    g_voxel = g.voxel_size_target if g is not None else default_voxel(tgt)
    if fcfg.voxel_size is None:
        fcfg = replace(fcfg, voxel_size=g_voxel / 2.0)
    if fcfg.max_correspondence_distance is None:
        # finest level; the pyramid widens it x2 per coarser level (4x at the top)
        fcfg = replace(fcfg, max_correspondence_distance=1.0 * g_voxel)
    # with both sensors known the global stage has already refined in a closing window; a coarse
    # pyramid level would let the points beyond a small overlap drag the pose off again
    oriented = both_viewpoints(gcfg)
    if fcfg.pyramid_levels is None:
        fcfg = replace(fcfg, pyramid_levels=1 if oriented else 3)
    if oriented:  # free space checked both ways vouches for a smaller overlap
        min_fitness = min(min_fitness, gcfg.min_fine_fitness_with_viewpoints)
    if fcfg.kernel is None:
        # parts seen by one robot only (roofs from the air, facades from the street) must not pull
        fcfg = replace(fcfg, kernel="cauchy")
    if fcfg.kernel_scale is None and fcfg.kernel != "none":
        fcfg = replace(fcfg, kernel_scale=g_voxel / 2.0)

    if fcfg.k_neighbors is None:  # filled here so that the result says which k the method took
        fcfg = replace(fcfg, k_neighbors=neighbours_for(fcfg))
    if fcfg.gicp_covariance is None and fcfg.method == "gicp":  # and which covariances GICP used
        fcfg = replace(fcfg, gicp_covariance=gicp_covariance_for(fcfg))
    derived = {f"fine.{k}": v for k, v in asdict(fcfg).items() if getattr(user_fcfg, k) is None and v is not None}
    starts = [("global", g.T_target_source)] if g is not None else []
    if init is not None:
        starts.insert(0, ("initial_guess", np.asarray(init, float)))
    t1 = time.perf_counter()
    best = None
    candidates = []
    refined = {}
    for name, T0 in starts:
        try:
            r = register(src, tgt, init=T0, config=fcfg)
        except MapfuseError as exc:
            candidates.append({"start": name, "error": str(exc)})
            continue
        refined[name] = r
        candidates.append({"start": name, "fitness": r.fitness, "inlier_rmse": r.inlier_rmse, "scale": r.scale})
        key = (round(r.fitness, 3), -r.inlier_rmse)
        if best is None or key > best[0]:
            best = (key, name, r)
    times["fine_s"] = time.perf_counter() - t1
    if best is None:
        raise RegistrationError("fine registration failed from every start: " +
                                "; ".join(c.get("error", "") for c in candidates))
    _, chosen, fine = best
    # the final pose answers to the sensors' observations too (the user's guess never met them)
    violation = None
    if gcfg.source_viewpoint is not None or gcfg.target_viewpoint is not None:
        # the voxel is in target units; the source may be in other units (a monocular map)
        violation = alignment_violation(fine.T_target_source, voxel_downsample(src, g_voxel / fine.scale),
                                        voxel_downsample(tgt, g_voxel), gcfg.source_viewpoint,
                                        gcfg.target_viewpoint, tolerance=1.5 * g_voxel)
    # two independent starts that end in the same pose support each other
    agree = len(refined) == 2 and not distinct_poses(refined["global"].T_target_source,
                                                refined["initial_guess"].T_target_source, g_voxel)
    if chosen == "global" and g.trustworthy and g.low_overlap and _kept_in_place(fine, g, src, gcfg):
        # the global stage's low-overlap evidence vouched for this pose and the refinement kept it: a small
        # overlap explains only a small fraction of the source
        min_fitness = min(min_fitness, gcfg.min_fine_fitness_low_overlap)
    problems = []  # every failed check is reported, the global stage's first
    if chosen == "global" and not g.trustworthy and not agree:
        problems.append(f"global registration unreliable: {g.reason}")
    if fine.fitness < min_fitness:
        problems.append(f"fine fitness {fine.fitness:.3f} below {min_fitness}")
    if not fine.converged and not fine.stopped_improving:
        problems.append(f"fine registration did not converge ({fine.reason})")
    if fine.degenerate:
        problems.append(f"geometry leaves {len(fine.degenerate_directions)} direction(s) unconstrained")
    if chosen == "global" and with_scale and abs(fine.scale / g.scale - 1.0) > 0.2:
        # the data pin the scale down poorly when refinement moves it this far from the global solution
        problems.append(f"scale unstable: global {g.scale:.4g}, refined {fine.scale:.4g}")
    if free_space(violation, gcfg):
        problems.append(free_space(violation, gcfg))
    if source_positions is not None and len(source_positions):
        below = sensor_below_surface(tf.apply(fine.T_target_source, np.asarray(source_positions, float)), tgt,
                                     up_axis, g_voxel, gcfg)
        if below:
            problems.append(below)
    profile = None
    if with_scale and not problems:
        unpinned = scale_not_pinned(src, tgt, fine, fcfg, gcfg.scale_probe, gcfg.max_trusted_scale_change)
        if unpinned:
            problems.append(unpinned)
    if with_scale and not problems and len(gcfg.scale_profile_steps) >= 3:
        # the scale re-read from evidence a partial overlap does not bias one way (trust.symmetric_overlap_cost)
        t2 = time.perf_counter()
        profile = scale_profile(src, tgt, fine.T_target_source, fcfg, gcfg.scale_profile_steps)
        times["scale_profile_s"] = time.perf_counter() - t2
        unsettled = scale_not_settled(profile, gcfg.max_trusted_scale_shift)
        if unsettled:
            problems.append(unsettled)
        else:
            fine = replace(fine, T_target_source=profile.T_target_source,
                           scale=tf.sim3_decompose(profile.T_target_source)[0])
    trustworthy = not problems
    if problems:
        reason = "; ".join(problems)
    elif agree:
        reason = "the global solution and the refined initial guess agree"
    else:
        reason = "fine fitness above threshold"
    times["total_s"] = time.perf_counter() - t0
    return PipelineResult(fine.T_target_source, fine.scale, trustworthy, reason, chosen, g, fine, times, candidates,
                          violation, derived, None if profile is None else profile.to_dict())


__all__ = ["register_coarse_to_fine", "PipelineResult"]
