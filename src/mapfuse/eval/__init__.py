"""Trajectory and map evaluation (pure maths; file formats live in mapfuse.io, plots in mapfuse.eval.plots)."""

from mapfuse.core.lazy import lazy_namespace

__getattr__, __dir__, __all__ = lazy_namespace(__name__, {
    "mapfuse.eval.alignment": ("ALIGNMENTS", "alignment_transform"),
    "mapfuse.eval.association": ("ASSOCIATIONS", "associate", "interpolate_poses"),
    "mapfuse.eval.metrics": ("ATEResult", "ate", "error_stats", "registration_errors", "repeated_runs", "rpe",
        "spline_distance"),
})
