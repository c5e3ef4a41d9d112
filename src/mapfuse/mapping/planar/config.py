"""Settings of the 2D mapper's stages: odometry, loops, global localisation, the map-quality check."""

from __future__ import annotations

from dataclasses import field
from typing import Literal

from mapfuse.core.typed_config import Bool, Int, Num, typed_config
from mapfuse.mapping.planar.icp import PlanarICPConfig


@typed_config
class Odometry2DConfig:
    min_range: Num = 0.05  # m; closer readings are the robot itself
    max_range: Num = 40.0  # m; longer SICK readings are no-returns or 1-deg footprints too wide to match
    voxel_size: Num = 0.05  # m; local-map voxel
    max_points_per_voxel: Int = 2
    map_radius: Num = 30.0  # m; voxels farther from the robot are forgotten
    forget_step_m: Num = 1.0  # m travelled between two forgetting passes over the local map
    grid_cell: Num = 0.25  # m; cell of the local map's nearest-neighbour grid (searches visit rings of cells)
    keyframe_distance: Num = 0.10  # m travelled since the last keyframe
    keyframe_angle_deg: Num = 3.0
    normal_neighbours: Int = 7  # map points in each normal's PCA
    normal_radius: Num = 0.5  # m
    normal_max_flatness: Num = 0.2  # smaller / larger eigenvalue; above it the neighbourhood is no line
    # adaptive correspondence threshold (KISS-ICP): 3 sigma of the prediction's deviation
    initial_threshold: Num = 0.5  # m, before the deviation statistics exist
    min_threshold: Num = 0.10  # m; floor so sensor noise alone never starves the matcher
    max_threshold: Num = 1.0
    min_motion_for_threshold: Num = 0.02  # m; standing still says nothing about prediction errors
    use_odometry_prior: Bool = True  # predict with the log's wheel odometry when it has one
    # the wheel odometry interpolated from the log's ODOM messages at each scan's stamp instead of the
    # FLASER line's copy (the last message received, up to a period old); measured on ACES: increments
    # correlate 0.92 instead of 0.83 with the scan matcher's, short relations 0.0361 -> 0.0335 m (fused chain)
    scan_time_odometry: Bool = True
    odometry_max_gap_s: Num = 0.5  # ODOM messages farther apart than this are a dropout: not interpolated
    # the laser-to-odometry time offset, estimated from the agreement of the two yaw-rate signals
    # (scan_time_odometry.estimate_time_offset) over a first odometry pass of the log's first scans, then
    # applied to the prediction, the prior and the pose graph's wheel factors (ACES: -0.08 s; with loops
    # 0.0350 m / 0.335 deg without it, 0.0346 / 0.325 with it; odometry only 0.121 -> 0.050 m)
    estimate_time_offset: Bool = True
    time_offset_scans: Int = 1000  # of the first pass (ACES: 2 min of driving with a dozen turns)
    # the offset is adopted only when it lowers the yaw disagreement by this fraction (ACES: 0.68 -> 0.25 deg);
    # a start without turns leaves a flat curve whose minimum means nothing
    time_offset_min_gain: Num = 0.1
    time_offset_max_s: Num = 0.25  # searched within +- this (a few message periods)
    time_offset_step_s: Num = 0.0125
    # the wheel odometry also enters each registration as a prior with these sigmas per scan increment
    # only on scans whose odometry is at their stamp (scan_time_odometry): measured on ACES, with loops
    # 0.0344 m / 0.375 deg without it, 0.0346 / 0.345 with it (0.0342-0.0346 m / 0.335-0.345 deg for
    # icp.point_sigma 0.015-0.03); with the lagging FLASER copies it hurt (yaw increments a message late)
    odometry_prior: Bool = True
    odometry_sigma_floor_m: Num = 0.005
    odometry_sigma_per_m: Num = 0.1
    odometry_sigma_floor_rad: Num = 0.002
    odometry_sigma_rad_per_rad: Num = 0.1
    odometry_sigma_rad_per_m: Num = 0.05
    # localisation on a prior map (localize2d): each scan predicted by this odometry's increment and held to
    # it by a prior of these sigmas per scan (loose against the map's pull, firm along a corridor)
    localize_with_odometry: Bool = True
    localize_prior_sigma_m: Num = 0.02
    localize_prior_sigma_rad: Num = 0.005
    # a scan the map pulls farther from its odometry prediction than this many of those sigmas keeps the prediction
    # (a look-alike stretch of corridor; ACES 2000-2999 relation error 0.136 m without the gate, 0.055 m with it)
    localize_gate_sigmas: Num = 10.0
    # recovery: a registration that leaves fewer than recovery_min_fraction of the scan's points within
    # recovery_distance_m of the local map's lines (mit-csail scan 1583: the FLASER odometry frozen for four
    # scans, then 85 deg in one, and ICP settles on a pose explaining 4% of the scan) is searched again over
    # a grid of poses around the prediction on the local map's distance field, refined by ICP, and kept when
    # it explains recovery_min_gain more of the scan
    recovery: Bool = True
    recovery_distance_m: Num = 0.10
    recovery_min_fraction: Num = 0.5
    recovery_min_gain: Num = 0.1
    recovery_radius_m: Num = 0.5  # translation searched around the prediction ...
    recovery_step_m: Num = 0.1
    recovery_yaw_deg: Num = 90.0  # ... and yaw (a turn the wheels missed or invented)
    recovery_yaw_step_deg: Num = 1.0
    recovery_points: Int = 200  # scan points scored per hypothesis
    icp: PlanarICPConfig = field(default_factory=PlanarICPConfig)


