"""Typed configuration of the visual-odometry front end: every threshold lives here, not in the code."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, is_dataclass

from mapfuse.errors import InputError


@dataclass
class FeatureConfig:
    """Bucketed corner detection (uniform spread over the image, the aerial/ground paper's sampling)
    and pyramidal KLT tracking with a forward-backward check."""

    grid_cols: int = 12
    grid_rows: int = 4
    max_features: int = 1500  # target number of live tracks per frame
    quality_level: float = 0.005  # Shi-Tomasi, relative to the strongest corner of the cell
    min_distance_px: int = 9
    klt_window: int = 11  # small: the motion prediction has already removed most of the flow
    klt_levels: int = 3
    guess_points: int = 150  # wide-window KLT on a subset when no motion is known yet (a homography guess)
    guess_window: int = 31
    guess_levels: int = 4
    fb_max_px: float = 1.0  # forward-backward round-trip error that rejects a track
    fb_map_tracks_skip: bool = True  # tracks of map points skip the check (PnP's reprojection test vets them)
    orb_features: int = 3000  # ORB for image pairs (relpose): descriptors, ratio + mutual checks
    ratio: float = 0.8
    refine_matches: bool = True  # KLT sub-pixel refinement of the ORB matches (relpose)
    refine_window: int = 11
    refine_levels: int = 1  # the descriptor match is already within a few px
    refine_fb_px: float = 0.3  # forward-backward error that rejects a refined match
    refine_max_shift_px: float = 3.0  # farther from the ORB match than this: KLT slid to other structure


@dataclass
class TwoViewConfig:
    """Two-view geometry: RANSAC thresholds and the essential-vs-homography choice (ORB-SLAM's R_H)."""

    ransac_px: float = 1.0
    confidence: float = 0.999
    homography_ratio: float = 0.45  # R_H = S_H / (S_H + S_E) above this picks the homography
    min_inliers: int = 50
    refine: bool = True  # two-view bundle adjustment of the model's (R, t) on its inliers


@dataclass
class TriangulationConfig:
    min_parallax_deg: float = 1.0
    max_reprojection_px: float = 2.0
    max_depth_baselines: float = 300.0  # points farther than this many baselines carry no translation


@dataclass
class KeyframeConfig:
    """Insertion rules after the UAV thesis (section 3.1, ORB-SLAM2's policy): a keyframe once the frame
    tracks fewer than ``ref_ratio`` of its reference keyframe's points, or ``max_gap`` frames have
    passed, provided it still tracks ``min_tracked`` points and ``min_gap`` frames have passed."""

    min_gap: int = 1
    max_gap: int = 20
    min_tracked: int = 50
    ref_ratio: float = 0.9


@dataclass
class BundleConfig:
    window: int = 8  # keyframes optimised together
    fixed: int = 2  # oldest keyframes of the window held fixed (gauge and, for mono, the scale)
    iterations: int = 10
    huber_px: float = 2.0
    max_error_px: float = 4.0  # observations above this after BA are dropped
    every: int = 1  # run the local adjustment at every n-th keyframe (speed against accuracy)
    final_global: bool = False  # one adjustment over all keyframes at the end (KITTI seq 2: scale drifts, off)


@dataclass
class TrackingConfig:
    pnp_reprojection_px: float = 2.0
    pnp_iterations: int = 100
    min_pnp_inliers: int = 30  # fewer: tracking is lost (re-initialised and reported)
    init_min_flow_px: float = 15.0  # median flow before a two-view initialisation is tried
    init_max_frames: int = 10


@dataclass
class StereoVOConfig:
    max_row_diff_px: float = 1.5  # rectified pairs: a match must lie on the same row
    min_disparity_px: float = 1.0
    max_depth_m: float = 40.0


@dataclass
class CornerConfig:
    """Corner recovery (the corner-recovery paper): a frame is flagged when its feature count falls below
    ``collapse_ratio`` of the running median of the previous ``median_window`` frames."""

    median_window: int = 15
    collapse_ratio: float = 0.5
    min_history: int = 3


@dataclass
class PlanarCornerConfig:
    """The corner rule in the planar mode (wheel odometry + 2D laser, vo.planar_corner)."""

    overlap_radius_m: float = 0.05  # a scan point within this of the previous scan is explained by the motion
    icp_max_distance_m: float = 0.5  # correspondence gate of the scan-to-scan ICP at a flagged scan
    # the odometry translation enters the ICP as a prior with this sigma per scan step: wheels slip in yaw at
    # a turn, but their translation holds (scan-to-scan ICP translation on ACES is worse: 4.8 vs 3.4 cm
    # relation error) and fills the corridor axis the walls leave open; so the ICP contributes the yaw
    prior_translation_sigma_m: float = 0.001
    # the overlap count is noisier than a feature count: it already drops to 70 % of its median in a turn
    # (ACES: the share of flagged scans at 0.5 / 0.7 / 0.8 is 15 / 30 / 43 %, relation error falls with it)
    corner: CornerConfig = field(default_factory=lambda: CornerConfig(collapse_ratio=0.7))


@dataclass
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


def config_from_dict(cls, data: dict):
    """Build a (nested) config dataclass from a mapping; an unknown key is named, not ignored."""
    if not isinstance(data, dict):
        raise InputError(f"{cls.__name__}: expected a mapping, got {type(data).__name__}")
    known = {f.name: f for f in fields(cls)}
    kwargs = {}
    for key, value in data.items():
        if key not in known:
            raise InputError(f"unknown {cls.__name__} key {key!r}; known: {', '.join(sorted(known))}")
        default = known[key].default_factory() if callable(known[key].default_factory) else None
        kwargs[key] = config_from_dict(type(default), value) if is_dataclass(default) else value
    return cls(**kwargs)
