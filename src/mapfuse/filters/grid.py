"""Grid and range filters: voxel grid (thesis Alg. 1), pass-through per axis, keep the closest N."""

from __future__ import annotations

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import InputError

_AXES = {"x": 0, "y": 1, "z": 2}


def voxel_grid(cloud: PointCloud, size: float, origin: np.ndarray | None = None) -> PointCloud:
    """One point per occupied voxel: the mean of its points, normals (renormalised) and colours.

    The grid starts at min(P) - size / 2, as in the panoramic-camera thesis's Algorithm 1, or at ``origin`` when given
    (a tile of a larger cloud uses the whole cloud's corner); coordinates are taken relative to that
    corner, so projected coordinates keep their precision.
    """
    if not size > 0:
        raise InputError(f"voxel size must be positive, got {size}")
    if len(cloud) == 0:
        return cloud
    lo = cloud.points.min(axis=0) - size / 2.0 if origin is None else np.asarray(origin, float)
    rel = cloud.points - lo
    ijk = np.floor(rel / size).astype(np.int64)
    dims = ijk.max(axis=0) + 1
    if float(dims[0]) * float(dims[1]) * float(dims[2]) < 2 ** 62:  # one integer key per voxel: a 1-D sort
        key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
        _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    else:
        _, inverse, counts = np.unique(ijk, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    n = len(counts)

    def mean(values: np.ndarray) -> np.ndarray:
        flat = values.reshape(len(values), -1)
        out = np.column_stack([np.bincount(inverse, weights=flat[:, j], minlength=n) for j in range(flat.shape[1])])
        return (out / counts[:, None]).reshape((n,) + values.shape[1:])

    kwargs = {"points": mean(rel) + lo}
    if cloud.normals is not None:
        nrm = mean(cloud.normals)
        kwargs["normals"] = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    if cloud.colors is not None:
        kwargs["colors"] = mean(cloud.colors)
    if cloud.intensity is not None:
        kwargs["intensity"] = mean(cloud.intensity)
    if cloud.timestamps is not None:
        kwargs["timestamps"] = mean(cloud.timestamps)
    if cloud.labels is not None:  # the label of the voxel's first point: labels do not average
        first = np.full(n, -1)
        first[inverse[::-1]] = np.arange(len(cloud))[::-1]
        kwargs["labels"] = cloud.labels[first]
    return PointCloud(**kwargs)


def pass_through(cloud: PointCloud, axis: str = "z", min_value: float | None = None, max_value: float | None = None,
                 T_frame_cloud: np.ndarray | None = None) -> PointCloud:
    """Keep points whose coordinate along ``axis`` (x, y, z or range) lies in [min, max].

    With ``T_frame_cloud`` the test is made in another frame (e.g. a camera frame), the points stay put.
    """
    if axis not in (*_AXES, "range"):
        raise InputError(f"pass-through axis must be x, y, z or range, got {axis!r}")
    pts = cloud.points if T_frame_cloud is None else tf.apply(T_frame_cloud, cloud.points)
    v = np.linalg.norm(pts, axis=1) if axis == "range" else pts[:, _AXES[axis]]
    keep = np.ones(len(cloud), bool)
    if min_value is not None:
        keep &= v >= min_value
    if max_value is not None:
        keep &= v <= max_value
    return cloud.select(keep)


def keep_closest(cloud: PointCloud, n: int, origin: np.ndarray | None = None) -> PointCloud:
    """The ``n`` points closest to ``origin`` (the sensor; the frame origin by default)."""
    if n < 1:
        raise InputError(f"keep_closest needs n >= 1, got {n}")
    if len(cloud) <= n:
        return cloud
    o = np.zeros(3) if origin is None else np.asarray(origin, float)
    d = np.einsum("ij,ij->i", cloud.points - o, cloud.points - o)
    idx = np.argpartition(d, n - 1)[:n]
    return cloud.select(np.sort(idx))
