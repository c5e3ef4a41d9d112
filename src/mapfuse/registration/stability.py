"""Evidence for a low-overlap answer beyond its residuals: does the refined pose come back when the
refinement starts elsewhere?

Why: a true alignment is the bottom of a basin, so refinements started a few degrees and voxels away
return to it; a wrong pose that lays one surface on another (a wall on a wall, a floor on a floor) sits in
a trough and the refinements end wherever they slid.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.errors import MapfuseError


@dataclass
class Stability:
    """How far refinements from perturbed starts end from the answer (the worst of them)."""

    rotation_deg: float
    translation_voxels: float


def _about(point: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """A rigid motion rotating by R about ``point`` then shifting by t."""
    return tf.translation_matrix(point + t) @ tf.make_transform(R=R) @ tf.translation_matrix(-point)


def perturbed_starts(T: np.ndarray, centre: np.ndarray, angle_deg: float, shift: float) -> list[np.ndarray]:
    """T moved six ways: turned by +-``angle_deg`` about three axes through ``centre`` (target frame),
    each turn combined with a ``shift`` along another axis, so every start is off in rotation and
    translation."""
    out = []
    a = np.radians(angle_deg)
    for axis in range(3):
        for sign in (1.0, -1.0):
            w = np.zeros(3)
            w[axis] = sign * a
            t = np.zeros(3)
            t[(axis + 1) % 3] = sign * shift
            out.append(_about(centre, tf.so3_exp(w), t) @ T)
    return out


def pose_stability(home: np.ndarray, refine: Callable[[np.ndarray], np.ndarray], centre: np.ndarray,
                   angle_deg: float, shift: float, voxel: float) -> Stability:
    """Refine from six starts around ``home`` (an answer ``refine`` already converged to; ``shift`` in the
    points' unit, ``centre`` the overlap's centroid); the worst distance of their ends from ``home``, the
    translation in ``voxel`` units. A start that cannot be refined counts as not coming back."""
    worst_r = worst_t = 0.0
    for start in perturbed_starts(home, centre, angle_deg, shift):
        try:
            end = refine(start)
        except MapfuseError:
            return Stability(float("inf"), float("inf"))
        e = tf.transform_errors(end, home)
        worst_r = max(worst_r, e["rotation_error_deg"])
        worst_t = max(worst_t, e["translation_error"] / voxel)
    return Stability(float(worst_r), float(worst_t))
