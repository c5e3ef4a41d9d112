"""File formats: point clouds and trajectories, chosen by extension or an explicit format."""

from mapfuse.io.clouds import CLOUD_FORMATS, read_cloud, write_cloud
from mapfuse.io.trajectories import TRAJECTORY_FORMATS, read_trajectory, write_trajectory
from mapfuse.io.transforms import read_transform, write_transform

__all__ = [
    "CLOUD_FORMATS",
    "TRAJECTORY_FORMATS",
    "read_cloud",
    "write_cloud",
    "read_trajectory",
    "write_trajectory",
    "read_transform",
    "write_transform",
]
