"""Registration results: dataclasses with a stable JSON schema."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.io.jsonable import jsonable


def covariance_about(cov: np.ndarray, point_from: np.ndarray, point_to: np.ndarray) -> np.ndarray:
    """A left-perturbation covariance ([rotation, translation(, log-scale)]) of a perturbation about
    ``point_from`` re-expressed about ``point_to`` (both in the target frame).

    About a point a, x -> a + s R (x - a) + t_a; equal poses need t_b = t_a + (a - b) x w - sigma (a - b)."""
    dof = len(cov)
    a = np.asarray(point_from, float) - np.asarray(point_to, float)
    Ad = np.eye(dof)
    Ad[3:6, :3] = tf.hat(a)
    if dof == 7:
        Ad[3:6, 6] = -a
    return Ad @ cov @ Ad.T


@dataclass
class RegistrationResult:
    """Outcome of a fine registration.

    ``covariance`` is the covariance of a left perturbation ``T_true = Exp(d) @ T`` in the target
    frame about ``covariance_point`` (the source centroid mapped into the target frame; use
    :meth:`covariance_at` for another point, zeros for the origin), ordered as ``covariance_order`` (rotation in radians first, then translation, then log-scale
    when the scale was estimated): inverse Gauss-Newton Hessian times the residual variance.
    """

    T_target_source: np.ndarray
    method: str
    scale: float
    fitness: float
    inlier_rmse: float
    num_correspondences: int
    iterations: int
    converged: bool
    reason: str
    time_s: float
    covariance: np.ndarray
    covariance_order: list[str]
    degenerate_directions: list[list[float]] = field(default_factory=list)
    constraint_eigenvalues: list[float] = field(default_factory=list)
    voxel_size: float = 0.0
    max_correspondence_distance: float = 0.0
    covariance_point: np.ndarray | None = None  # the point the perturbation rotates about; None: the origin
    # not converged, but the cost stopped falling: the pose is the lowest-cost one the iteration reached
    stopped_improving: bool = False

    def covariance_at(self, point) -> np.ndarray:
        """The covariance re-expressed for a perturbation about ``point`` (target frame; zeros: the origin)."""
        here = np.zeros(3) if self.covariance_point is None else self.covariance_point
        return covariance_about(self.covariance, here, np.asarray(point, float))

    @property
    def standard_deviations(self) -> dict:
        """Per-axis standard deviations about ``covariance_point``: rotation in degrees, translation in
        target units (metres), log-scale when estimated."""
        sd = np.sqrt(np.maximum(np.diag(self.covariance), 0.0))
        out = {"rotation_deg": np.degrees(sd[:3]), "translation_m": sd[3:6]}
        if len(sd) > 6:
            out["log_scale"] = float(sd[6])
        return out

    @property
    def rotation(self) -> np.ndarray:
        return tf.sim3_decompose(self.T_target_source)[1]

    @property
    def translation(self) -> np.ndarray:
        return self.T_target_source[:3, 3].copy()

    @property
    def degenerate(self) -> bool:
        return bool(self.degenerate_directions)

    def to_dict(self) -> dict:
        return jsonable({
            "method": self.method,
            "T_target_source": self.T_target_source,
            "scale": self.scale,
            "rotation": self.rotation,
            "translation": self.translation,
            "fitness": self.fitness,
            "inlier_rmse": self.inlier_rmse,
            "num_correspondences": self.num_correspondences,
            "iterations": self.iterations,
            "converged": self.converged,
            "stopped_improving": self.stopped_improving,
            "reason": self.reason,
            "time_s": self.time_s,
            "covariance": self.covariance,
            "covariance_order": self.covariance_order,
            "degenerate": self.degenerate,
            "degenerate_directions": self.degenerate_directions,
            "constraint_eigenvalues": self.constraint_eigenvalues,
            "voxel_size": self.voxel_size,
            "max_correspondence_distance": self.max_correspondence_distance,
            "covariance_about": "origin" if self.covariance_point is None else "source_centroid",
            "covariance_point": self.covariance_point,
            "std": self.standard_deviations,
        })


@dataclass
class GlobalResult:
    """Outcome of a global (no initial guess) registration, with the evidence for trusting it."""

    T_target_source: np.ndarray
    scale: float
    consensus: int
    num_correspondences: int
    fitness: float
    coverage: float
    inlier_rmse: float
    trustworthy: bool
    reason: str
    time_s: float
    voxel_size_target: float
    ambiguity: float = 0.0  # best distinct rival's verified score / the winner's (1: indistinguishable)
    free_space_violation: float | None = None  # None: no viewpoint given, not tested
    scale_hypotheses: list[dict] = field(default_factory=list)
    low_overlap: bool = False  # trusted on the low-overlap evidence (overlap below min_overlap, trust.py)

    def to_dict(self) -> dict:
        return jsonable({
            "T_target_source": self.T_target_source,
            "scale": self.scale,
            "low_overlap": self.low_overlap,
            "consensus": self.consensus,
            "num_correspondences": self.num_correspondences,
            "fitness": self.fitness,
            "coverage": self.coverage,
            "inlier_rmse": self.inlier_rmse,
            "trustworthy": self.trustworthy,
            "reason": self.reason,
            "time_s": self.time_s,
            "voxel_size_target": self.voxel_size_target,
            "ambiguity": self.ambiguity,
            "free_space_violation": self.free_space_violation,
            "scale_hypotheses": self.scale_hypotheses,
        })
