"""Checks that decide whether a registration result may be trusted, shared by the global stage and
the coarse-to-fine pipeline. Each returns None (passed) or one sentence saying what failed; the
thresholds are the config's (GlobalConfig), their measurements in BENCHMARKS.md."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.errors import MapfuseError
from mapfuse.registration.config import FineConfig, GlobalConfig
from mapfuse.registration.fine import register
from mapfuse.registration.result import RegistrationResult


@dataclass
class GlobalEvidence:
    """What a global answer offers as evidence (the verification's numbers)."""

    consensus: int
    fitness: float
    coverage: float
    free_space_violation: float | None  # None: no sensor position given
    score: float | None  # the verification score (None: nothing could be refined)
    scale: float
    ambiguity: float
    oriented: bool  # both sensors known: free space vouches for a smaller overlap
    rmse_voxels: float | None = None  # RMS distance of the overlapping points / the target voxel
    constraint: float | None = None  # verify.overlap_constraint: ~0 when the overlap lets the pose slide
    full_graph: bool = False  # from the full-graph clique search: its larger graphs hold larger wrong cliques too
    # stability.pose_stability (None: not measured, the wide-overlap path): how far refinements from perturbed
    # starts end from the answer
    stability_deg: float | None = None
    stability_voxels: float | None = None
    rival_scale_ratio: float | None = None  # verify's best distinct rival's scale / the answer's (None: no rival)
    # verify.scale_change (None: not measured): refinements from a perturbed scale end this far from the answer's
    scale_change: float | None = None


def stable(e: GlobalEvidence, cfg: GlobalConfig) -> bool:
    """Refinements from perturbed starts came back to the answer (stability.py): a trough along which a
    wrong pose slides, or a pose that the refinement drifts away from, does not."""
    return (e.stability_deg is not None and e.stability_voxels is not None
            and e.stability_deg <= cfg.max_stability_deg and e.stability_voxels <= cfg.max_stability_voxels)


def low_overlap_admitted(e: GlobalEvidence, cfg: GlobalConfig) -> bool:
    """Below ``min_overlap`` (no sensor positions) an answer may still be trusted when its overlapping
    points coincide as only a true alignment makes them (a wrong pose brings surfaces near each other,
    not onto each other), a consensus larger than chance backs it, and the pose is pinned down: it is
    stable under re-initialisation (then a smaller overlap suffices: the overlap's own geometry may be a
    floor and two walls whose constraint is small but real) or, where stability was not measured, the
    overlap's constraint is large enough."""
    ov = float(np.sqrt(e.fitness * e.coverage))
    if e.oriented or e.rmse_voxels is None or e.rmse_voxels > cfg.max_low_overlap_rmse:
        return False
    if e.consensus < cfg.min_low_overlap_consensus:
        return False
    if e.stability_deg is not None:
        return stable(e, cfg) and ov >= cfg.min_stable_overlap and e.ambiguity <= cfg.max_low_overlap_ambiguity
    return ov >= cfg.min_low_overlap and e.constraint is not None and e.constraint >= cfg.min_low_overlap_constraint


def _low_overlap_hint(e: GlobalEvidence, cfg: GlobalConfig) -> str:
    if e.oriented or e.rmse_voxels is None:
        return ""
    hint = (f"; a smaller overlap needs inlier RMSE <= {cfg.max_low_overlap_rmse} voxel "
            f"(got {e.rmse_voxels:.2f}), consensus >= {cfg.min_low_overlap_consensus} (got {e.consensus})")
    if e.stability_deg is not None:
        return hint + (f" and a pose that refinements from {cfg.stability_angle_deg:g} deg / "
                       f"{cfg.stability_shift_voxels:g} voxels off return to within {cfg.max_stability_deg:g} deg / "
                       f"{cfg.max_stability_voxels:g} voxel (got {e.stability_deg:.2f} / {e.stability_voxels:.2f}), "
                       f"overlap >= {cfg.min_stable_overlap} and no rival above {cfg.max_low_overlap_ambiguity:.0%} "
                       f"(got {e.ambiguity:.0%})")
    return hint + (f" and an overlap that pins the pose down, constraint >= {cfg.min_low_overlap_constraint} "
                   f"(got {-1.0 if e.constraint is None else e.constraint:.3f})")


Check = Callable[[GlobalEvidence, GlobalConfig], "str | None"]


def free_space(violation: float | None, cfg: GlobalConfig) -> str | None:
    """Shared by the global stage and the pipeline's final pose."""
    if violation is not None and violation > cfg.max_free_space_violation:
        return (f"{violation:.0%} of the aligned points lie where a sensor saw empty space "
                f"(max {cfg.max_free_space_violation:.0%})")
    return None


def _consensus(e: GlobalEvidence, cfg: GlobalConfig) -> str | None:
    return f"consensus {e.consensus} below {cfg.min_consensus}" if e.consensus < cfg.min_consensus else None


def _free_space(e: GlobalEvidence, cfg: GlobalConfig) -> str | None:
    return free_space(e.free_space_violation, cfg)


def _contradictions(e: GlobalEvidence, cfg: GlobalConfig) -> str | None:
    if e.oriented and e.score is not None and e.score <= 0.0:
        return "the points in a sensor's empty space outweigh the overlap"
    return None


def _fitness(e: GlobalEvidence, cfg: GlobalConfig) -> str | None:
    lo = cfg.min_fitness_with_viewpoints if e.oriented else cfg.min_fitness
    if e.fitness >= lo or low_overlap_admitted(e, cfg):
        return None
    return f"fitness {e.fitness:.3f} below {lo}" + _low_overlap_hint(e, cfg)


def _coverage(e: GlobalEvidence, cfg: GlobalConfig) -> str | None:
    if e.coverage < cfg.min_coverage:
        return f"the source explains only {e.coverage:.3f} of the target (min {cfg.min_coverage})"
    return None


def _overlap(e: GlobalEvidence, cfg: GlobalConfig) -> str | None:
    lo = cfg.min_overlap_with_viewpoints if e.oriented else cfg.min_overlap
    ov = float(np.sqrt(e.fitness * e.coverage))
    if ov >= lo or low_overlap_admitted(e, cfg):
        return None
    return f"overlap sqrt(fitness x coverage) = {ov:.3f} below {lo}" + _low_overlap_hint(e, cfg)


def _coincidence(e: GlobalEvidence, cfg: GlobalConfig) -> str | None:
    """The full-graph search finds wrong poses with a wide overlap too (top2 -> bun000: 0.46, 134 deg off):
    its answers must show the low-overlap evidence whatever their overlap."""
    if not e.full_graph or e.oriented:
        return None
    if low_overlap_admitted(e, cfg):
        return None
    return ("full-graph search: the overlapping points do not coincide closely enough" + _low_overlap_hint(e, cfg))


def _scale_range(e: GlobalEvidence, cfg: GlobalConfig) -> str | None:
    if cfg.with_scale and not (cfg.scale_range[0] <= e.scale <= cfg.scale_range[1]):
        return f"scale {e.scale:.4g} outside {cfg.scale_range}"
    return None


def _scale_pinned(e: GlobalEvidence, cfg: GlobalConfig) -> str | None:
    if e.scale_change is not None and e.scale_change > cfg.max_global_scale_change:
        return (f"scale not pinned down: refinements from {cfg.global_scale_probe:.0%} above and below the answer's "
                f"scale end {e.scale_change:.1%} from it (max {cfg.max_global_scale_change:.1%})")
    return None


def _ambiguity(e: GlobalEvidence, cfg: GlobalConfig) -> str | None:
    if e.ambiguity > cfg.max_ambiguity:
        return f"ambiguous: a different pose fits {e.ambiguity:.0%} as well (too little distinctive overlap)"
    return None


# in the order they are reported: the global stage names the first that fails
GLOBAL_CHECKS: list[Check] = [_consensus, _free_space, _contradictions, _fitness, _coverage, _overlap, _coincidence,
                              _scale_range, _scale_pinned, _ambiguity]


def first_failure(checks: list[Check], evidence: GlobalEvidence, cfg: GlobalConfig) -> str | None:
    for check in checks:
        failure = check(evidence, cfg)
        if failure:
            return failure
    return None


def scale_about(T: np.ndarray, factor: float, point: np.ndarray) -> np.ndarray:
    """T with its scale multiplied by ``factor`` about ``point`` of the source frame (which stays put)."""
    return T @ tf.translation_matrix(point) @ tf.make_transform(scale=factor) @ tf.translation_matrix(-point)


def probed_scale_change(T: np.ndarray, point: np.ndarray, probe: float,
                        refine: Callable[[np.ndarray], RegistrationResult]) -> float:
    """How far ``refine`` (a refinement with a free scale), started ``probe`` above and below the scale of ``T``
    (about ``point``), ends from that scale, relative: the worst of the two. A refinement error propagates."""
    s0 = tf.sim3_decompose(T)[0]
    return max(abs(refine(scale_about(T, f, point)).scale / s0 - 1.0) for f in (1.0 - probe, 1.0 + probe))


def scale_not_pinned(source, target, fine: RegistrationResult, cfg: FineConfig, probe: float,
                     tolerance: float) -> str | None:
    """A similarity is trusted only if the data pin its scale down: refinements started ``probe`` above
    and below the answer's scale (about the source centroid) must come back within ``tolerance``.
    On partial overlap the cost can be nearly flat along the scale, and the answer then sits wherever
    the iteration stopped (3-4 % off with a 0.5 m translation error on a room-scale pair)."""
    centroid = np.asarray(source.original_points if hasattr(source, "original_points") else source, float).mean(axis=0)
    probe_cfg = replace(cfg, pyramid_levels=1, with_scale=True)
    try:
        worst = probed_scale_change(fine.T_target_source, centroid, probe,
                                    lambda start: register(source, target, init=start, config=probe_cfg))
    except MapfuseError as exc:
        return f"scale not pinned down: a refinement from {probe:.0%} above or below failed ({exc})"
    if worst > tolerance:
        return (f"scale not pinned down to {tolerance:.0%}: refinements from {probe:.0%} above and below "
                f"end up to {worst:.1%} apart")
    return None



def positions_below_surface(positions: np.ndarray, target: np.ndarray, up_axis: int, cell: float,
                            tolerance: float) -> tuple[float, int]:
    """(fraction, tested): of the sensor positions (in the target frame) above which the target has
    surface points, the fraction lying more than ``tolerance`` below every target point of their
    ``cell``-sized column. A sensor sees the ground from above it; one under the lowest surface of the
    reference (an aerial map aligned upside down) cannot have seen what it mapped."""
    positions = np.asarray(positions, float).reshape(-1, 3)
    target = np.asarray(target, float)
    horiz = [a for a in range(3) if a != up_axis]
    lo = positions[:, horiz].min(axis=0) - cell
    hi = positions[:, horiz].max(axis=0) + cell
    near = np.all((target[:, horiz] >= lo) & (target[:, horiz] <= hi), axis=1)  # a 10 M-point reference stays cheap
    pts = target[near]
    if len(pts) == 0 or len(positions) == 0:
        return 0.0, 0
    dims = np.maximum(np.ceil((hi - lo) / cell).astype(np.int64), 1)

    def cell_of(p):
        ij = np.clip(((p[:, horiz] - lo) / cell).astype(np.int64), 0, dims - 1)
        return ij[:, 0] * dims[1] + ij[:, 1]

    lowest = np.full(int(dims[0] * dims[1]), np.inf)
    np.minimum.at(lowest, cell_of(pts), pts[:, up_axis])
    floor = lowest[cell_of(positions)]
    tested = np.isfinite(floor)
    if not tested.any():
        return 0.0, 0
    below = positions[tested, up_axis] < floor[tested] - tolerance
    return float(below.mean()), int(tested.sum())


def sensor_below_surface(positions, target, up_axis: int, voxel: float, cfg: GlobalConfig) -> str | None:
    """The pipeline's check of the sensor's trajectory against the target's surface (cells and tolerance
    in voxels from the config)."""
    if cfg.max_positions_below_surface >= 1.0:
        return None
    frac, tested = positions_below_surface(positions, target, up_axis, cfg.below_surface_cell_voxels * voxel,
                                           cfg.below_surface_tolerance_voxels * voxel)
    if tested and frac > cfg.max_positions_below_surface:
        return (f"{frac:.0%} of the {tested} sensor positions over the target lie below its surface "
                f"(max {cfg.max_positions_below_surface:.0%}): the map would be upside down or inside solids")
    return None


@dataclass
class ScaleProfile:
    """The overlap-symmetric cost of fixed-scale rigid refinements around a similarity's scale
    (``scale_profile``): ``factors`` multiply the answer's scale, ``costs`` are ``symmetric_overlap_cost``'s."""

    factors: list[float]
    costs: list[float]
    best_factor: float | None  # the fitted parabola's minimum; None: the cost does not curve up around the answer
    T_target_source: np.ndarray | None  # the rigid refinement at best_factor (None with it)
    weights: tuple[float, float] = (0.5, 0.5)  # of source -> target and target -> source (overlap_weights)
    refined_scale: float | None = None  # the Sim(3) refinement's scale, which the factors multiply

    def to_dict(self) -> dict:
        return {"refined_scale": self.refined_scale, "factors": self.factors, "costs": self.costs,
                "best_factor": self.best_factor, "weights": list(self.weights)}


def _truncated(d2: np.ndarray, window: float) -> np.ndarray:
    return np.minimum(d2 / window ** 2, 1.0)


def overlap_distances(T: np.ndarray, source: np.ndarray, target: np.ndarray, target_index) -> tuple[np.ndarray, np.ndarray]:
    """Squared nearest-neighbour distances source -> target and target -> source, after ``T``."""
    from mapfuse.geometry.neighbors import NeighborIndex

    moved = tf.apply(T, source)
    _, d_st = target_index.nearest(moved)
    _, d_ts = NeighborIndex(moved).nearest(target)
    return d_st, d_ts


def overlap_weights(d_st: np.ndarray, d_ts: np.ndarray, window: float) -> tuple[float, float]:
    """Weights of the two directions of ``symmetric_overlap_cost``: each direction is biased by the points of its
    own cloud outside the overlap (they pull the scale toward what lets them in), so source -> target gets the
    target's non-overlap fraction and target -> source the source's. A source inside the target (a local map
    in a wide reference, fitness ~1) is then scored source -> target alone, a mutual partial overlap both ways
    about equally."""
    fitness = float((d_st <= window ** 2).mean())
    coverage = float((d_ts <= window ** 2).mean())
    out_s, out_t = 1.0 - fitness, 1.0 - coverage
    if out_s + out_t <= 1e-9:
        return 0.5, 0.5
    return out_t / (out_s + out_t), out_s / (out_s + out_t)


def symmetric_overlap_cost(T: np.ndarray, source: np.ndarray, target: np.ndarray, target_index, window: float,
                           weights: tuple[float, float] = (0.5, 0.5)) -> float:
    """Mean truncated squared distance ``min(d / window, 1)^2`` source -> target and target -> source, weighted
    (``overlap_weights``).

    One-sided, a partial overlap rewards a source shrunk into it (more of its points find a partner: the
    3DMatch hotel3 pair's minimum lies 3 % below the true scale) and target -> source rewards one enlarged over
    it; the two biases pull apart, their mean is minimal within 0.3-0.8 % of the true scale on the
    3DMatch pairs where the Sim(3) refinement ends 0.2-1.2 % off (bench/diagnostics/scale_profile.py)."""
    d_st, d_ts = overlap_distances(T, source, target, target_index)
    return float(weights[0] * _truncated(d_st, window).mean() + weights[1] * _truncated(d_ts, window).mean())


def scale_profile(source, target, T: np.ndarray, cfg: FineConfig, steps: tuple[float, ...]) -> ScaleProfile:
    """Rigid refinements (``cfg`` at one level, scale held) started at the scale of ``T`` times ``1 + step``
    (about the source centroid) for each step, each scored by ``symmetric_overlap_cost`` in ``cfg``'s window
    on the clouds at ``cfg``'s voxel. A parabola in log-scale through the scores gives the best factor;
    the answer is refined once more, rigidly, at that scale."""
    from mapfuse.geometry.neighbors import NeighborIndex
    from mapfuse.registration.prepared import PreparedCloud

    src = np.asarray(source.original_points if hasattr(source, "original_points") else source, float)
    tgt = np.asarray(target.original_points if hasattr(target, "original_points") else target, float)
    s0 = tf.sim3_decompose(T)[0]
    voxel = cfg.voxel_size or 0.0
    kw = dict(anchor=cfg.voxel_anchor, k_neighbors=cfg.k_neighbors or 20, normal_radius=cfg.normal_radius,
              num_threads=cfg.num_threads)
    src_p = PreparedCloud.prepare(src, voxel / s0, viewpoint=cfg.source_viewpoint, **kw)
    tgt_p = PreparedCloud.prepare(tgt, voxel, viewpoint=cfg.target_viewpoint, **kw)
    rigid = replace(cfg, with_scale=False, pyramid_levels=1, voxel_size=None)
    window = cfg.max_correspondence_distance or 4.0 * max(voxel, 1e-12)
    centroid = src.mean(axis=0)
    index = NeighborIndex(tgt_p.original_points)
    src_pts, tgt_pts = src_p.original_points, tgt_p.original_points

    def refined(factor: float) -> np.ndarray:
        return register(src_p, tgt_p, init=scale_about(T, factor, centroid), config=rigid).T_target_source

    weights = overlap_weights(*overlap_distances(T, src_pts, tgt_pts, index), window)
    factors = [1.0 + s for s in steps]
    costs = [symmetric_overlap_cost(refined(f), src_pts, tgt_pts, index, window, weights) for f in factors]
    x = np.log(factors)
    a, b, _ = np.polyfit(x, costs, 2)
    if a <= 0:
        return ScaleProfile(factors, costs, None, None, weights, s0)
    x_best = -b / (2 * a)
    if not x.min() <= x_best <= x.max():
        return ScaleProfile(factors, costs, None, None, weights, s0)
    best = float(np.exp(x_best))
    return ScaleProfile(factors, costs, best, refined(best), weights, s0)


def scale_not_settled(profile: ScaleProfile, max_shift: float) -> str | None:
    """A trusted Sim(3) needs the overlap-symmetric cost to curve up around its scale and to be minimal
    within ``max_shift`` of it: otherwise the geometry does not pin the scale to that fraction (the 3DMatch
    redkitchen 7 -> 0 pair, 29 % overlap: the refinement ends 5 % small, the symmetric cost 1.4 % from it)."""
    lo, hi = min(profile.factors) - 1.0, max(profile.factors) - 1.0
    if profile.best_factor is None:
        return (f"scale not pinned down: the overlap cost does not curve up between {lo:+.0%} and {hi:+.0%} "
                "of the refined scale")
    shift = profile.best_factor - 1.0
    if abs(shift) > max_shift:
        return (f"scale not pinned down to {max_shift:.0%}: the overlap cost is least {shift:+.1%} from the "
                "refined scale")
    return None
