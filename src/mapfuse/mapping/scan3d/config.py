"""Typed configuration of 3D mapping (odometry, Scan Context loops, scan input): every threshold here."""

from __future__ import annotations

from typing import Literal, Optional

from pydantic import Field

from mapfuse.core.typed_config import Bool, Fraction, Int, NonNeg, Pos, typed_config


@typed_config
class Odometry3DConfig:
    method: Literal["fgicp", "gicp", "p2plane"] = "fgicp"  # fgicp | gicp | p2plane (mapfuse.registration methods)
    voxel_size: Optional[Pos] = None  # m, local-map voxel; None: max_range / 100 (KISS-ICP's rule)
    source_voxel_factor: Pos = 1.0  # the scan registered: factor x voxel (KISS-ICP 1.5; 1.0 halves the ATE) ...
    map_voxel_factor: Pos = 0.5  # ... and inserted into the map at factor x voxel (KISS-ICP)
    min_range: NonNeg = 0.0  # m from the sensor; closer points are the platform itself
    max_range: Optional[Pos] = None  # m; None: the first scan's 99th-percentile range
    max_points_per_voxel: Int = Field(20, ge=1)
    window_keyframes: Int = Field(0, ge=0)  # > 0: the local map holds only the last N keyframes (a sliding window)
    map_radius_factor: Pos = 1.0  # voxels farther than factor x max_range from the sensor are forgotten
    k_neighbors: Int = Field(10, ge=3)  # normals of scan and map (FGICP plane covariances; 6: see BENCHMARKS.md)
    # FGICP searches the scan's normals in a voxel hash of cells this factor x the scan's voxel: the k
    # nearest of a voxel-spaced surface lie within ~1.8 voxels for k = 10, and the 27 cells hold every
    # point within one cell; the map's cells are its voxel (its points are >= 4x denser)
    normal_cell_factor: Pos = 2.0
    # FGICP's map normals: False estimates a point's normal once, when it enters the map (from the map with
    # its keyframe in it); True also re-estimates, at each keyframe, every older point whose k nearest the
    # keyframe changed (the normals of a full estimate; bench/suites/mapping3d.py: 17-44 % more CPU per scan for
    # an RPE of 1.5 instead of 1.7 mm on 60 scans, mixed on 40: BENCHMARKS.md)
    refresh_map_normals: Bool = False
    fgicp_epsilon: Pos = Field(1e-3, lt=1)  # plane covariance thickness (FineConfig's FGICP default)
    degeneracy_ratio: Pos = Field(1e-4, lt=1)  # constraint eigenvalue ratio below which a direction is free
    min_correspondences: Int = Field(10, ge=6)  # fewer matches than this: the registration failed (FineConfig's)
    keyframe_distance: Optional[Pos] = None  # m since the last keyframe; None: 3 voxels
    keyframe_angle_deg: Pos = 10.0  # a new map costs its normals: every few scans, not every scan
    # adaptive correspondence threshold (KISS-ICP): 3 sigma of the constant-velocity model's error
    initial_threshold: Optional[Pos] = None  # m, before any statistics; None: 2 voxels
    min_motion_for_threshold: Optional[NonNeg] = None  # m; None: 0.1 voxel (standing still says nothing)
    min_threshold_factor: Pos = 0.5  # floor of the threshold, x voxel: noise alone must not starve matching
    max_threshold_factor: Pos = 10.0  # cap, x voxel: one bad prediction must not open the window to the whole map
    max_iterations: Int = Field(30, ge=1)
    # a step smaller than this ends the iterations: Gauss-Newton's last step is far larger than the error it
    # leaves, and a scan predicted within its threshold needs 2-3 steps (bench/suites/mapping3d.py: 1e-3 voxel /
    # 1e-4 rad took a step more per scan for no accuracy, see BENCHMARKS.md)
    convergence_translation_factor: Pos = 0.03  # x voxel
    convergence_rotation_deg: Pos = 0.05
    # a registration is accepted only when it explains the scan
    min_fitness: Fraction = 0.3
    # the reach of the first, coarse level (one scan point per cell of factor x voxel, matched within the
    # cell): a prediction 10-19 deg off moves a point at 10 m by 1.6-3.3 m, beyond the fine level's 27
    # cells of one voxel; hku2 scan 20 (0.38 m voxel, constant velocity 1.4 m off): 2 stays off, 3-6 recover
    coarse_factor: Pos = 3.0
    # each scan is also registered from the last pose (no motion): hand-held keyframes turn a median 7 deg
    # a step and reverse, and constant velocity is then further off than standing still
    zero_motion_hypothesis: Bool = True
    # the judge a wrong alignment cannot fake: the fraction of the scan within factor x voxel of the map
    # (the registrations' own fitness counts within their reach, where a scan slid 1.4 m still fits 0.47).
    # hku2 scan 20: the true pose 0.64, the alignment 1.4 m off 0.31
    tight_fitness_factor: Pos = 0.5
    # a scan is doubtful (kept out of the map, bridged with a large covariance) below this tight fitness,
    # or below doubtful_ratio x the median of the last usual_fitness_scans trusted scans. hku2: correct
    # steps fit 0.34 (min) / 0.66 (5th pct) / 0.95 (median), against a map of one keyframe 0.35-0.53;
    # alignments 1 m off 0.31-0.49 where the median was ~0.95
    min_tight_fitness: Fraction = 0.2
    doubtful_ratio: Fraction = 0.5
    # the median over this many trusted scans is the usual fitness
    usual_fitness_scans: Int = Field(10, ge=1)
    # a prediction that fits this share of the usual before any registration is close: it alone is registered,
    # without the coarse level (smooth motion: the cut-scan bench, bench/suites/mapping3d.py: CPU 31.7 -> 20.7 ms a scan;
    # hand-held keyframes' predictions fit 0.26-0.6 where the usual is 0.99, so they keep every start)
    close_prediction_ratio: Fraction = 0.9
    # doubtful scans in a row after which the motion is no longer predicted forward (from then on each scan
    # starts at the last pose), with a warning and a line in metrics.json
    lost_after: Int = Field(3, ge=1)
    failed_sigma_m: Pos = 0.5  # m: a failed registration's stand-in prediction is this uncertain ...
    failed_sigma_deg: Pos = 5.0  # ... and this in rotation
    # global registration (features, no guess) against the local map: "always" for sequences whose
    # steps exceed what a local ICP pulls in (a turntable turned by 45-90 deg), "on_failure" to recover
    global_registration: Literal["never", "on_failure", "always"] = "on_failure"  # never | on_failure | always
    global_max_iterations: Int = Field(100, ge=1)  # its fine stage's; large steps of RGB-D frames converge slowly
    sensor_at_origin: Bool = True  # each scan's sensor sits at its frame origin: free-space checks apply
    deskew: Literal["auto", "azimuth", "none"] = "auto"  # auto (per-point stamps when the scan has them) | azimuth (from the beam angle) | none
    num_threads: Int = Field(2, ge=0)