@typed_config
class Loop2DConfig:
    enabled: Bool = True
    every_keyframes: Int = 10  # try a loop from every Nth keyframe
    min_travel: Num = 8.0  # m along the path between the two keyframes
    search_radius: Num = 2.0  # m around the current estimate, plus the drift allowance
    drift_per_metre: Num = 0.02  # m of extra search radius per metre travelled since the candidate
    max_search_radius: Num = 6.0
    max_candidates: Int = 2  # nearest candidates verified per query
    submap_keyframes: Int = 10  # keyframes each side of the candidate in its submap
    query_keyframes: Int = 3  # keyframes each side of the query fused into the query scan
    # verification: a loop enters the graph only when the registration explains the scan well
    min_inlier_fraction: Num = 0.75
    max_rmse: Num = 0.04  # m, point-to-line
    inlier_distance: Num = 0.10  # m; final matching threshold
    coarse_step_m: Num = 0.20  # correlative search: coarse grid over the search disc ...
    coarse_step_deg: Num = 2.0
    coarse_yaw_range_deg: Num = 24.0
    fine_step_m: Num = 0.05  # ... then a fine grid around the coarse peak, then ICP
    fine_step_deg: Num = 0.5
    coarse_points: Int = 200  # query points scored per hypothesis
    min_coarse_score: Num = 0.3  # mean Gaussian match score of the best hypothesis
    ambiguity_distance_m: Num = 0.5  # a second peak this far from the best ...
    max_ambiguity: Num = 0.95  # ... scoring above this fraction of the best makes the match ambiguous
    icp_min_inlier_fraction: Num = 0.1
    # the submap's line normals for the verifying ICP (as the odometry's: k neighbours within a radius,
    # flat enough to be a line) and the cell of its search grid (searches visit rings of cells)
    normal_neighbours: Int = 7
    normal_radius: Num = 0.5  # m
    normal_max_flatness: Num = 0.2
    grid_cell: Num = 0.25  # m
    robust_kernel: str = "cauchy"  # cauchy | huber | none
    # in sigmas (whitened residual); measured on ACES: 1 sigma ignores true loops that correct 0.85 m of
    # drift (their residual starts at ~85 sigma), 10 keeps them (long relations 0.15 -> 0.06 m), 30 lets bad ones pull
    robust_scale: Num = 10.0
    covariance_inflation: Num = 4.0  # loops are weighted less than their registration claims
    # consistency: measured on ACES and mit-csail with the Cauchy kernel alone, the accepted loops' residuals
    # after the final optimisation are <= 5 sigma for the true ones and 430-560 sigma (2.1-2.8 m off) for the
    # five wrong ones the kernel held off; the gates sit between, far from both
    consistency_updates: Int = 3  # iSAM2 updates after a query's loops enter, before their residual is read
    # a new loop still this many sigmas off after those updates: the odometry and the earlier loops refuse it.
    # Measured (bench/suites/mapping2d.py): the loops ACES refused at 50 sat at 425-487 sigma; true loops that undo a
    # large drift sit higher than 50 while the kernel holds them weak (mit-csail: 13 refused at 87-499 sigma;
    # without any gate its map's conflict fraction went 0.065 -> 0.047, and the final check removed the two
    # at 402 and 490 sigma), so the gate sits below ACES's refused ones and the final check does the rest
    max_entry_residual_sigmas: Num = 350.0
    max_final_residual_sigmas: Num = 20.0  # after the batch solution: removed, and the graph solved again
    removal_fraction_of_worst: Num = 0.5  # each round removes the loops above this fraction of the worst
    max_removed_loops: Int = 50  # then the map is what it is (the quality check says how good)


