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
import math
import time
from dataclasses import dataclass, field
from typing import Callable

from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import InputError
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


def _integer(lo: int, hi: float = float("inf")):
    def check(v):
        # finite first: int() of .nan / .inf raises instead of saying which key is wrong
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v != int(v) \
                or not lo <= v <= hi:
            upper = "" if hi == float("inf") else f" and <= {hi:g}"
            return f"must be an integer >= {lo}{upper}"
        return None
    return check


def _real(lo: float = -float("inf"), hi: float = float("inf"), lo_open: bool = False):
    def check(v):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                or not (v > lo if lo_open else v >= lo) or v > hi:
            bound = "a finite number" if lo == -float("inf") else f"a finite number {'>' if lo_open else '>='} {lo:g}"
            return f"must be {bound}" + ("" if hi == float("inf") else f" and <= {hi:g}")
        return None
    return check


def _point3(v):
    if not isinstance(v, (list, tuple)) or len(v) != 3 or _real()(v[0]) or _real()(v[1]) or _real()(v[2]):
        return "must be three finite numbers [x, y, z]"
    return None


def _choice(*options):
    return lambda v: None if v in options else f"must be one of {', '.join(map(str, options))}"


_POSITIVE = _real(0.0, lo_open=True)
# every parameter's valid range: checked when the chain is read, so a bad value never reaches the k-NN code
# (a k of 0 or -1 aborted the whole process inside the neighbour search)
PARAMETER_RULES: dict[str, dict[str, Callable]] = {
    "voxel": {"size": _POSITIVE},
    "pass_through": {"axis": _choice("x", "y", "z"), "min": _real(), "max": _real()},
    "keep_closest": {"n": _integer(1), "origin": _point3},
    "radius_outlier": {"radius": _POSITIVE, "min_neighbors": _integer(0, 1000)},
    "statistical_outlier": {"k": _integer(1, 1000), "std_ratio": _real(0.0)},
    "clusters": {"tolerance": _POSITIVE, "min_size": _integer(1), "max_size": _integer(1)},
    "plane_fitting": {"k": _integer(3, 1000), "delta": _POSITIVE, "angle_deg": _real(0.0, 180.0, lo_open=True),
                      "min_points": _integer(3), "ransac_threshold": _POSITIVE, "sensor_origin": _point3,
                      "depth_axis": _choice(0, 1, 2)},
}


def check_parameters(name: str, params: dict, where: str) -> None:
    for key, value in params.items():
        rule = PARAMETER_RULES.get(name, {}).get(key)
        problem = rule(value) if rule is not None and value is not None else None
        if problem:
            raise InputError(f"{where}: {key}={value!r} {problem}")
    if name == "pass_through" and params.get("min") is not None and params.get("max") is not None \
            and params["min"] > params["max"]:
        raise InputError(f"{where}: min={params['min']!r} is above max={params['max']!r}")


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
        chain = data["filters"]
        if chain is not None and not isinstance(chain, list):
            raise InputError(f"{source}: 'filters' must be a list of filters, not {type(chain).__name__} "
                             f"{chain!r}")
        steps = []
        for i, item in enumerate(chain or []):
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
            params = {k: _number(v) for k, v in params.items()}
            check_parameters(name, params, f"{source}: filters[{i}] ({name})")
            steps.append(FilterStep(name, params))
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
