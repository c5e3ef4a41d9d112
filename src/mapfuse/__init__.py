"""mapfuse: fuse point clouds and trajectories from different robots into one geo-referenced map."""

from mapfuse.core.errors import (
    AssociationError,
    DegenerateGeometryError,
    FileFormatError,
    InputError,
    MapfuseError,
    RegistrationError,
)
from mapfuse.core.lazy import lazy_namespace

__version__ = "0.1.0"

__getattr__, __dir__, _lazy_members = lazy_namespace(__name__, {
    "mapfuse.core.cloud": ("PointCloud",),
    "mapfuse.core.trajectory": ("Trajectory",),
})

__all__ = [
    *_lazy_members,
    "MapfuseError",
    "InputError",
    "FileFormatError",
    "RegistrationError",
    "DegenerateGeometryError",
    "AssociationError",
]
