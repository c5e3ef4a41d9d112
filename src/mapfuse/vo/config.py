"""Typed configuration of the visual-odometry front end: every threshold lives here, not in the code.

Pydantic dataclasses (mapfuse.registration.config.typed_config): types and ranges are checked when a
config is made, and the ``vo`` branch of mapfuse.config's tree is this model, so a YAML file, Python code
and ``mapfuse defaults vo`` share one schema and one loader (mapfuse.config.load_config)."""

from __future__ import annotations

from dataclasses import asdict, field
from typing import Literal

from pydantic import Field

from mapfuse.core.typed_config import Bool, Fraction, Int, NonNeg, Pos, typed_config


@typed_config
class FeatureConfig:
    """Bucketed corner detection (uniform spread over the image, the aerial/ground paper's sampling)
    and pyramidal KLT tracking with a forward-backward check."""

    # the sequence front end: "klt" (Shi-Tomasi corners tracked frame to frame by pyramidal KLT) or "orb"
    # (ORB keypoints, as the aerial/ground paper uses them, matched frame to frame by Hamming distance to
    # the track's last descriptor within ``orb_search_px`` of the predicted pixel; mapfuse vo --features)
    detector: Literal["klt", "orb"] = "klt"
    grid_cols: Int = Field(12, ge=1)
    grid_rows: Int = Field(4, ge=1)
    max_features: Int = Field(1500, ge=1)  # target number of live tracks per frame
    quality_level: Fraction = 0.005  # Shi-Tomasi, relative to the strongest corner of the cell
    min_distance_px: Int = Field(9, ge=1)
    klt_window: Int = Field(11, ge=1)  # small: the motion prediction has already removed most of the flow
    klt_levels: Int = Field(3, ge=1)
    guess_points: Int = Field(150, ge=1)  # wide-window KLT on a subset when no motion is known yet (a homography guess)
    guess_window: Int = Field(31, ge=1)
    guess_levels: Int = Field(4, ge=1)
    fb_max_px: Pos = 1.0  # forward-backward round-trip error that rejects a track
    fb_map_tracks_skip: Bool = True  # tracks of map points skip the check (PnP's reprojection test vets them)
    orb_features: Int = Field(3000, ge=1)  # ORB for image pairs (relpose): descriptors, ratio + mutual checks
    ratio: Fraction = 0.8
    refine_matches: Bool = True  # KLT sub-pixel refinement of the ORB matches (relpose)
    refine_window: Int = Field(11, ge=1)
    refine_levels: Int = Field(1, ge=1)  # the descriptor match is already within a few px
    refine_fb_px: Pos = 0.3  # forward-backward error that rejects a refined match
    refine_max_shift_px: Pos = 3.0  # farther from the ORB match than this: KLT slid to other structure
    orb_search_px: Pos = 12.0  # detector "orb": search radius around a map point's projected pixel
    orb_search_wide_px: Pos = 40.0  # ... around a track's rotation-only / homography guess (no depth known)
    orb_max_hamming: Int = Field(64, ge=0)  # of 256 bits: ORB-SLAM's TH_HIGH is 100, its TH_LOW 50
    # nearest / second-nearest within the search radius: dense FAST corners put several keypoints in a 40 px
    # circle (turn_51: 0.9 with orb_detect_factor 12 loses the start, 26 of 51 frames posed)
    orb_ratio: Fraction = 0.95
    # ORB keypoints detected per frame, this many times max_features: the bucketed tracks sit in weak cells
    # that a smaller cap leaves out (KITTI 07_160, frame 19: 4 -> 47 % of the tracks re-found, 12 -> 61 %;
    # with ratio 0.95, bench/suites/vo_kitti.py ATE % of path, 12 & 0.9 -> 30 & 0.95: 07_160 0.573 -> 0.220,
    # 06_0-50 0.325 -> 0.312, turn_51 lost -> 0.366)
    orb_detect_factor: Int = Field(30, ge=1)
    orb_fast_threshold: Int = Field(7, ge=1)  # low: KITTI's dark road sides still give corners in every cell
    # detector "klt": KLT's pixels snapped by cornerSubPix each frame (as ORB's are). Off: it does not help every
    # sequence (bench/suites/vo_kitti.py ATE % of path, off -> on: 07_160 0.552 -> 0.497, 06_0-50 0.127 -> 0.085,
    # turn_51 0.182 -> 0.260)
    klt_subpix: Bool = False
    orb_subpix: Bool = True  # cornerSubPix on ORB positions (coarse pyramid levels quantise them by 1-3 px)


@typed_config
class TwoViewConfig:
    """Two-view geometry: RANSAC thresholds and the essential-vs-homography choice (ORB-SLAM's R_H)."""

    ransac_px: Pos = 1.0
    confidence: Fraction = 0.999
    homography_ratio: Fraction = 0.45  # R_H = S_H / (S_H + S_E) above this picks the homography
    min_inliers: Int = Field(50, ge=1)
    refine: Bool = True  # two-view bundle adjustment of the model's (R, t) on its inliers


