"""File formats: point clouds and trajectories, chosen by extension or an explicit format."""

from mapfuse.core.lazy import lazy_namespace

__getattr__, __dir__, __all__ = lazy_namespace(__name__, {
    "mapfuse.io.clouds": ("CLOUD_FORMATS", "read_cloud", "write_cloud"),
    "mapfuse.io.trajectories": ("TRAJECTORY_FORMATS", "read_trajectory", "write_trajectory"),
    "mapfuse.io.transforms": ("read_transform", "write_transform"),
})
