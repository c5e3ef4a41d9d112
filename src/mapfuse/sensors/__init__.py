"""Sensor front-ends: stereo (calibration, rectification, SGBM, reprojection), depth images, LiDAR
colourisation from cameras, and rigid multi-camera rigs."""

from mapfuse.core.lazy import lazy_namespace

__getattr__, __dir__, __all__ = lazy_namespace(__name__, {
    "mapfuse.sensors.calibration": ("PinholeCamera", "StereoCalibration", "calibrate_stereo_chessboard",
        "read_calibration", "write_calibration"),
    "mapfuse.sensors.colorize": ("ColorCamera", "colorize", "colorize_cameras", "sharpness"),
    "mapfuse.sensors.depth": ("depth_to_cloud",),
    "mapfuse.sensors.rig": ("merge_rig_clouds", "propagate_trajectory"),
    "mapfuse.sensors.stereo": ("SGBMConfig", "disparity_to_cloud", "rectify_pair", "sgbm_disparity",
        "stereo_to_cloud"),
})
