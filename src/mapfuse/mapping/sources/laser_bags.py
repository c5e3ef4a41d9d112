"""2D laser logs from ROS 1 / ROS 2 bags: a sensor_msgs/LaserScan topic, with the wheel odometry of a
nav_msgs/Odometry (or PoseStamped) topic interpolated at each scan's stamp when the bag has one."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from mapfuse.core.errors import FileFormatError
from mapfuse.io.bags import read_bag_laser
from mapfuse.mapping.sources.carmen import LaserLog

log = logging.getLogger(__name__)
MAX_ODOMETRY_GAP_S = 0.5  # a scan farther than this from the odometry's time span gets no wheel pose: refused


def read_laser_bag(path: str | Path, scan_topic: str | None = None, odometry_topic: str | None = None) -> LaserLog:
    """The bag's LaserScan topic as a LaserLog (a bag without one is refused, naming the topics it has)."""
    path = Path(path)
    scans, traj = read_bag_laser(path, scan_topic, odometry_topic)
    odometry = None
    if traj is not None:
        t, s = traj.timestamps, scans.stamps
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
    backsteps = int(np.sum(np.diff(scans.stamps) < 0))
    return LaserLog(f"{path}:{scans.topic}", scans.stamps, scans.ranges, odometry, stamp_backsteps=backsteps,
                    kind="LaserScan", angle_start=scans.angle_min, angle_step=scans.angle_increment)