@typed_config
class GlobalLocalization2DConfig:
    query_scans: Int = 10  # first scans fused by the wheel odometry into the query (1 s of ACES)
    query_points: Int = 150  # of them scored per coarse hypothesis
    coarse_step_m: Num = 0.4  # exhaustive grid over the map's free cells ...
    coarse_step_deg: Num = 3.0  # ... and every heading
    # the distance fields are this many times finer than the hypothesis steps (a score sharper than the step
    # it is sampled at); the candidate positions are every this many field cells
    field_subdivision: Int = 2
    # exhaustive: every field_subdivision-th free cell and every heading scored; branch_and_bound: every free
    # cell, bounded by max-pyramids of this many levels (branch_bound2d; the same best as the exhaustive
    # search over those cells; ACES one-pass map: 0.22 s, 177 k bounds, against 2.7 s, 2.98 M scores, same
    # pose and scores); auto: branch and bound when the exhaustive search would score more than
    # branch_bound_min_hypotheses
    search: Literal["auto", "exhaustive", "branch_and_bound"] = "auto"
    branch_bound_levels: Int = 6
    branch_bound_min_hypotheses: Int = 1_000_000
    min_clearance_m: Num = 0.2  # a candidate position this far from any map point (free space)
    refine_peaks: Int = 20  # best coarse peaks refined ...
    peak_separation_m: Num = 1.0  # ... at least this far apart
    fine_step_m: Num = 0.1
    fine_step_deg: Num = 1.0
    min_score: Num = 0.5  # fine score of the best peak (mean Gaussian match of the query points)
    max_ambiguity: Num = 0.9  # a second place scoring above this fraction of the best: refuse
    min_inlier_fraction: Num = 0.8  # of the query within the loop inlier distance after ICP


@typed_config
class MapQualityConfig:
    """The map-quality check (map_quality2d): scan endpoints in cells that other scans saw through."""

    # occupancy cell; twice the written map's voxel: a good map's walls are a few cm thick (pose noise), so a
    # wall's hits and the rays that stop just short of it share no cell
    cell_m: Num = 0.10
    # rays stop this far short of their endpoint: a ray grazing a wall at a shallow angle crosses the wall's
    # cells just before it hits (measured: at 1 cell the good maps' conflict fraction doubles)
    ray_margin_m: Num = 0.30
    own_wall_cells: Int = 2  # cells around a scan's own endpoints where its rays clear nothing
    max_ray_m: Num = 30.0  # longer rays are skipped: at 1-deg beams they are 0.5 m apart, a sparse test
    # ... and so are rays whose beam, one beam step wide, spans more than this many cells (the log's own beam
    # step: 11.5 m at 1 deg, 23 m at 0.5 deg): a beam returns the nearest thing in its footprint, so its centre
    # line claims free space its edge may have hit. The good maps' conflict fraction comes from those rays:
    # ACES 0.045 at 30 m, 0.025 at 10 m; fr-clinic (median range 11.5 m) 0.064 -> 0.015; fr079 broken by its
    # wheels 0.120 -> 0.102, fixed 0.021 -> 0.019 (all scans of the final maps, bench/suites/mapping2d.py)
    max_ray_footprint_cells: Num = 2.0
    min_free_rays: Int = 2  # a cell seen through once may be a person walking by
    # a cell counts as free when this many times more rays crossed it than ended in it: glass, railings and
    # chairs are hit by some rays and seen through by others (ACES good map: 12% of the points at 1, 4.6% at 4)
    free_to_hit_ratio: Num = 4.0
    max_scans: Int = 1500  # the scans checked, evenly spread over the keyframes (bounds the time)
    window_scans: Int = 50  # consecutive checked scans in a window (a stretch of a few metres)
    # the map is flagged poor above these. Measured with the defaults (bench/suites/mapping2d.py, rays as long as
    # the beams allow): the good maps, whole log / worst window: aces 0.030 / 0.098, intel 0.010 / 0.048, fr079
    # 0.021 / 0.107, mit-csail 0.013 / 0.064, fr-clinic 0.017 / 0.080. Broken ones: ACES's first 3,000 scans
    # with a wrong loop forced in 0.041 / 0.191 (good: 0.024 / 0.078), fr079 fused with its backward-counting
    # wheels 0.11 / 0.35, intel with the wheel gate at 10 sigma 0.041 / 0.549. The window limit lies between
    # the worst good window (0.107) and the mildest broken one (0.191)
    max_conflict_fraction: Num = 0.05
    max_window_conflict_fraction: Num = 0.15
