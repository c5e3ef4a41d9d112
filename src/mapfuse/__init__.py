"""mapfuse: fuse point clouds and trajectories from different robots into one geo-referenced map."""

from mapfuse.cloud import PointCloud
from mapfuse.errors import (
    AssociationError,
    DegenerateGeometryError,
    FileFormatError,
    InputError,
    MapfuseError,
    RegistrationError,
)
from mapfuse.trajectory import Trajectory

__version__ = "0.1.0"

__all__ = [
    "PointCloud",
    "Trajectory",
    "MapfuseError",
    "InputError",
    "FileFormatError",
    "RegistrationError",
    "DegenerateGeometryError",
    "AssociationError",
]
