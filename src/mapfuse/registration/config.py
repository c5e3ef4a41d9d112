"""Typed registration configs, validated at construction (pydantic dataclasses).

Types, ranges and choices are checked when a config is made (also by ``dataclasses.replace``), and a
bad value raises :class:`InputError` with one line naming the key. ``None`` means "derive from the
data": the stage that derives it says so in its result, and never overrides a value the user set.
The reasons for the thresholds' values (their measurements) are in BENCHMARKS.md.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Literal, Optional

from pydantic import Field

from mapfuse.core.errors import InputError
from mapfuse.core.typed_config import Bool, Fraction, Int, NonNeg, Num, Pos, Viewpoint, typed_config

Method = Literal["p2p", "p2plane", "plane2plane", "gicp", "fgicp"]
Kernel = Literal["none", "huber", "cauchy", "geman_mcclure", "tls"]


@typed_config
class FineConfig:
    method: Method = "gicp"
    with_scale: Bool = False
    max_correspondence_distance: Optional[Pos] = None  # None: 4 x voxel (or resolution)
    # None: 50, and a cost still falling past them gets up to extra_iterations_while_improving more, improving_window
    # at a time (p2p from 5 deg on the full-resolution 3DMatch redkitchen 7 -> 0 fragment: 63 iterations; before,
    # "did not converge within 50"); a number given is a hard limit (verification's 15-iteration refinements)
    max_iterations: Optional[Int] = Field(None, ge=1)
    extra_iterations_while_improving: Int = Field(150, ge=0)
    improving_window: Int = Field(10, ge=1)
    # "still falling": the truncated cost dropped by more than this (relative) over the window; a cost flatter than
    # that ends the iteration with the lowest-cost pose and ``stopped_improving`` in the result
    improving_tolerance: Pos = 1e-4
    rotation_tolerance_rad: Optional[Pos] = None  # None: 1e-3 (p2p 1e-4: its fixed-point steps crawl)
    translation_tolerance: Optional[Pos] = None  # None: 1e-2 x voxel (or resolution); p2p 1e-3 x
    kernel: Optional[Kernel] = None  # None: "none" alone, "cauchy" in the coarse-to-fine pipeline
    kernel_scale: Optional[Pos] = None  # None: voxel size
    voxel_size: Optional[NonNeg] = None  # None: derived (extent / 100 for large clouds); 0: no downsampling
    pyramid_levels: Optional[Int] = Field(None, ge=1)  # None: 1 alone, 3 in the pipeline (voxel x 2^k)
    # None: 10 for fgicp and plane gicp (small_gicp's neighbourhood for the same covariances), 20 for the others
    k_neighbors: Optional[Int] = Field(None, ge=3)
    normal_radius: Optional[Pos] = None  # radius search for normals instead of k-NN
    source_viewpoint: Viewpoint = None
    target_viewpoint: Viewpoint = None
    fgicp_epsilon: Pos = Field(1e-3, lt=1)  # plane covariance thickness relative to its extent
    gicp_min_eigen_ratio: Pos = Field(1e-3, le=1)  # GICP covariance thickness / floor relative to its extent
    # "plane": I - (1 - e) n n^T (Segal's, small_gicp's); "normalised": C / l_max floored at e. None: plane when
    # rigid (small_gicp's accuracy), normalised with a scale (planes let a flat tile's scale collapse; BENCHMARKS.md)
    gicp_covariance: Optional[Literal["plane", "normalised"]] = None
    # voxel grid anchored at each cloud's mean, or "lattice": the world's (small_gicp's / Open3D's floor(p / v)),
    # the same voxels in any crop; not the default: on a 5 km urban tile georef's scale then depends on the
    # grid phase at 80-330 m voxels (tests/jobs/test_output_sets.py, BENCHMARKS.md issue 10, fourth round)
    voxel_anchor: Literal["mean", "lattice"] = "mean"
    degeneracy_ratio: Pos = Field(1e-4, lt=1)  # Hessian eigenvalue ratio below which a direction is unconstrained
    min_correspondences: Int = Field(10, ge=3)
    anderson_memory: Int = Field(5, ge=0)  # p2p: past steps Anderson acceleration mixes (0: plain steps)
    num_threads: Int = Field(2, ge=0)  # compiled loop and neighbour search; 0: every core

    def __post_init__(self):
        if self.with_scale and self.method == "fgicp":
            raise InputError("fgicp estimates a rigid transform (6 parameters); use p2p/p2plane/plane2plane/gicp with scale")

    def validate(self) -> FineConfig:
        """Kept for callers of the first version: a FineConfig is validated when it is made."""
        return self

    def to_dict(self) -> dict:
        return asdict(self)


@typed_config
class GlobalConfig:
    voxel_size: Optional[Pos] = None  # None: the target's RMS radius / 30
    feature_radius_factor: Pos = 5.0  # FPFH radius = factor x voxel
    normal_radius_factor: Pos = 2.5
    with_scale: Bool = True
    scale_range: tuple[Pos, Pos] = (0.01, 100.0)  # allowed scale target/source
    scale_hypotheses: Int = Field(9, ge=1)  # feature radii tried around the extent-ratio prior
    scale_hypothesis_span: Num = Field(4.0, ge=1)  # hypotheses cover prior / span .. prior * span
    # with an unknown scale: "climb" evaluates hypotheses from the prior's outward, next to the best so far, until a
    # clear peak of their best candidate's min(fitness, coverage) (global_._climb); "all" every one, nearest the
    # prior first (without viewpoints; in log-scale order with them), both ending at a decisive hypothesis
    scale_search: Literal["all", "climb"] = "climb"
    scale_climb_beyond: Int = Field(1, ge=1)  # "climb": hypotheses evaluated past the best on each side
    # "climb": the best hypothesis ends the search when it scores this many times every other (true peaks 1.2-3.5x
    # their neighbours, LiDAR / top2 -> bun000; the noisy floor far from the true scale 1.05-1.15x)
    scale_climb_clear_ratio: Num = Field(1.3, ge=1)
    max_correspondences: Int = Field(1500, ge=3)
    mutual_filter: Bool = True
    ratio_test: Num = Field(0.95, gt=0, le=1)  # Lowe ratio on the two best feature distances (1 disables)
    inlier_factor: Pos = 1.5  # consistency / inlier threshold = factor x target voxel
    min_consensus: Int = Field(6, ge=3)
    min_fitness: Fraction = 0.25  # fraction of source points near the target after alignment
    min_coverage: Fraction = 0.05  # fraction of target points near the aligned source
    min_overlap: Fraction = 0.45  # sqrt(fitness x coverage): true poses >= 0.69, wrong ones <= 0.37 (BENCHMARKS.md)
    # below min_overlap (no sensor positions), trusted only if the overlapping points coincide: inlier RMSE / voxel
    # after the narrowing refinement, right 0.47-0.68, wrong and stable 0.68-0.80 (the 0.68 one: a rival at 98 %)
    max_low_overlap_rmse: Pos = 0.72
    # where stability is not measured (an answer at or above min_overlap whose fitness alone is low):
    min_low_overlap: Fraction = 0.13  # that path's sqrt(fitness x coverage): true >= 0.144, near misses 4-13 deg off <= 0.125
    min_low_overlap_consensus: Int = Field(10, ge=3)  # that path's consensus (true: 11-222 matches)
    # verify.overlap_constraint (true: 0.038-0.063; a pose slid 1.1 m along a wall and floor: 0.017)
    min_low_overlap_constraint: Fraction = 0.03
    # the low-overlap path's re-initialisation test (stability.py): starts this far off the answer ...
    stability_angle_deg: Pos = 3.0
    stability_shift_voxels: Pos = 1.5
    # ... must come back this close (right answers: 0.00-0.02 deg / 0.00 voxel; wrong ones within the RMSE:
    # >= 0.96 deg or >= 2.3 voxels; BENCHMARKS.md "fourth round")
    max_stability_deg: Pos = 0.25
    max_stability_voxels: Pos = 0.25
    # a stable answer's sqrt(fitness x coverage): right 0.083-0.146 on scanner crops 21-22 m apart
    min_stable_overlap: Fraction = 0.07
    # a stable low-overlap answer's rival (verify's ambiguity): right 0-0.36, stable wrong ones 0.31-0.98
    max_low_overlap_ambiguity: Fraction = 0.5
    # the full-graph search's refinements, rigid, windows in inlier thresholds narrowing (verify.refine_narrowing):
    # both, since each keeps a true pose where the other drifts 2-5 deg (scanner crops 21 m apart; BENCHMARKS.md);
    # the first also refines every low-overlap answer before its evidence is read
    low_overlap_refine_windows: tuple[tuple[Pos, ...], ...] = ((2.0, 1.0, 0.5), (1.0, 0.5))
    # a trusted low-overlap answer's last refinement (global_.polish_low_overlap): at the global voxel / this factor,
    # windows in inlier thresholds narrowing (a 12 % overlap settles 4 deg off at the global voxel, 0.6 deg at half)
    low_overlap_polish_factor: Num = Field(2.0, ge=1)
    low_overlap_polish_windows: tuple[Pos, ...] = (1.0, 0.5)
    polish_max_points: Int = Field(16_000, ge=20)  # per cloud at that finer voxel (~0.1 s per refinement)
    # a polish moving the answer farther than this is not kept (the evidence vouched for the answer's basin)
    polish_max_move_deg: Pos = 6.0
    polish_max_move_voxels: Pos = 3.0
    max_points: Int = Field(4000, ge=20)  # per cloud after downsampling (features are O(n k))
    clique_seeds: Int = Field(5, ge=1)  # greedy cliques grown per scale hypothesis
    # "full": top-k matches and cliques of the whole compatibility graph (TEASER++ / KISS-Matcher style);
    # on the LiDAR crops (15-30 % overlap) it finds no better pose than "greedy" (BENCHMARKS.md), so not the default
    clique_search: Literal["greedy", "full"] = "greedy"
    top_k_matches: Int = Field(2, ge=1)  # "full": nearest features per point, both ways
    # greedy, rigid, no viewpoints: an untrusted answer is searched again with "full" (scanner crops at 12-18 %
    # overlap by area: found 6 of 9 poses vs 2 of 12 greedy; BENCHMARKS.md)
    escalate_to_full: Bool = True
    max_graph_matches: Int = Field(12_000, ge=3)  # "full": matches in the graph (n^2 bytes of adjacency)
    graph_tolerance: Pos = 0.5  # "full": pairwise distances agree within this x the inlier threshold
    verify_candidates: Int = Field(5, ge=1)  # candidates refined by ICP before choosing
    # a candidate with both of these ends the scan over scale hypotheses (no viewpoints; BENCHMARKS.md):
    decisive_overlap: Fraction = 0.6  # sqrt(fitness x coverage): true 0.71 bunny / 0.83-0.86 LiDAR, wrong scales <= 0.40
    decisive_consensus: Int = Field(60, ge=3)  # true 234-259 bunny / 170-281 LiDAR, wrong scales <= 42
    max_ambiguity: Fraction = 0.6  # a distinct rival scoring above this fraction of the winner: untrusted
    # sensor positions in each cloud's own frame (single scans: LiDAR sweep, range scan, depth frame).
    # Given, an alignment that puts points where the other sensor saw empty space is rejected.
    source_viewpoint: Viewpoint = None
    target_viewpoint: Viewpoint = None
    max_free_space_violation: Fraction = 0.08  # true poses <= 0.064, wrong ones >= 0.10 (bunny, LiDAR)
    free_space_weight: NonNeg = 5.0  # with both viewpoints: score = min(fitness, coverage) - weight x violation
    verify_per_hypothesis: Int = Field(12, ge=1)  # with viewpoints: candidates screened per scale hypothesis
    # with viewpoints and an unknown scale: hypotheses whose best candidate overlaps most evenly get that whole share
    # (the true one led on top2 -> bun000 with min(fitness, coverage) 0.33-0.47 vs <= 0.30 in 20 of 20 poses), the
    # others this many
    verify_full_hypotheses: Int = Field(1, ge=1)
    verify_per_other_hypothesis: Int = Field(2, ge=1)
    coarse_points: Int = Field(1000, ge=20)  # with viewpoints and an unknown scale: points of each cloud in the coarse overlap
    screen_points: Int = Field(1000, ge=20)  # source points of the screening refinement
    # screened below this fraction of the leader's score: not refined in full (cannot win nor rival it at max_ambiguity)
    full_refine_ratio: Fraction = 0.5
    pair_samples: Int = Field(40_000, ge=1)  # oriented correspondence pairs drawn per scale hypothesis
    pair_candidates: Int = Field(12, ge=1)  # distinct poses kept from them
    min_fitness_with_viewpoints: Fraction = 0.15
    min_fine_fitness_with_viewpoints: Fraction = 0.1  # the pipeline's fine stage (top2 -> bun000, true: 0.135-0.144)
    # the pipeline's fine stage after a low-overlap answer it keeps in place (scanner crops 21 m apart: true 0.18)
    min_fine_fitness_low_overlap: Fraction = 0.1
    min_overlap_with_viewpoints: Fraction = 0.15
    # the global stage with viewpoints and an unknown scale: refinements started this far above and below the answer's
    # scale must return within max_global_scale_change (a neighbouring scale hypothesis' answer on top2 -> bun000's
    # sliver of overlap drifts away; BENCHMARKS.md sim3trust)
    global_scale_probe: Fraction = 0.05
    max_global_scale_change: Fraction = 0.025  # right 0.00004-0.0124 (4 pairs, 120 poses), trusted-wrong 0.055-0.23
    max_trusted_scale_change: Fraction = 0.01  # a trusted Sim(3): refinements from +-scale_probe agree this well
    scale_probe: Fraction = 0.03  # the scale errors seen trusted on a partial room-scale overlap
    # a trusted Sim(3)'s scale re-read from fixed-scale rigid refinements at these steps (trust.scale_profile): the
    # overlap-symmetric cost's minimum (a parabola through them) replaces the Sim(3) refinement's scale, which a
    # partial overlap pulls toward what fits it (3DMatch redkitchen 1 -> 0: +1.15 %, the profile's +0.5-0.8 %)
    scale_profile_steps: tuple[float, ...] = (-0.02, -0.01, 0.0, 0.01, 0.02)
    # ... and the answer is trusted only if that minimum lies within this of the refined scale (right answers
    # 0.2-0.5 % on hotel3 / redkitchen 1 -> 0, the 5 %-off redkitchen 7 -> 0 answers 1.4 %; bench/diagnostics/scale_profile.py)
    max_trusted_scale_shift: Fraction = 0.01
    # a sensor's positions, given, must lie above the target's lowest surface: a near-flat aerial map
    # fits its flip (surface seen from below) about as well as the truth (urban tile: 96.5 % within 10 ft)
    # (1.0 turns the check off: a session driven mostly under roofs against an airborne map without a floor)
    max_positions_below_surface: Fraction = 0.5
    below_surface_cell_voxels: Pos = 2.0  # columns of this many voxels: a voxel-sparse map still has a floor in each
    below_surface_tolerance_voxels: NonNeg = 1.0  # a sensor this close under the lowest point is noise, not a flip
    seed: Int = Field(0, ge=0)
    num_threads: Int = Field(2, ge=0)  # neighbour search and refinements; 0: every core

    def __post_init__(self):
        lo, hi = self.scale_range
        if not lo < hi:
            raise InputError(f"GlobalConfig.scale_range: the lower bound must be below the upper, got ({lo}, {hi})")


def both_viewpoints(cfg: GlobalConfig) -> bool:
    """Both sensors known: the global stage orients normals and searches oriented pairs, the pipeline
    keeps its fine stage at the finest level."""
    return cfg.source_viewpoint is not None and cfg.target_viewpoint is not None
