"""Voxel-grid downsampling and the voxel size derived from a cloud's density."""

from __future__ import annotations

import numpy as np
import small_gicp

from mapfuse.core.errors import InputError
from mapfuse.geometry.neighbors import mean_spacing

AUTO_VOXEL_MAX_POINTS = 30000


def lattice_offset(mean: np.ndarray, voxel: float) -> np.ndarray:
    """The point nearest ``mean`` on the world voxel lattice (a multiple of ``voxel`` per axis).

    Centring on it keeps large projected coordinates precise while ``floor((p - o) / voxel)`` stays
    ``floor(p / voxel)`` shifted by an integer: the grid is small_gicp's / Open3D's / PCL's, anchored at
    the origin, so the same points get the same voxels whatever crop or tile they arrive in."""
    return np.round(np.asarray(mean, np.float64) / voxel) * voxel


def grid_offset(mean: np.ndarray, voxel: float, anchor: str = "mean") -> np.ndarray:
    """The point the voxel grid is anchored at: the cloud's mean, or ("lattice") the nearest world lattice point."""
    if anchor == "lattice":
        return lattice_offset(mean, voxel)
    if anchor != "mean":
        raise InputError(f"voxel anchor must be 'mean' or 'lattice', got {anchor!r}")
    return np.asarray(mean, np.float64)


def voxel_downsample(points: np.ndarray, voxel: float, num_threads: int = 1, anchor: str = "mean") -> np.ndarray:
    """Voxel-grid centroids (small_gicp), computed on coordinates centred by the grid's anchor (the mean,
    or a world lattice point near it: ``grid_offset``)."""
    if voxel <= 0:
        return points
    offset = grid_offset(points.mean(axis=0), voxel, anchor)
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
