"""Plane fitting filter (panoramic-camera thesis, Alg. 2-3, Eqs. 2.4-2.11).

k-NN normals oriented toward the sensor; a discontinuity map from the distance and angle criteria of
Eq. 2.5; plane labels by growing over continuous neighbours (connected components, optionally seeded
by prior labels from the temporal filter); a RANSAC plane per label; points projected onto their plane.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components

from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import InputError
from mapfuse.geometry.neighbors import local_covariances, normals_from_covariances, orient_normals


@dataclass
class PlaneFitResult:
    cloud: PointCloud  # projected points, labels = plane id (-1: not on a plane)
    planes: np.ndarray  # (K, 4): a, b, c, d with unit normal, n . x + d = 0
    mean_projection_error: np.ndarray  # (K,) mean |distance| moved per plane
    counts: np.ndarray  # (K,) points per plane
    plane_ids: np.ndarray  # (K,) the label each plane's points carry: a prior label it was seeded by, else a new one


def discontinuity_map(points: np.ndarray, normals: np.ndarray, neighbors: np.ndarray, delta: float,
                      angle_deg: float, depth_axis: int | None = 2, oriented: bool = True) -> np.ndarray:
    """True where a point is continuous with all its neighbours (Eq. 2.5).

    Distance criterion: the perpendicular distance of each neighbour to the point's tangent plane,
    |n_a . (p_b - p_a)| <= delta * z_a^2 (depth-dependent precision of a stereo sensor). Eq. 2.5 writes
    |p_a . n_a - p_b . n_b|, which equals it when the normals agree but grows with the distance from the
    origin when they differ slightly; the text asks for the perpendicular component, so that is used.
    Angle criterion: n_a . n_b >= cos(angle) (the panoramic-camera thesis writes <=, which would reject flat
    surfaces; the text makes clear the normals must agree). ``depth_axis=None`` makes ``delta`` an absolute
    distance (airborne or surveyed clouds, whose precision does not grow with depth); ``oriented=False`` compares
    normals up to sign, for clouds with no known sensor position to orient them toward.
    """
    perp = np.abs(np.einsum("nj,nkj->nk", normals, points[neighbors] - points[:, None, :]))
    if depth_axis is None:
        dist_ok = perp <= delta
    else:
        z = points[:, depth_axis:depth_axis + 1]
        dist_ok = perp <= delta * z * z
    dots = np.einsum("nj,nkj->nk", normals, normals[neighbors])
    ang_ok = (dots if oriented else np.abs(dots)) >= np.cos(np.radians(angle_deg))
    return np.all(dist_ok & ang_ok, axis=1)


def ransac_plane(points: np.ndarray, threshold: float, iterations: int = 200, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Plane (a, b, c, d) with the most inliers within ``threshold``, refined by least squares on them."""
    n = len(points)
    if n < 3:
        raise InputError(f"a plane needs at least 3 points, got {n}")
    rng = np.random.default_rng(seed)
    c = points.mean(axis=0)
    p = points - c
    tri = rng.integers(0, n, size=(iterations, 3))
    nrm = np.cross(p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]])
    norm = np.linalg.norm(nrm, axis=1)
    good = norm > 1e-12
    if not good.any():
        raise InputError("points are collinear: no plane")
    nrm = nrm[good] / norm[good, None]
    d = -np.einsum("ij,ij->i", nrm, p[tri[good, 0]])
    # score all hypotheses against all points in chunks to bound memory
    best, best_count = 0, -1
    for s in range(0, len(nrm), 64):
        dist = np.abs(p @ nrm[s:s + 64].T + d[s:s + 64])
        counts = (dist <= threshold).sum(axis=0)
        k = int(np.argmax(counts))
        if counts[k] > best_count:
            best, best_count = s + k, int(counts[k])
    inl = np.abs(p @ nrm[best] + d[best]) <= threshold
    q = p[inl]
    w, v = np.linalg.eigh(q.T @ q / max(len(q), 1) - np.outer(q.mean(0), q.mean(0)))
    normal = v[:, 0]
    dd = -normal @ (q.mean(axis=0) + c)
    return np.concatenate([normal, [dd]]), inl


