"""The wheel odometry at each scan's own stamp, interpolated from a CARMEN log's ODOM messages.

A FLASER line carries the last odometry message the logger received, which is up to one message period
(0.1-0.3 s on the Freiburg logs) older than the scan: on ACES its increments match the scan matcher's
best one scan late. Interpolating the ODOM stream at the scan's stamp removes that lag. Only the ODOM
messages next to the scan in log order are used, so a host clock that steps back (Intel) never pairs a
scan with a message from elsewhere in the log; a scan without a bracketing pair keeps the FLASER odometry.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mapfuse.mapping.planar_icp import wrap
from mapfuse.mapping.sequences import LaserLog


def odometry_at_scan_stamps(log: LaserLog, max_gap_s: float, window: int = 3) -> tuple[np.ndarray, int]:
    """(N, 3) odometry poses at the scan stamps and how many scans were interpolated.

    For each scan the ODOM pairs (a, a + 1) within ``window`` messages of it in log order are tried; the
    first whose stamps bracket the scan's stamp and lie at most ``max_gap_s`` apart is interpolated
    (yaw along the shorter arc).
    """
    out = log.odometry.copy()
    msgs, before = log.odom_messages, log.odom_before
    if msgs is None or before is None or len(msgs) < 2:
        return out, 0
    t = log.stamps
    done = np.zeros(len(t), dtype=bool)
    for off in range(-window, window):
        a = before + off
        ok = ~done & (a >= 0) & (a + 1 < len(msgs))
        a = np.where(ok, a, 0)
        ta, tb = msgs[a, 0], msgs[a + 1, 0]
        ok &= (ta <= t) & (t <= tb) & (tb - ta <= max_gap_s) & (tb > ta)
        if not ok.any():
            continue
        f = ((t - ta) / np.where(tb > ta, tb - ta, 1.0))[ok]
        pa, pb = msgs[a[ok], 1:], msgs[a[ok] + 1, 1:]
        out[ok, :2] = pa[:, :2] + f[:, None] * (pb[:, :2] - pa[:, :2])
        out[ok, 2] = wrap(pa[:, 2] + f * wrap(pb[:, 2] - pa[:, 2]))
        done |= ok
    return out, int(done.sum())


def with_scan_time_odometry(log: LaserLog, max_gap_s: float) -> tuple[LaserLog, int]:
    """The log with its odometry interpolated at the scan stamps (see odometry_at_scan_stamps)."""
    odo, n = odometry_at_scan_stamps(log, max_gap_s)
    return (dataclasses.replace(log, odometry=odo) if n else log), n
