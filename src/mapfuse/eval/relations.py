"""The relation metric of Kuemmerle et al. 2009 ("On measuring the accuracy of SLAM algorithms").

Each relation (t1, t2, x, y, z, roll, pitch, yaw) is the pose at t2 in the frame of the pose at t1.
The error of a relation is delta_est (-) delta_ref; reported are mean, std and max of its absolute
translational (m) and rotational (deg) parts and of their squares, as published for the Freiburg logs.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.errors import FileFormatError, InputError
from mapfuse.core.trajectory import Trajectory
from mapfuse.mapping.posegraph import rpy_matrix


@dataclass
class RelationsResult:
    relations: int
    matched: int
    translation: dict  # mean_m, std_m, max_m
    rotation: dict  # mean_deg, std_deg, max_deg
    translation_squared: dict  # mean_m2, std_m2, max_m2
    rotation_squared: dict  # mean_deg2, std_deg2, max_deg2
    max_dt: float

    def to_dict(self) -> dict:
        return asdict(self)


def read_relations(path: str | Path) -> np.ndarray:
    """(K, 8) rows t1 t2 x y z roll pitch yaw; a malformed line is an error naming it."""
    from mapfuse.io.paths import require_file

    path = require_file(path, "relations file")
    rows = []
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        try:
            vals = [float(v) for v in parts]
        except ValueError:
            raise FileFormatError(f"{path}:{lineno}: not numbers: {s[:60]!r}") from None
        if len(vals) != 8 or not np.all(np.isfinite(vals)):
            raise FileFormatError(f"{path}:{lineno}: expected 8 finite values (t1 t2 x y z roll pitch yaw), "
                                  f"got {len(vals)}")
        rows.append(vals)
    if not rows:
        raise FileFormatError(f"{path}: no relations")
    return np.asarray(rows)


def _stats(v: np.ndarray, unit: str) -> dict:
    return {f"mean_{unit}": float(np.mean(v)), f"std_{unit}": float(np.std(v)), f"max_{unit}": float(np.max(v))}


def _relation_matrix(r: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rpy_matrix(r[5], r[6], r[7])
    T[:3, 3] = r[2:5]
    return T


def relation_errors(estimate: Trajectory, relations: np.ndarray, max_dt: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Per relation the translational (m) and rotational (deg) error; stamps matched within ``max_dt``."""
    ts = estimate.timestamps
    order = np.argsort(ts, kind="stable")
    sts = ts[order]

    def lookup(t):
        k = np.clip(np.searchsorted(sts, t), 1, len(sts) - 1)
        k = np.where(np.abs(sts[k - 1] - t) < np.abs(sts[k] - t), k - 1, k)
        return order[k], np.abs(sts[k] - t) <= max_dt

    i1, ok1 = lookup(relations[:, 0])
    i2, ok2 = lookup(relations[:, 1])
    ok = ok1 & ok2
    if not ok.any():
        raise InputError("no relation matches the estimate's stamps (use the scans' ipc_timestamp)")
    P = estimate.poses
    trans, rot = [], []
    for a, b, r in zip(i1[ok], i2[ok], relations[ok]):
        d_est = tf.invert(P[a]) @ P[b]
        err = tf.invert(_relation_matrix(r)) @ d_est
        trans.append(np.linalg.norm(err[:3, 3]))
        rot.append(tf.rotation_error_deg(err[:3, :3], np.eye(3)))
    return np.asarray(trans), np.asarray(rot)


def relation_metric(estimate: Trajectory, relations: np.ndarray, max_dt: float = 1e-3) -> RelationsResult:
    t, r = relation_errors(estimate, relations, max_dt)
    return RelationsResult(len(relations), len(t), _stats(t, "m"), _stats(r, "deg"), _stats(t ** 2, "m2"),
                           _stats(r ** 2, "deg2"), max_dt)
