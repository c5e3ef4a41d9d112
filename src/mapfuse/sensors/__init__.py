"""Sensor front-ends: stereo (calibration, rectification, SGBM, reprojection), depth images, LiDAR
colourisation from cameras, and rigid multi-camera rigs."""

from mapfuse.sensors.calibration import (
    PinholeCamera,
    StereoCalibration,
    calibrate_stereo_chessboard,
    read_calibration,
    write_calibration,
)
from mapfuse.sensors.colorize import colorize
from mapfuse.sensors.depth import depth_to_cloud
from mapfuse.sensors.rig import merge_rig_clouds, propagate_trajectory
from mapfuse.sensors.stereo import SGBMConfig, disparity_to_cloud, rectify_pair, sgbm_disparity, stereo_to_cloud

__all__ = [
    "PinholeCamera",
    "StereoCalibration",
    "calibrate_stereo_chessboard",
    "read_calibration",
    "write_calibration",
    "colorize",
    "depth_to_cloud",
    "merge_rig_clouds",
    "propagate_trajectory",
    "SGBMConfig",
    "disparity_to_cloud",
    "rectify_pair",
    "sgbm_disparity",
    "stereo_to_cloud",
]