@typed_config
class TriangulationConfig:
    min_parallax_deg: NonNeg = 1.0
    max_reprojection_px: Pos = 2.0
    max_depth_baselines: Pos = 300.0  # points farther than this many baselines carry no translation
    # new points only from rays within this angle of the optical axis in both keyframes: tracks near the side
    # borders grow the scale in the turns (bench/suites/vo_kitti.py, ATE % of path, 90 -> 30 deg: KITTI 07_160
    # 0.64 -> 0.55, the 98 deg turn 0.39 -> 0.18, 06 straight 0.128 -> 0.127; 35 deg and 32 deg help less)
    max_bearing_deg: Pos = 30.0
    # ... unless the frame tracks fewer landmarks than this: then the others top the map up (without it 28 deg
    # loses tracking in 07's first turn; 100 = twice keyframes.min_tracked, where a keyframe is forced anyway)
    map_tracks_target: Int = Field(100, ge=0)  # new points only from rays within this angle of the optical axis


@typed_config
class KeyframeConfig:
    """Insertion rules after the UAV thesis (section 3.1, ORB-SLAM2's policy): a keyframe once the frame
    tracks fewer than ``ref_ratio`` of its reference keyframe's points, or ``max_gap`` frames have
    passed, provided it still tracks ``min_tracked`` points and ``min_gap`` frames have passed."""

    min_gap: Int = Field(1, ge=1)
    max_gap: Int = Field(20, ge=1)
    min_tracked: Int = Field(50, ge=1)
    ref_ratio: Fraction = 0.9


@typed_config
class BundleConfig:
    window: Int = Field(8, ge=1)  # keyframes optimised together
    fixed: Int = Field(2, ge=0)  # oldest keyframes of the window held fixed (gauge and, for mono, the scale)
    iterations: Int = Field(10, ge=1)
    huber_px: Pos = 2.0
    max_error_px: Pos = 4.0  # observations above this after BA are dropped
    every: Int = Field(1, ge=1)  # run the local adjustment at every n-th keyframe (speed against accuracy)
    # metrics.json's per-keyframe scale consistency: map depths against the baseline to the keyframe this
    # many keyframes back (KITTI at about one keyframe per frame: 5 gives 1.5-5 deg parallax on 07)
    scale_check_keyframes: Int = Field(5, ge=1)
    scale_check_min_points: Int = Field(20, ge=1)  # fewer shared points: no estimate for that keyframe
    final_global: Bool = False  # one adjustment over all keyframes at the end (KITTI seq 2: scale drifts, off)


@typed_config
class TrackingConfig:
    pnp_reprojection_px: Pos = 2.0
    pnp_iterations: Int = Field(100, ge=1)
    min_pnp_inliers: Int = Field(30, ge=1)  # fewer: tracking is lost (re-initialised and reported)
    init_min_flow_px: Pos = 15.0  # median flow before a two-view initialisation is tried
    init_max_frames: Int = Field(10, ge=1)


@typed_config
class StereoVOConfig:
    max_row_diff_px: Pos = 1.5  # rectified pairs: a match must lie on the same row
    min_disparity_px: Pos = 1.0
    max_depth_m: Pos = 40.0


@typed_config
class CornerConfig:
    """Corner recovery (the corner-recovery paper): a frame is flagged when its feature count falls below
    ``collapse_ratio`` of the running median of the previous ``median_window`` frames."""

    median_window: Int = Field(15, ge=1)
    collapse_ratio: Fraction = 0.5
    min_history: Int = Field(3, ge=1)


@typed_config
class PlanarCornerConfig:
    """The corner rule in the planar mode (wheel odometry + 2D laser, vo.planar_corner)."""

    overlap_radius_m: Pos = 0.05  # a scan point within this of the previous scan is explained by the motion
    icp_max_distance_m: Pos = 0.5  # correspondence gate of the scan-to-scan ICP at a flagged scan
    # the odometry translation enters the ICP as a prior with this sigma per scan step: wheels slip in yaw at
    # a turn, but their translation holds and fills the corridor axis the walls leave open; so the ICP
    # contributes the yaw (ACES, 290 flagged scans: translation relation error 3.25 cm without the prior,
    # 3.24 cm at 1 cm, 3.00 cm at 1 mm; the rotation error 0.60 deg either way)
    prior_translation_sigma_m: Pos = 0.001
    # the overlap count is noisier than a feature count: it already drops to 70 % of its median in a turn
    # (ACES: 15 % of the scans flagged at 0.5, 30 % at 0.7; translation relation error 3.40 vs 3.00 cm)
    corner: CornerConfig = field(default_factory=lambda: CornerConfig(collapse_ratio=0.7))


@typed_config
class VOConfig:
    features: FeatureConfig = field(default_factory=FeatureConfig)
    two_view: TwoViewConfig = field(default_factory=TwoViewConfig)
    triangulation: TriangulationConfig = field(default_factory=TriangulationConfig)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    bundle: BundleConfig = field(default_factory=BundleConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    stereo: StereoVOConfig = field(default_factory=StereoVOConfig)
    corner: CornerConfig = field(default_factory=CornerConfig)

    def to_dict(self) -> dict:
        return asdict(self)
