"""2D laser logs from ROS 1 / ROS 2 bags: a sensor_msgs/LaserScan topic, with the wheel odometry of a
nav_msgs/Odometry (or PoseStamped) topic interpolated at each scan's stamp when the bag has one."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from mapfuse.core.errors import FileFormatError
from mapfuse.io.bags import POSE_TYPES, SCAN_TYPES, bag_message_types, is_bag, read_bag_scans, read_bag_trajectory
from mapfuse.mapping.sources.carmen import LaserLog

log = logging.getLogger(__name__)
MAX_ODOMETRY_GAP_S = 0.5  # a scan farther than this from the odometry's time span gets no wheel pose: refused


def is_laser_bag(path: str | Path) -> bool:
    """A bag (ROS 1 file or ROS 2 folder) with a LaserScan topic."""
    path = Path(path)
    if not is_bag(path):
        return False
    try:
        return bool(bag_message_types(path) & set(SCAN_TYPES))
    except FileFormatError:
        return True  # a damaged bag is reported by the reader, with its reason


def read_laser_bag(path: str | Path, scan_topic: str | None = None, odometry_topic: str | None = None) -> LaserLog:
    path = Path(path)
    scans = read_bag_scans(path, scan_topic)
    backsteps = int(np.sum(np.diff(scans.stamps) < 0))
    odometry = None
    if bag_message_types(path) & set(POSE_TYPES):
        traj = read_bag_trajectory(path, odometry_topic)
        t = traj.timestamps
        s = scans.stamps
        outside = (s < t[0] - MAX_ODOMETRY_GAP_S) | (s > t[-1] + MAX_ODOMETRY_GAP_S)
        if outside.any():
            i = int(np.flatnonzero(outside)[0])
            raise FileFormatError(f"{path}: scan {i} at {s[i]:.3f} s lies outside the odometry's {t[0]:.3f}-{t[-1]:.3f} s")
        yaw = np.unwrap(np.arctan2(traj.poses[:, 1, 0], traj.poses[:, 0, 0]))
        odometry = np.column_stack([np.interp(s, t, traj.positions[:, 0]), np.interp(s, t, traj.positions[:, 1]),
                                    np.interp(s, t, yaw)])
        odometry[:, 2] = (odometry[:, 2] + np.pi) % (2 * np.pi) - np.pi
    else:
        log.info("%s: no odometry topic; the scans are matched without a wheel prior", path)
    return LaserLog(f"{path}:{scans.topic}", scans.stamps, scans.ranges, odometry, stamp_backsteps=backsteps,
                    kind="LaserScan", angle_start=scans.angle_min, angle_step=scans.angle_increment)
