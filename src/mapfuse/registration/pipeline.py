"""Coarse-to-fine: global registration (no guess, unknown scale) then fine ICP with scale refinement.

A user's initial guess (a rough GNSS/compass fix) is one more candidate, not a constraint: both the
guess and the global solution are refined, and the one the data supports better (fitness, then
inlier RMSE) wins. A bad guess therefore cannot drag the result away from a good global solution.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace

import numpy as np

from mapfuse.cloud import PointCloud, as_points
from mapfuse.errors import MapfuseError, RegistrationError
from mapfuse.registration.config import FineConfig, GlobalConfig
from mapfuse.registration.fine import register
from mapfuse.registration.global_ import default_voxel, distinct_poses, register_global
from mapfuse.registration.result import GlobalResult, RegistrationResult, jsonable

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
        })


def register_coarse_to_fine(source: PointCloud | np.ndarray, target: PointCloud | np.ndarray,
                            init: np.ndarray | None = None, with_scale: bool = True,
                            global_config: GlobalConfig | None = None,
                            fine_config: FineConfig | None = None, min_fitness: float = 0.2) -> PipelineResult:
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
    fcfg = fine_config or FineConfig(method="gicp")
    fcfg = replace(fcfg, with_scale=with_scale and fcfg.method != "fgicp")
    # the global stage's voxel, or the same rule (RMS radius / 30) when it did not run to the end
    g_voxel = g.voxel_size_target if g is not None else default_voxel(tgt)
    if fcfg.voxel_size is None:
        fcfg = replace(fcfg, voxel_size=g_voxel / 2.0)
    if fcfg.max_correspondence_distance is None:
        # finest level; the pyramid widens it x2 per coarser level (4x at the top)
        fcfg = replace(fcfg, max_correspondence_distance=1.0 * g_voxel)
    if fcfg.pyramid_levels == 1:
        fcfg = replace(fcfg, pyramid_levels=3)
    if fcfg.kernel == "none":
        # parts seen by one robot only (roofs from the air, facades from the street) must not pull
        fcfg = replace(fcfg, kernel="cauchy", kernel_scale=fcfg.kernel_scale or g_voxel / 2.0)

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
    trustworthy, reason = True, "fine fitness above threshold"
    # two independent starts that end in the same pose support each other
    agree = len(refined) == 2 and not distinct_poses(refined["global"].T_target_source,
                                                refined["initial_guess"].T_target_source, g_voxel)
    if chosen == "global" and not g.trustworthy and not agree:
        trustworthy, reason = False, f"global registration unreliable: {g.reason}"
    elif agree:
        reason = "the global solution and the refined initial guess agree"
    if fine.fitness < min_fitness:
        trustworthy, reason = False, f"fine fitness {fine.fitness:.3f} below {min_fitness}"
    elif not fine.converged:
        trustworthy, reason = False, f"fine registration did not converge ({fine.reason})"
    elif fine.degenerate:
        trustworthy, reason = False, f"geometry leaves {len(fine.degenerate_directions)} direction(s) unconstrained"
    elif chosen == "global" and with_scale and abs(fine.scale / g.scale - 1.0) > 0.2:
        # the data pin the scale down poorly when refinement moves it this far from the global solution
        trustworthy, reason = False, f"scale unstable: global {g.scale:.4g}, refined {fine.scale:.4g}"
    times["total_s"] = time.perf_counter() - t0
    return PipelineResult(fine.T_target_source, fine.scale, trustworthy, reason, chosen, g, fine, times, candidates)


__all__ = ["register_coarse_to_fine", "PipelineResult"]
