"""A filter chain from YAML:

    filters:
      - pass_through: {axis: z, min: 0.2, max: 8.0}
      - voxel: {size: 0.05}
      - radius_outlier: {min_neighbors: 2}          # radius: the cloud resolution x 2
      - statistical_outlier: {k: 16, std_ratio: 2.0}
      - plane_fitting: {k: 12, delta: 0.01, angle_deg: 10}

Unknown filters or keys are named in the error; a filter that removes every point is named too.
"""

from __future__ import annotations

import inspect
import time
from dataclasses import dataclass, field
from typing import Callable


from mapfuse.cloud import PointCloud
from mapfuse.errors import InputError
from mapfuse.filters.grid import keep_closest, pass_through, voxel_grid
from mapfuse.filters.outliers import radius_outlier_removal, statistical_outlier_removal
from mapfuse.filters.planes import plane_fitting
from mapfuse.filters.segmentation import euclidean_clusters


def _pass_through(cloud, axis="z", min=None, max=None):  # noqa: A002 - YAML key names
    return pass_through(cloud, axis, min, max)


def _clusters(cloud, tolerance, min_size=10, max_size=None):
    labels = euclidean_clusters(cloud, tolerance, min_size, max_size)
    out = cloud.select(labels >= 0)
    out.labels = labels[labels >= 0]
    return out


def _planes(cloud, **kw):
    return plane_fitting(cloud, **kw).cloud


FILTERS: dict[str, Callable] = {
    "voxel": lambda cloud, size: voxel_grid(cloud, size),
    "pass_through": _pass_through,
    "keep_closest": lambda cloud, n, origin=None: keep_closest(cloud, n, origin),
    "radius_outlier": lambda cloud, radius=None, min_neighbors=2: radius_outlier_removal(cloud, radius, min_neighbors),
    "statistical_outlier": lambda cloud, k=16, std_ratio=2.0: statistical_outlier_removal(cloud, k, std_ratio),
    "clusters": _clusters,
    "plane_fitting": _planes,
}


def _keys(fn: Callable) -> set[str]:
    if fn is _planes:
        return set(inspect.signature(plane_fitting).parameters) - {"cloud"}
    return set(inspect.signature(fn).parameters) - {"cloud"}


def _number(value):
    """YAML 1.1 reads 1.0e6 (no sign in the exponent) as a string: take it as the number it means."""
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return value
    return value


@dataclass
class FilterStep:
    name: str
    params: dict = field(default_factory=dict)


@dataclass
class FilterPipeline:
    steps: list[FilterStep]

    @classmethod
    def from_dict(cls, data: dict, source: str = "config") -> FilterPipeline:
        if not isinstance(data, dict) or "filters" not in data:
            raise InputError(f"{source}: expected a mapping with a 'filters' list")
        extra = set(data) - {"filters"}
        if extra:
            raise InputError(f"{source}: unknown key {sorted(extra)[0]!r} (only 'filters' is allowed)")
        steps = []
        for i, item in enumerate(data["filters"] or []):
            if isinstance(item, str):
                item = {item: {}}
            if not isinstance(item, dict) or len(item) != 1:
                raise InputError(f"{source}: filters[{i}] must be a single 'name: {{params}}' mapping")
            (name, params), = item.items()
            if name not in FILTERS:
                raise InputError(f"{source}: filters[{i}]: unknown filter {name!r}; known: {', '.join(FILTERS)}")
            params = params or {}
            if not isinstance(params, dict):
                raise InputError(f"{source}: filters[{i}] ({name}): parameters must be a mapping")
            bad = set(params) - _keys(FILTERS[name])
            if bad:
                raise InputError(f"{source}: filters[{i}] ({name}): unknown key {sorted(bad)[0]!r}; "
                                 f"known: {', '.join(sorted(_keys(FILTERS[name])))}")
            steps.append(FilterStep(name, {k: _number(v) for k, v in params.items()}))
        if not steps:
            raise InputError(f"{source}: the filter list is empty")
        return cls(steps)

    def run(self, cloud: PointCloud) -> tuple[PointCloud, list[dict]]:
        """Apply every step; returns the cloud and a per-step report (points in/out, seconds)."""
        report = []
        for i, step in enumerate(self.steps):
            t0 = time.perf_counter()
            n_in = len(cloud)
            try:
                cloud = FILTERS[step.name](cloud, **step.params)
            except TypeError as exc:  # a required parameter missing
                raise InputError(f"filters[{i}] ({step.name}): {exc}") from None
            report.append({"filter": step.name, "points_in": n_in, "points_out": len(cloud),
                           "time_s": time.perf_counter() - t0})
            if len(cloud) == 0:
                raise InputError(f"filters[{i}] ({step.name}) removed all {n_in} points")
        return cloud, report


def run_filters(cloud: PointCloud, data: dict) -> tuple[PointCloud, list[dict]]:
    return FilterPipeline.from_dict(data).run(cloud)


__all__ = ["FILTERS", "FilterPipeline", "FilterStep", "run_filters"]