def plane_fitting(cloud: PointCloud, k: int = 12, delta: float = 0.01, angle_deg: float = 10.0,
                  min_points: int = 50, ransac_threshold: float | None = None, sensor_origin: np.ndarray | None = None,
                  prior_labels: np.ndarray | None = None, depth_axis: int | None = 2) -> PlaneFitResult:
    """Label planar regions, fit planes per label (sequential RANSAC) and project their inliers onto them
    (Eqs. 2.7-2.11); points on no plane keep their position and label -1.

    ``prior_labels`` (per point, -1 = none), e.g. carried by the temporal filter, seed the labelling: a
    plane keeps the id of the prior plane most of its points were on (the thesis's Alg. 3 seeded by the prior
    planes); other planes get ids above every prior one.
    """
    n = len(cloud)
    if isinstance(k, bool) or int(k) != k or k < 3:
        raise InputError(f"plane fitting needs k >= 3 neighbours, got {k!r}")
    if n <= k:
        raise InputError(f"plane fitting needs more than k={k} points, cloud has {n}")
    oriented = sensor_origin is not None
    origin = np.asarray(sensor_origin, float) if oriented else cloud.points.mean(axis=0)
    rel = cloud.points - origin  # sensor frame: depth-dependent thresholds need it
    covs, idx = local_covariances(rel, k=k, return_neighbors=True)
    normals, _ = normals_from_covariances(covs)
    if oriented:
        normals = orient_normals(rel, normals, np.zeros(3))
    cont = discontinuity_map(rel, normals, idx[:, 1:], delta, angle_deg, depth_axis, oriented)
    i = np.repeat(np.arange(n), k - 1)
    j = idx[:, 1:].ravel()
    e = cont[i] & cont[j]
    g = sparse.coo_matrix((np.ones(e.sum()), (i[e], j[e])), shape=(n, n))
    _, comp = connected_components(g, directed=False)
    comp = np.where(cont, comp, -1)
    sizes = np.bincount(comp[comp >= 0], minlength=int(comp.max()) + 1) if (comp >= 0).any() else np.zeros(1, int)
    labels = np.where((comp >= 0) & (sizes[np.maximum(comp, 0)] >= min_points), comp, -1)
    next_id = 0
    if prior_labels is not None:
        prior_labels = np.asarray(prior_labels)
        if len(prior_labels) != n:
            raise InputError(f"prior_labels has {len(prior_labels)} entries for {n} points")
        next_id = int(max(prior_labels.max(), -1)) + 1
    used: set[int] = set()
    uniq = np.unique(labels[labels >= 0])
    if ransac_threshold is not None:
        thr = ransac_threshold
    elif depth_axis is None:
        thr = 2.0 * delta
    else:
        thr = 2.0 * delta * float(np.median(np.abs(rel[:, depth_axis]))) ** 2 + 1e-9
    pts = cloud.points.copy()
    planes, errs, counts, ids = [], [], [], []
    out_labels = np.full(n, -1)
    for lab in uniq:
        # a region can hold several planes joined by a gentle fold (a roof ridge): take them out one by one
        members = np.nonzero(labels == lab)[0]
        while len(members) >= min_points:
            try:
                plane, inl = ransac_plane(cloud.points[members], thr, seed=len(planes))
            except InputError:  # a degenerate (collinear) region holds no plane
                break
            if inl.sum() < min_points:
                break
            on = members[inl]
            nrm, d = plane[:3], plane[3]
            dist = cloud.points[on] @ nrm + d  # Eq. 2.9 (unit normal, so p = d)
            pts[on] = cloud.points[on] - dist[:, None] * nrm  # Eqs. 2.10-2.11
            pid = _prior_id(prior_labels, on, used)
            if pid is None:
                pid, next_id = next_id, next_id + 1
            used.add(pid)
            out_labels[on] = pid
            ids.append(pid)
            planes.append(plane)
            errs.append(float(np.abs(dist).mean()))
            counts.append(len(on))
            members = members[~inl]
    out = PointCloud(pts, colors=cloud.colors, normals=cloud.normals, intensity=cloud.intensity, labels=out_labels)
    return PlaneFitResult(out, np.array(planes).reshape(-1, 4), np.array(errs), np.array(counts, dtype=np.int64),
                          np.array(ids, dtype=np.int64))


def _prior_id(prior_labels: np.ndarray | None, on: np.ndarray, used: set[int]) -> int | None:
    """The prior plane a new plane continues: the most common prior label among its points (ties: the smaller),
    unless an earlier plane of this frame already took it."""
    if prior_labels is None:
        return None
    prior = prior_labels[on]
    prior = prior[prior >= 0]
    if not len(prior):
        return None
    ids, counts = np.unique(prior, return_counts=True)
    best = int(ids[np.argmax(counts)])
    return None if best in used else best


def ground_mask(result: PlaneFitResult, up=(0.0, 0.0, 1.0), max_tilt_deg: float = 10.0,
                height_tolerance: float = 0.1) -> np.ndarray:
    """Per point of ``result.cloud``: on the ground, the lowest plane whose normal lies within
    ``max_tilt_deg`` of ``up``, or on a level plane within ``height_tolerance`` (m) of it."""
    up = np.asarray(up, float)
    if up.shape != (3,) or not np.all(np.isfinite(up)) or np.linalg.norm(up) == 0:
        raise InputError(f"up must be a non-zero 3-vector, got {np.asarray(up).tolist()}")
    up = up / np.linalg.norm(up)
    labels = result.cloud.labels
    if not len(result.planes):
        return np.zeros(len(result.cloud), bool)
    along = result.planes[:, :3] @ up
    level = np.abs(along) >= np.cos(np.radians(max_tilt_deg))
    if not level.any():
        return np.zeros(len(result.cloud), bool)
    level_ids = result.plane_ids[level]
    # each plane's height: the median of its points along up (not its intercept, which for a slightly tilted
    # plane in projected coordinates lies kilometres away)
    heights = np.array([np.median(result.cloud.points[labels == pid] @ up) for pid in level_ids])
    ground_ids = level_ids[heights <= heights.min() + height_tolerance]
    return np.isin(labels, ground_ids) & (labels >= 0)


def split_ground(result: PlaneFitResult, up=(0.0, 0.0, 1.0), max_tilt_deg: float = 10.0,
                 height_tolerance: float = 0.1) -> tuple[PointCloud, PointCloud]:
    """The panoramic-camera thesis's two outputs of plane fitting (Fig. 3.13): ``P_filt``, every filtered point
    but the ground (what SLAM gets), and ``P_prior``, the points on fitted planes, the ground included (what the
    next frame's temporal filter is seeded with, labels carried). The ground as in :func:`ground_mask`."""
    ground = ground_mask(result, up, max_tilt_deg, height_tolerance)
    cloud = result.cloud
    return cloud.select(np.flatnonzero(~ground)), cloud.select(np.flatnonzero(cloud.labels >= 0))
