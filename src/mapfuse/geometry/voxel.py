"""Voxel-grid downsampling and the voxel size derived from a cloud's density."""

from __future__ import annotations

import numpy as np
import small_gicp

from mapfuse.errors import InputError
from mapfuse.geometry.neighbors import mean_spacing

AUTO_VOXEL_MAX_POINTS = 30000


def lattice_offset(mean: np.ndarray, voxel: float) -> np.ndarray:
    """The point nearest ``mean`` on the world voxel lattice (a multiple of ``voxel`` per axis).

    Centring on it keeps large projected coordinates precise while ``floor((p - o) / voxel)`` stays
    ``floor(p / voxel)`` shifted by an integer: the grid is small_gicp's / Open3D's / PCL's, anchored at
    the origin, so the same points get the same voxels whatever crop or tile they arrive in."""
    return np.round(np.asarray(mean, np.float64) / voxel) * voxel


def voxel_downsample(points: np.ndarray, voxel: float, num_threads: int = 1) -> np.ndarray:
    """Voxel-grid centroids (small_gicp) on the world lattice, computed on coordinates centred by a
    lattice point near the mean."""
    if voxel <= 0:
        return points
    offset = lattice_offset(points.mean(axis=0), voxel)
    span = np.abs(points - offset).max()
    if span / voxel > 1_000_000:  # small_gicp's 21-bit voxel coordinates
        raise InputError(f"voxel size {voxel} too small for a cloud spanning {span:.1f} units")
    down = small_gicp.voxelgrid_sampling(points - offset, voxel, max(int(num_threads), 1))
    return np.asarray(down.points())[:, :3] + offset


def auto_voxel(points: np.ndarray, max_points: int = AUTO_VOXEL_MAX_POINTS) -> float:
    """0 for clouds small enough to use raw, else the spacing grown by 1.5x steps until the cloud fits."""
    if len(points) <= max_points:
        return 0.0
    v = mean_spacing(points)
    while len(voxel_downsample(points, v)) > max_points:
        v *= 1.5
    return v
