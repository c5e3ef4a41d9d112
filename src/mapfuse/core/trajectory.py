"""Trajectory: timestamps plus SE(3) poses T_world_body (body-to-world, as TUM/KITTI/EuRoC store them)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.errors import InputError


@dataclass
class Trajectory:
    timestamps: np.ndarray  # (N,) seconds
    poses: np.ndarray  # (N, 4, 4) T_world_body

    def __post_init__(self) -> None:
        ts = np.asarray(self.timestamps, dtype=np.float64)
        poses = np.asarray(self.poses, dtype=np.float64)
        if ts.ndim != 1:
            raise InputError(f"timestamps must be 1-D, got shape {ts.shape}")
        if poses.shape != (len(ts), 4, 4):
            raise InputError(f"poses must be N x 4 x 4 for {len(ts)} timestamps, got {poses.shape}")
        if not (np.all(np.isfinite(ts)) and np.all(np.isfinite(poses))):
            raise InputError("trajectory contains NaN or inf values")
        self.timestamps = ts
        self.poses = poses

    def __len__(self) -> int:
        return len(self.timestamps)

    @classmethod
    def from_positions_quats(cls, timestamps, positions, quats, order: str) -> Trajectory:
        positions = np.asarray(positions, dtype=float)
        R = tf.quat_to_matrix(quats, order)
        poses = np.tile(np.eye(4), (len(positions), 1, 1))
        poses[:, :3, :3] = R
        poses[:, :3, 3] = positions
        return cls(np.asarray(timestamps, dtype=float), poses)

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]

    @property
    def rotations(self) -> np.ndarray:
        return self.poses[:, :3, :3]

    def quaternions(self, order: str) -> np.ndarray:
        return tf.matrix_to_quat(self.rotations, order)

    def check_monotonic(self, strict: bool = False) -> None:
        """Raise when stamps go backwards (or repeat, when ``strict``)."""
        d = np.diff(self.timestamps)
        bad_mask = d <= 0 if strict else d < 0
        if len(self) > 1 and np.any(bad_mask):
            bad = int(np.argmax(bad_mask)) + 1
            word = "strictly increasing" if strict else "non-decreasing"
            raise InputError(f"timestamps are not {word} (pose {bad}: {self.timestamps[bad]!r} after "
                             f"{self.timestamps[bad - 1]!r})")

    def without_duplicate_stamps(self) -> Trajectory:
        """Keep the first pose of each repeated timestamp (motion-capture files round stamps)."""
        if len(self) < 2:
            return self
        keep = np.concatenate([[True], np.diff(self.timestamps) > 0])
        return self if keep.all() else self.select(keep)

    def transformed(self, T_new_old: np.ndarray) -> Trajectory:
        """Re-express in another world frame via a similarity; poses stay SE(3).

        With T = [sR t]: position -> s R p + t, orientation -> R R_i (scale moves positions only).
        """
        s, R, t = tf.sim3_decompose(T_new_old)
        poses = self.poses.copy()
        poses[:, :3, :3] = R @ self.poses[:, :3, :3]
        poses[:, :3, 3] = s * self.positions @ R.T + t
        return Trajectory(self.timestamps.copy(), poses)

    def select(self, index) -> Trajectory:
        return Trajectory(self.timestamps[index], self.poses[index])

    def path_length(self) -> float:
        if len(self) < 2:
            return 0.0
        return float(np.linalg.norm(np.diff(self.positions, axis=0), axis=1).sum())
