"""Registration results: dataclasses with a stable JSON schema."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mapfuse import transforms as tf


def jsonable(v):
    """numpy arrays and scalars (also nested in dicts and lists) as plain JSON types."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, dict):
        return {k: jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    return v


@dataclass
class RegistrationResult:
    """Outcome of a fine registration.

    ``covariance`` is the covariance of a left perturbation ``T_true = Exp(d) @ T`` in the target
    frame, ordered as ``covariance_order`` (rotation in radians first, then translation, then log-scale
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
            "reason": self.reason,
            "time_s": self.time_s,
            "covariance": self.covariance,
            "covariance_order": self.covariance_order,
            "degenerate": self.degenerate,
            "degenerate_directions": self.degenerate_directions,
            "constraint_eigenvalues": self.constraint_eigenvalues,
            "voxel_size": self.voxel_size,
            "max_correspondence_distance": self.max_correspondence_distance,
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

    def to_dict(self) -> dict:
        return jsonable({
            "T_target_source": self.T_target_source,
            "scale": self.scale,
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
