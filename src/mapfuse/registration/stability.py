"""Evidence for a low-overlap answer beyond its residuals: does the refined pose come back when the
refinement starts elsewhere, and do the matches that vouch for it span the overlap?

Why: a true alignment is the bottom of a basin, so refinements started a few degrees and voxels away
return to it; a wrong pose that lays one surface on another (a wall on a wall, a floor on a floor) sits in
a trough and the refinements end wherever they slid. A clique of true matches spreads over the shared
area; the chance agreements that make a wrong clique tend to crowd on one repetitive patch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapfuse import transforms as tf
from mapfuse.errors import MapfuseError
from mapfuse.registration.verify import refine_narrowing, refine_wide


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


def pose_stability(T: np.ndarray, src_d: np.ndarray, tgt_prep, eps: float, voxel: float, centre: np.ndarray,
                   angle_deg: float, shift_voxels: float, windows: tuple | None = None) -> Stability:
    """Refine ``T`` (centred frames, rigid) from itself and from six perturbed starts with the refinement
    that made it (``windows``: verify.refine_narrowing's, None: refine_wide); the worst distance of the
    perturbed ends from the first end. A start that cannot be refined counts as not coming back."""

    def refine(start):
        if windows is None:
            return refine_wide(src_d, tgt_prep, start, eps, False).T_target_source
        return refine_narrowing(src_d, tgt_prep, start, eps, windows).T_target_source

    try:
        home = refine(T)
    except MapfuseError:
        return Stability(float("inf"), float("inf"))
    worst_r = worst_t = 0.0
    for start in perturbed_starts(home, centre, angle_deg, shift_voxels * voxel):
        try:
            end = refine(start)
        except MapfuseError:
            return Stability(float("inf"), float("inf"))
        e = tf.transform_errors(end, home)
        worst_r = max(worst_r, e["rotation_error_deg"])
        worst_t = max(worst_t, e["translation_error"] / voxel)
    return Stability(float(worst_r), float(worst_t))


def inlier_spread(points: np.ndarray, voxel: float) -> float:
    """The spread of the matched points that vouch for a pose along their thinnest horizontal-or-not
    direction: the square root of the second eigenvalue of their covariance, in voxels (a line of matches
    pins nothing across it; the smallest eigenvalue is ~0 for matches on one floor or wall)."""
    if len(points) < 3:
        return 0.0
    c = points - points.mean(axis=0)
    ev = np.linalg.eigvalsh(c.T @ c / len(c))
    return float(np.sqrt(max(ev[1], 0.0)) / voxel)
