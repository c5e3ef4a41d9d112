"""From clusters to obstacle polygons (thesis 3.3.5-3.3.6): one 3D convex hull per cluster in the
keyframe's own frame; its vertices moved to the map frame, the altitude range kept, flattened and
closed by a 2D convex hull. Only hull vertices travel: a pose correction re-flattens a few dozen points
per obstacle instead of its cloud."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely
from scipy.spatial import ConvexHull, QhullError

from mapfuse.core.errors import InputError

AXES = {"x": 0, "y": 1, "z": 2}


@dataclass
class HullStats:
    """How many clusters became hulls, and why the others did not."""

    hulls: int = 0
    too_few_points: int = 0  # < 4 points: no solid at all, skipped
    flat_fallbacks: int = 0  # coplanar / collinear: Qhull refused, all points kept instead


@dataclass
class LocalHull:
    """Hull vertices of one cluster in the keyframe frame."""

    vertices: np.ndarray  # (M, 3)
    points: int  # cluster size


@dataclass
class FlatPolygon:
    """An obstacle flattened onto the map plane: convex outline (metres) and altitude range."""

    outline: np.ndarray  # (M, 2) map-plane vertices, counter-clockwise
    z_min: float
    z_max: float
    cluster: int = -1
    keyframe: int = -1
    levels: tuple[int, int] = (0, -1)  # first and last level drawn on (filled in by the level map)
    tiles: list = field(default_factory=list)  # (level, key) pairs drawn on


def cluster_hulls(points: np.ndarray, labels: np.ndarray, stats: HullStats | None = None) -> list[LocalHull]:
    """One 3D hull per label >= 0. Degenerate clusters are counted in ``stats``, never raised."""
    stats = stats if stats is not None else HullStats()
    points = np.asarray(points, float)
    out: list[LocalHull] = []
    labels = np.asarray(labels)
    if len(points) == 0 or len(labels) == 0 or labels.max() < 0:
        return out
    order = np.argsort(labels, kind="stable")
    sorted_labels = labels[order]
    ids = np.arange(int(labels.max()) + 1)
    starts = np.searchsorted(sorted_labels, ids, side="left")
    ends = np.searchsorted(sorted_labels, ids, side="right")
    for s, e in zip(starts, ends):
        if e == s:
            continue
        cluster = points[order[s:e]]
        if len(cluster) < 4:
            stats.too_few_points += 1
            continue
        centred = cluster - cluster.mean(axis=0)
        try:
            vertices = cluster[ConvexHull(centred).vertices]
        except (QhullError, ValueError):
            # flat or linear cluster: the 2D hull after flattening still outlines it
            stats.flat_fallbacks += 1
            vertices = cluster
        stats.hulls += 1
        out.append(LocalHull(vertices, len(cluster)))
    return out


def map_rotation(up: str) -> np.ndarray:
    """R_map_world: rows are the map's X, Y and up axes in world coordinates (right-handed), so that
    map altitude is the world's ``up`` axis ('+z' for ENU / EuRoC, '-y' for camera-frame worlds such
    as KITTI's)."""
    if len(up) != 2 or up[0] not in "+-" or up[1] not in AXES:
        raise InputError(f"up must be one of +x -x +y -y +z -z, got {up!r}")
    u = np.zeros(3)
    u[AXES[up[1]]] = 1.0 if up[0] == "+" else -1.0
    x = np.zeros(3)
    x[0 if up[1] != "x" else 1] = 1.0
    y = np.cross(u, x)
    return np.vstack([x, y, u])


def flatten(vertices_world: np.ndarray, R_map_world: np.ndarray, inflate: float) -> FlatPolygon | None:
    """Map-plane outline (grown by ``inflate`` metres) and altitude range of hull vertices; None if not
    finite."""
    v = vertices_world @ R_map_world.T
    if not np.all(np.isfinite(v)):
        return None
    z = v[:, 2]
    geom = shapely.MultiPoint(v[:, :2]).convex_hull
    if inflate > 0 or geom.geom_type != "Polygon":
        # a wall seen edge-on flattens to a segment: growing it keeps it a (thin) obstacle
        geom = geom.buffer(max(inflate, 1e-6), quad_segs=2)
    outline = np.asarray(shapely.geometry.polygon.orient(geom, 1.0).exterior.coords)[:-1]
    return FlatPolygon(outline, float(z.min()), float(z.max()))
