"""PointCloud: N x 3 float64 points plus optional per-point attributes, all length-checked."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, fields, replace

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.errors import InputError

log = logging.getLogger(__name__)

# attribute name -> trailing shape (None = 1-D per point)
_ATTRIBUTE_SHAPES: dict[str, tuple[int, ...]] = {
    "colors": (3,),
    "normals": (3,),
    "covariances": (3, 3),
    "intensity": (),
    "labels": (),
    "timestamps": (),
}


@dataclass
class PointCloud:
    """Points in metres (unless the data says otherwise) with optional attributes.

    ``colors`` are floats in [0, 1]; ``labels`` integers (e.g. LAS class or which robot);
    ``timestamps`` per-point seconds.
    """

    points: np.ndarray
    colors: np.ndarray | None = None
    normals: np.ndarray | None = None
    covariances: np.ndarray | None = None
    intensity: np.ndarray | None = None
    labels: np.ndarray | None = None
    timestamps: np.ndarray | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise InputError(f"points must be an N x 3 array, got shape {pts.shape}")
        self.points = np.ascontiguousarray(pts)
        n = len(pts)
        for name, tail in _ATTRIBUTE_SHAPES.items():
            value = getattr(self, name)
            if value is None:
                continue
            dtype = np.int64 if name == "labels" else np.float64
            arr = np.asarray(value, dtype=dtype)
            if arr.shape != (n,) + tail:
                raise InputError(f"{name} has shape {arr.shape}, expected {(n,) + tail} for {n} points")
            setattr(self, name, arr)
        for name, value in self.extra.items():
            arr = np.asarray(value)
            if len(arr) != n:
                raise InputError(f"extra field {name!r} has {len(arr)} values for {n} points")
            self.extra[name] = arr

    def __len__(self) -> int:
        return len(self.points)

    @property
    def attribute_names(self) -> list[str]:
        return [f.name for f in fields(self) if f.name in _ATTRIBUTE_SHAPES and getattr(self, f.name) is not None]

    def select(self, index: np.ndarray) -> PointCloud:
        """Subset by boolean mask or integer index, carrying every attribute along."""
        kwargs = {name: getattr(self, name)[index] for name in self.attribute_names}
        extra = {k: v[index] for k, v in self.extra.items()}
        return PointCloud(self.points[index], extra=extra, **kwargs)

    def transformed(self, T: np.ndarray) -> PointCloud:
        """Copy moved by a 4x4 SE(3)/Sim(3) transform; normals and covariances rotate (and scale) too."""
        s, R, _ = tf.sim3_decompose(T)
        out = replace(self, points=tf.apply(T, self.points), extra=dict(self.extra))
        if self.normals is not None:
            out.normals = self.normals @ R.T
        if self.covariances is not None:
            out.covariances = (s * s) * (R @ self.covariances @ R.T)
        return out

    def drop_nonfinite(self) -> tuple[PointCloud, int]:
        """Remove points with NaN/inf coordinates; returns the clean cloud and how many were dropped."""
        ok = np.all(np.isfinite(self.points), axis=1)
        dropped = int(len(ok) - ok.sum())
        return (self if dropped == 0 else self.select(ok)), dropped

    def centroid(self) -> np.ndarray:
        return self.points.mean(axis=0)

    def extent(self) -> float:
        """Diagonal of the axis-aligned bounding box."""
        if len(self) == 0:
            return 0.0
        return float(np.linalg.norm(self.points.max(axis=0) - self.points.min(axis=0)))

    @staticmethod
    def concatenate(clouds: list[PointCloud]) -> PointCloud:
        """Stack clouds; an attribute survives only when every cloud has it."""
        if not clouds:
            raise InputError("nothing to concatenate")
        names = set(clouds[0].attribute_names)
        for c in clouds[1:]:
            names &= set(c.attribute_names)
        kwargs = {n: np.concatenate([getattr(c, n) for c in clouds]) for n in names}
        extra_names = set(clouds[0].extra)
        for c in clouds[1:]:
            extra_names &= set(c.extra)
        extra = {n: np.concatenate([c.extra[n] for c in clouds]) for n in extra_names}
        return PointCloud(np.concatenate([c.points for c in clouds]), extra=extra, **kwargs)


def as_points(cloud: PointCloud | np.ndarray) -> np.ndarray:
    """Accept either a PointCloud or a raw (N, 3) array (small_gicp's two entry points)."""
    if isinstance(cloud, PointCloud):
        return cloud.points
    return PointCloud(np.asarray(cloud)).points
