"""Free-space consistency of an alignment, for clouds taken from a known sensor position.

Overlap alone cannot tell a true low-overlap alignment from a wrong one that lays a surface over
another (a top view slid over a side scan fits *more* points than the truth). But a sensor that saw
a surface at range r along a ray also saw that the ray was empty before r: an aligned point lying in
that empty space contradicts the observation. The fraction of such points is the test, done in both
directions when both viewpoints are known.

The observation is kept as a spherical range image around the viewpoint (azimuth x elevation bins,
nearest range per bin), which covers a 360-degree LiDAR sweep as well as a range scan or a depth frame.
Keeping the *nearest* range per bin is the conservative choice: a point counts as a contradiction only
if it lies in front of everything the sensor saw in that direction.
"""

from __future__ import annotations

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.errors import InputError
from mapfuse.geometry.neighbors import mean_spacing

MIN_RANGE = 1e-6


def as_viewpoint(value, name: str) -> np.ndarray | None:
    """A sensor position (3 finite numbers) or None."""
    if value is None:
        return None
    try:
        v = np.asarray(value, float).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"{name} viewpoint must be 3 numbers, got {value!r}") from None
    if v.shape != (3,) or not np.isfinite(v).all():
        raise InputError(f"{name} viewpoint must be 3 finite numbers, got {value!r}")
    return v


def _spherical(points: np.ndarray, viewpoint: np.ndarray):
    d = points - viewpoint
    r = np.linalg.norm(d, axis=1)
    az = np.arctan2(d[:, 1], d[:, 0])
    el = np.arcsin(np.clip(d[:, 2] / np.maximum(r, 1e-300), -1.0, 1.0))
    return az, el, r


class RangeImage:
    """What a sensor at ``viewpoint`` observed: the nearest range per angular bin."""

    def __init__(self, points: np.ndarray, viewpoint, angular_resolution: float | None = None):
        self.viewpoint = np.asarray(viewpoint, float).reshape(3)
        points = np.asarray(points, float)
        az, el, r = _spherical(points, self.viewpoint)
        # returns at the sensor itself (zeros written for 'no return' by many LiDAR drivers) observe nothing
        real = r > MIN_RANGE
        if not real.any():
            raise InputError("every point lies at the viewpoint; no observation to test against")
        points, az, el, r = points[real], az[real], el[real], r[real]
        if angular_resolution is None:
            # two point spacings at the median range: bins are mostly filled, holes stay holes
            angular_resolution = 2.0 * mean_spacing(points) / max(float(np.median(r)), 1e-300)
        self.res = float(angular_resolution)
        self.n_az = max(int(np.ceil(2 * np.pi / self.res)), 1)
        key = self._key(az, el)
        order = np.argsort(key, kind="stable")
        key, r = key[order], r[order]
        first = np.r_[True, key[1:] != key[:-1]]
        self.keys = key[first]
        self.nearest = np.minimum.reduceat(r, np.nonzero(first)[0])

    def _key(self, az, el):
        i = np.floor((az + np.pi) / self.res).astype(np.int64) % self.n_az
        j = np.floor((el + np.pi / 2) / self.res).astype(np.int64)
        return j * self.n_az + i

    def in_free_space(self, points: np.ndarray, tolerance: float) -> np.ndarray:
        """Points that lie more than ``tolerance`` in front of the nearest observed surface on their ray."""
        az, el, r = _spherical(np.asarray(points, float), self.viewpoint)
        key = self._key(az, el)
        key[r <= MIN_RANGE] = -1  # a point at the sensor itself has no direction
        pos = np.clip(np.searchsorted(self.keys, key), 0, len(self.keys) - 1)
        seen = self.keys[pos] == key
        return seen & (r < self.nearest[pos] - tolerance)


def free_space_violation(moved_source: np.ndarray, target_image: RangeImage, tolerance: float) -> float:
    """Fraction of the aligned source points that the target's sensor saw as empty space."""
    if len(moved_source) == 0:
        return 0.0
    return float(target_image.in_free_space(moved_source, tolerance).mean())


def observed(points: np.ndarray, viewpoint) -> RangeImage:
    """The range image of a cloud seen from its sensor, without the 'no return' zeros at the sensor."""
    v = as_viewpoint(viewpoint, "sensor")
    points = np.asarray(points, float)
    return RangeImage(points[np.linalg.norm(points - v, axis=1) > MIN_RANGE], v)


def alignment_violation(T_target_source: np.ndarray, source: np.ndarray, target: np.ndarray,
                        source_viewpoint=None, target_viewpoint=None, tolerance: float = 0.0,
                        source_image: RangeImage | None = None, target_image: RangeImage | None = None) -> float | None:
    """The larger of: the aligned source in the target sensor's empty space, and the target (moved into
    the source frame) in the source sensor's. ``tolerance`` is in target units. None: no viewpoint given.
    ``source_image`` / ``target_image``: :func:`observed` of the same clouds, made once by a caller that
    tests many poses."""
    vs, vt = as_viewpoint(source_viewpoint, "source"), as_viewpoint(target_viewpoint, "target")
    if vs is None and vt is None:
        return None
    # 'no return' zeros sit at their own sensor; moved into the other cloud's frame they would land in
    # that sensor's free space and count as contradictions they are not
    if vs is not None:
        source = source[np.linalg.norm(source - vs, axis=1) > MIN_RANGE]
    if vt is not None:
        target = target[np.linalg.norm(target - vt, axis=1) > MIN_RANGE]
    out = 0.0
    if vt is not None:
        image = target_image if target_image is not None else RangeImage(target, vt)
        out = max(out, free_space_violation(tf.apply(T_target_source, source), image, tolerance))
    if vs is not None:
        scale = tf.sim3_decompose(T_target_source)[0]
        moved = tf.apply(tf.invert(T_target_source), target)
        image = source_image if source_image is not None else RangeImage(source, vs)
        out = max(out, free_space_violation(moved, image, tolerance / scale))
    return out