@typed_config
class Loop3DConfig:
    enabled: Bool = True
    min_keyframe_gap: Int = Field(2, ge=1)  # keyframes between query and candidate (neighbours overlap trivially)
    min_travel: NonNeg = 0.0  # m along the path; 0 lets a turntable sequence close its loop
    min_rotation_travel_deg: NonNeg = 90.0  # or degrees turned along the path, whichever is reached first
    # candidates: Scan Context (ring key, then column-shift distance) and / or the pose estimate
    scan_context: Bool = True
    up_axis: Int = Field(2, ge=0, le=2)  # the sensor axis that points up (z for LiDAR)
    sc_rings: Int = Field(20, ge=1)
    sc_sectors: Int = Field(60, ge=4)
    sc_max_range: Optional[Pos] = None  # m; None: the odometry's max range
    sc_min_points: Int = Field(20, ge=1)  # fewer points in range: no descriptor (found by proximity only)
    sc_ring_key_candidates: Int = Field(10, ge=1)  # nearest ring keys whose full distance is computed
    sc_max_distance: Fraction = 0.4  # Scan Context distance for a candidate (Kim and Kim use 0.3-0.5)
    proximity: Bool = True  # also keyframes whose estimated position lies within the search radius
    search_radius: Optional[Pos] = None  # m; None: 10 voxels
    drift_per_metre: NonNeg = 0.05
    max_candidates: Int = Field(3, ge=1)  # verified per query
    # verification by registration (the trust checks). Measured on hku2 (lidar3d_fastlio_keyframes, 534
    # candidates against optimized_poses.txt: 273 right within 0.4 m / 1.5 deg, 261 wrong by > 1 m or 5 deg):
    # fitness and inlier RMSE overlap (right 0.10-0.96 / 0.24-0.38 m, wrong 0.03-0.88 / 0.27-0.52 m, voxel
    # 0.38 m), so they only screen; the decision is the estimate, reverse and tight-fitness checks below
    min_fitness: Fraction = 0.3
    max_rmse_factor: Pos = 1.1  # inlier RMSE <= factor x voxel: every right hku2 loop was <= 1.0 voxel
    # the verified pose may differ from the pose estimate by the drift the odometry can have gathered between
    # the two keyframes (drift_per_metre x the path between them) plus this many voxels: hku2's right loops
    # differ by <= 0.17 m (95 %), its wrong ones (slides along the hall, 1.3-5 m) by >= 1.25 m; 2 voxels
    # let one wrong hkumb loop through (1.35 m off, voxel 0.77 m)
    max_estimate_change_factor: Pos = 1.0
    # registered the other way round (candidate onto query, from the inverse), the loop must come back to
    # itself within factor x voxel and max_reverse_deg: right hku2 loops 0.03 m / 0.13 deg median (0.26 m /
    # 0.62 deg at 95 %), wrong ones 0.47 m / 2.1 deg
    max_reverse_factor: Pos = 0.5
    max_reverse_deg: Pos = 1.0
    # the fraction of the query within tight_fitness_factor x voxel of the candidate's points (its map voxel
    # scan), which a slid alignment cannot fake as the matching distance of the registration's fitness
    # allows: right hku2 loops 0.36 median, wrong 0.06
    tight_fitness_factor: Pos = 0.5
    min_tight_fitness: Fraction = 0.2
    correspondence_factor: Pos = 2.0  # final matching distance = factor x voxel
    coarse_factor: Pos = 6.0  # a first pass at factor x voxel pulls the estimate in
    free_space: Bool = True  # sensors at their frame origins: an alignment into seen-empty space fails
    max_free_space_violation: Fraction = 0.08
    # the verification's own registration (scan to scan at the odometry voxel)
    # the clouds registered: factor x the odometry voxel. 0.5 (bench/suites/mapping3d_real.py's loop search on the
    # same odometry): hkumb 338 loops right instead of 296, ATE 0.143 instead of 0.185 m, but hku2 accepted a
    # wrong loop (86 -> 115, 1.3 m: it confirmed the odometry's one slid scan)
    verify_voxel_factor: Pos = 1.0
    verify_k_neighbors: Int = Field(10, ge=3)  # the odometry's k: both clouds are at its voxel
    verify_max_iterations: Int = Field(50, ge=1)  # a loop starts from a Scan Context yaw, farther than an odometry step
    verify_tolerance_factor: Pos = 1e-3  # x voxel: a loop edge is one registration, refined further than a step
    free_space_tolerance_factor: Pos = 1.5  # x voxel: a point this close to a surface seen is not in free space
    robust_kernel: Literal["cauchy", "huber", "none"] = "cauchy"
    # in sigmas of the whitened loop residual: the odometry's drift between the loop's ends is already many
    # loop sigmas (bunny: 0.45 deg against 0.05 deg), and Cauchy at 1 sigma weighted the true loop ~1 / 80;
    # at 10 it pulls (bun315: 0.45 -> 0.09 deg) while a loop metres off is still weighted ~1e-3
    robust_scale: Pos = 10.0
    covariance_inflation: Pos = 4.0
    sigma_floor_m: NonNeg = 0.002  # the odometry edges' floors: a loop is one registration, like an odometry step
    sigma_floor_deg: NonNeg = 0.05


@typed_config
class PoseGraph3DConfig:
    odometry_sigma_floor_m: NonNeg = 0.002
    odometry_sigma_floor_deg: NonNeg = 0.05


@typed_config
class Localize3DConfig:
    """Tracking in a fixed prior map (`mapfuse localize`); the registration settings are Odometry3DConfig's."""

    # consecutive failed registrations after which the pose is searched again over the whole map (global
    # registration with its trust checks): the constant-velocity bridge drifts and a lost tracker never recovers
    relocalize_after: Int = Field(3, ge=1)
    # the first pose: the coarse-to-fine pipeline's fine fitness below this is no localisation
    min_initial_fitness: Fraction = 0.3
    # every accepted pose: this fraction of the scan (at the registration voxel) within map_fitness_voxels x
    # voxel of the map. The registration's own fitness counts inside its adaptive threshold (up to 10 voxels),
    # where a scan slid metres along the ground still "fits" 0.9; within one voxel true poses fit 0.97-0.99
    # and such slides 0.04-0.35 (bench/localize3d.py's scans, kidnapped by 3-12 steps along the circle)
    min_map_fitness: Fraction = 0.5
    map_fitness_voxels: Pos = 1.0


