"""Settings of the mapping input readers: RGB-D frames, LiDAR scan folders, stereo pairs."""

from __future__ import annotations

from typing import Optional

from pydantic import Field

from mapfuse.core.typed_config import Int, NonNeg, Num, Pos, typed_config


@typed_config
class RGBDConfig:
    fx: Optional[Pos] = None
    fy: Optional[Pos] = None
    cx: Optional[Num] = None
    cy: Optional[Num] = None
    depth_scale: Pos = 5000.0  # TUM: 5000 per metre; Kinect PGM in mm: 1000
    min_depth: NonNeg = 0.3  # m
    max_depth: Pos = 4.0  # m; Kinect depth is too noisy beyond
    stride: Int = Field(2, ge=1)  # every 2nd pixel: 77k points per VGA frame, enough for registration


@typed_config
class Scans3DConfig:
    # a step between two stamps longer than this x the median step: scans are missing, the sequence is refused
    max_stamp_gap_factor: Pos = 20.0
    # s: an odometry prior at another rate pairs each scan with its nearest pose; one farther away than this
    # does not describe the scan (a 10 Hz prior is within 0.05 s, a 200 Hz reference within 0.0025 s)
    prior_max_dt: Pos = 0.02


@typed_config
class Stereo3DConfig:
    """Stereo pairs as mapping input: the front end's settings (sensors.stereo.SGBMConfig) per pair."""

    min_depth: Optional[Pos] = None  # m; None: what the disparity range allows
    max_depth: Optional[Pos] = None  # m; None: max_depth_baselines x the baseline
    # depth error grows with depth^2 / baseline: beyond ~40 baselines (EuRoC 4.4 m, KITTI 21 m) a pixel of
    # disparity is more than ~5 % of the depth, too coarse for the odometry's voxels
    max_depth_baselines: Pos = 40.0
    scale: Pos = 1.0  # image scale before matching
    block_size: Int = Field(5, ge=1, le=51)
    uniqueness_ratio: Int = Field(10, ge=0, le=100)
    num_disparities: Int = Field(128, ge=16)
