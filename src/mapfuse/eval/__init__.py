"""Trajectory and map evaluation (pure maths; file formats live in mapfuse.io, plots in mapfuse.eval.plots)."""

from mapfuse.eval.alignment import ALIGNMENTS, alignment_transform
from mapfuse.eval.association import ASSOCIATIONS, associate, interpolate_poses
from mapfuse.eval.metrics import (
    ATEResult,
    ate,
    error_stats,
    registration_errors,
    repeated_runs,
    rpe,
    spline_distance,
)

__all__ = [
    "ALIGNMENTS",
    "ASSOCIATIONS",
    "ATEResult",
    "alignment_transform",
    "associate",
    "ate",
    "error_stats",
    "interpolate_poses",
    "registration_errors",
    "repeated_runs",
    "rpe",
    "spline_distance",
]
