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

from mapfuse.core.se2 import wrap
from mapfuse.mapping.sources.sequences import LaserLog


def odometry_at_scan_stamps(log: LaserLog, max_gap_s: float, window: int = 3, return_mask: bool = False):
    """(N, 3) odometry poses at the scan stamps and how many scans were interpolated.

    For each scan the ODOM pairs (a, a + 1) within ``window`` messages of it in log order are tried; the
    first whose stamps bracket the scan's stamp and lie at most ``max_gap_s`` apart is interpolated
    (yaw along the shorter arc). With ``return_mask`` the count is the (N,) mask of interpolated scans.
    """
    msgs, before = log.odom_messages, log.odom_before
    if log.odometry is None:
        return None, (np.zeros(len(log), dtype=bool) if return_mask else 0)
    out = log.odometry.copy()
    if msgs is None or before is None or len(msgs) < 2:
        return out, (np.zeros(len(out), dtype=bool) if return_mask else 0)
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
    return out, (done if return_mask else int(done.sum()))


def with_scan_time_odometry(log: LaserLog, max_gap_s: float, return_mask: bool = False):
    """The log with its odometry interpolated at the scan stamps (see odometry_at_scan_stamps)."""
    odo, done = odometry_at_scan_stamps(log, max_gap_s, return_mask=True)
    out = dataclasses.replace(log, odometry=odo) if done.any() else log
    return out, (done if return_mask else int(done.sum()))


def _yaw_increments(poses: np.ndarray) -> np.ndarray:
    return wrap(np.diff(poses[:, 2]))


def estimate_time_offset(log: LaserLog, scan_poses: np.ndarray, max_offset_s: float, step_s: float,
                         max_gap_s: float) -> tuple[float, float, float]:
    """The shift of the scan stamps (s) at which the odometry's yaw increments agree best with the scan
    matcher's: (offset, rms yaw disagreement there, at zero) in radians.

    A laser's stamp is when its message arrived, not when it swept; the odometry's latency differs. The
    agreement of the two yaw-rate signals over the whole log is a convex curve with a clear minimum (ACES:
    -0.075 s, 0.36 deg rms against 0.59 at zero), refined by a parabola through the best grid step.
    """
    if log.odom_messages is None or len(scan_poses) < 3:
        return 0.0, float("nan"), float("nan")
    ys = _yaw_increments(scan_poses)
    offsets = np.arange(-max_offset_s, max_offset_s + 1e-9, step_s)
    cost = np.empty(len(offsets))
    for k, off in enumerate(offsets):
        odo, _ = odometry_at_scan_stamps(dataclasses.replace(log, stamps=log.stamps + off), max_gap_s)
        cost[k] = np.sqrt(np.mean(wrap(ys - _yaw_increments(odo)) ** 2))
    zero = float(cost[np.argmin(np.abs(offsets))])
    b = int(np.argmin(cost))
    best = float(offsets[b])
    if 0 < b < len(offsets) - 1:
        c0, c1, c2 = cost[b - 1], cost[b], cost[b + 1]
        den = c0 - 2 * c1 + c2
        if den > 0:
            best += float(np.clip(0.5 * (c0 - c2) / den, -0.5, 0.5)) * step_s
    return best, float(cost[b]), zero


def with_time_offset(log: LaserLog, offset_s: float, max_gap_s: float) -> LaserLog:
    """The log with its odometry interpolated at the scan stamps shifted by ``offset_s`` (stamps unchanged)."""
    odo, n = odometry_at_scan_stamps(dataclasses.replace(log, stamps=log.stamps + offset_s), max_gap_s)
    return dataclasses.replace(log, odometry=odo) if n else log
