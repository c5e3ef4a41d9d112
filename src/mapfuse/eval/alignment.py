"""Aligning an estimate to a reference: none, SE(3), Sim(3) (Umeyama) or position + yaw (4-DoF)."""

from __future__ import annotations

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.alignment import umeyama
from mapfuse.core.choices import ALIGNMENTS
from mapfuse.core.errors import InputError


def posyaw_alignment(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Translation + rotation about z minimising |target - T source|^2 (for VIO, gravity known)."""
    ms, mt = source.mean(axis=0), target.mean(axis=0)
    a, b = source - ms, target - mt
    # maximise sum b . Rz(yaw) a over yaw: closed form atan2 on the xy cross/dot sums
    num = np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
    den = np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1])
    yaw = np.arctan2(num, den)
    R = tf.euler_zyx_to_matrix(0.0, 0.0, yaw)
    return tf.make_transform(R, mt - R @ ms)


def alignment_transform(reference_xyz: np.ndarray, estimate_xyz: np.ndarray, mode: str,
                        first_n: int | None = None) -> np.ndarray:
    """T_reference_estimate for the chosen alignment, fitted on all pairs or the first ``first_n``."""
    if mode not in ALIGNMENTS:
        raise InputError(f"unknown alignment {mode!r}; use one of {', '.join(ALIGNMENTS)}")
    if mode == "none":
        return np.eye(4)
    ref, est = np.asarray(reference_xyz, float), np.asarray(estimate_xyz, float)
    if first_n is not None and first_n > 0:
        ref, est = ref[:first_n], est[:first_n]
    if len(ref) < (2 if mode == "posyaw" else 3):
        raise InputError(f"{mode} alignment needs at least 3 matched poses, got {len(ref)}")
    if mode == "posyaw":
        return posyaw_alignment(est, ref)
    return umeyama(est, ref, with_scale=(mode == "sim3"))
