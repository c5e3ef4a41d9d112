"""mapfuse: fuse point clouds and trajectories from different robots into one geo-referenced map."""

from mapfuse._lazy import lazy_namespace
from mapfuse.errors import (
    AssociationError,
    DegenerateGeometryError,
    FileFormatError,
    InputError,
    MapfuseError,
    RegistrationError,
)

__version__ = "0.1.0"

__getattr__, __dir__, _lazy_members = lazy_namespace(__name__, {
    "mapfuse.cloud": ("PointCloud",),
    "mapfuse.trajectory": ("Trajectory",),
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
