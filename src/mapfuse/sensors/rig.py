"""Rigid multi-camera rigs (digital-twin study, Eqs. 2-3; docs/references.md): one frame for all cameras' clouds, and a
trajectory estimated for one camera carried to the others through the fixed extrinsics."""

from __future__ import annotations

import numpy as np

from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import InputError
from mapfuse.core.trajectory import Trajectory


def merge_rig_clouds(clouds: list[PointCloud], T_rig_cams: list[np.ndarray]) -> PointCloud:
    """Every camera's cloud moved into the rig frame (p_rig = T_rig_cam p_cam); ``labels`` = camera index."""
    if len(clouds) != len(T_rig_cams) or not clouds:
        raise InputError("need one extrinsic T_rig_cam per cloud, and at least one cloud")
    moved = []
    for i, (c, T) in enumerate(zip(clouds, T_rig_cams)):
        m = c.transformed(T)
        m.labels = np.full(len(m), i)
        moved.append(m)
    return PointCloud.concatenate(moved)


def propagate_trajectory(traj_cam_i: Trajectory, T_cami_camj: np.ndarray) -> Trajectory:
    """T_world_camj(t) = T_world_cami(t) @ T_cami_camj: the pose of camera j from camera i's."""
    T = np.asarray(T_cami_camj, float)
    if T.shape != (4, 4):
        raise InputError("the extrinsic must be a 4x4 transform")
    return Trajectory(traj_cam_i.timestamps.copy(), traj_cam_i.poses @ T)
