"""Associating two trajectories: nearest timestamp (as evo does), interpolation, or index (KITTI)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from mapfuse.core.choices import ASSOCIATIONS
from mapfuse.core.errors import AssociationError
from mapfuse.core.trajectory import Trajectory


@dataclass
class Association:
    """Matched pose pairs: ``reference`` and ``estimate`` have equal length, pair i belongs together."""

    reference: Trajectory
    estimate: Trajectory
    mode: str
    matched: int
    time_overlap_s: float


def _overlap(a: np.ndarray, b: np.ndarray) -> float:
    return float(max(0.0, min(a[-1], b[-1]) - max(a[0], b[0])))


def nearest_time_indices(stamps_short: np.ndarray, stamps_long: np.ndarray, max_dt: float) -> tuple[np.ndarray, np.ndarray]:
    """For each stamp of the shorter list, the nearest stamp of the longer one within ``max_dt``."""
    pos = np.clip(np.searchsorted(stamps_long, stamps_short), 1, len(stamps_long) - 1) if len(stamps_long) > 1 \
        else np.zeros(len(stamps_short), dtype=np.int64)
    if len(stamps_long) > 1:
        left, right = stamps_long[pos - 1], stamps_long[pos]
        pos = np.where(np.abs(stamps_short - left) <= np.abs(right - stamps_short), pos - 1, pos)
    ok = np.abs(stamps_long[pos] - stamps_short) <= max_dt
    return np.nonzero(ok)[0], pos[ok]


def interpolate_poses(traj: Trajectory, stamps: np.ndarray, max_gap: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Poses of ``traj`` at ``stamps`` (linear position, slerp rotation) and the mask of stamps it covers."""
    traj = traj.without_duplicate_stamps()
    ts = traj.timestamps
    inside = (stamps >= ts[0]) & (stamps <= ts[-1])
    if max_gap is not None and len(ts) > 1:
        # a stamp is covered when its bracketing samples are close together, or it sits on a sample
        k = np.clip(np.searchsorted(ts, stamps), 1, len(ts) - 1)
        near = np.minimum(np.abs(stamps - ts[k - 1]), np.abs(ts[k] - stamps))
        inside &= ((ts[k] - ts[k - 1]) <= max_gap) | (near <= 1e-9 * max(1.0, abs(ts[-1])))
    q = stamps[inside]
    poses = np.tile(np.eye(4), (len(q), 1, 1))
    if len(q):
        if len(ts) == 1:
            poses[:] = traj.poses[0]
        else:
            slerp = Slerp(ts, Rotation.from_matrix(traj.rotations))
            poses[:, :3, :3] = slerp(q).as_matrix()
            for axis in range(3):
                poses[:, axis, 3] = np.interp(q, ts, traj.positions[:, axis])
    return poses, inside


def associate(reference: Trajectory, estimate: Trajectory, mode: str = "time", max_dt: float = 0.01,
              offset: float = 0.0, min_matches: int = 3) -> Association:
    """Pair poses. ``time``: nearest stamps within max_dt (evo's rule, shorter trajectory drives);
    ``interpolate``: reference interpolated at each estimate stamp (across reference gaps up to
    max(10 x max_dt, 1.5 x its median spacing));
    ``index``: pose i with pose i."""
    if mode not in ASSOCIATIONS:
        raise AssociationError(f"unknown association {mode!r}; use one of {', '.join(ASSOCIATIONS)}")
    if len(reference) == 0 or len(estimate) == 0:
        raise AssociationError("cannot associate an empty trajectory")
    est_ts = estimate.timestamps + offset
    if mode == "index":
        n = min(len(reference), len(estimate))
        if len(reference) != len(estimate):
            raise AssociationError(f"index association needs equal lengths: {len(reference)} vs {len(estimate)} poses")
        ref, est = reference.select(slice(0, n)), estimate.select(slice(0, n))
        overlap = 0.0
    else:
        reference.check_monotonic()
        estimate.check_monotonic()
        overlap = _overlap(reference.timestamps, est_ts)
        if overlap <= 0 and not (len(reference) == 1 or len(estimate) == 1):
            raise AssociationError(
                f"no time overlap: reference {reference.timestamps[0]:.3f}..{reference.timestamps[-1]:.3f} s, "
                f"estimate {est_ts[0]:.3f}..{est_ts[-1]:.3f} s")
        if mode == "time":
            if len(estimate) > len(reference):
                i_ref, i_est = nearest_time_indices(reference.timestamps, est_ts, max_dt)
            else:
                i_est, i_ref = nearest_time_indices(est_ts, reference.timestamps, max_dt)
            ref, est = reference.select(i_ref), estimate.select(i_est)
        else:
            spacing = float(np.median(np.diff(reference.timestamps))) if len(reference) > 1 else 0.0
            poses, inside = interpolate_poses(reference, est_ts, max_gap=max(max_dt * 10, 1.5 * spacing))
            ref = Trajectory(est_ts[inside], poses)
            est = estimate.select(np.nonzero(inside)[0])
    if len(ref) < min_matches:
        raise AssociationError(f"only {len(ref)} poses matched (need {min_matches}); check timestamps and max_dt")
    return Association(ref, est, mode, len(ref), overlap)
