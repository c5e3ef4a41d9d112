"""The obstacle level map pipeline (UAV obstacle-map thesis, Figure 3.3): per keyframe
cloud -> voxel + radius outlier filter at the cloud's resolution -> region growing -> 3D hull per
cluster (kept in the keyframe frame) -> hull vertices to the map frame -> flattened 2D hull drawn on
every level its altitude spans. Keyframes keep their hulls, so a pose correction re-draws them
(``update_pose``) and a loop closure rebuilds the map from the keyframes near the vehicle
(``rebuild_local``, thesis 3.3.8)."""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import InputError
from mapfuse.maps.config import ObstacleConfig
from mapfuse.maps.hulls import FlatPolygon, HullStats, LocalHull, cluster_hulls, flatten, map_rotation
from mapfuse.maps.levels import LevelMap
from mapfuse.maps.tiles import TileGrid

log = logging.getLogger(__name__)

# what mapfuse.sensors.stereo says when a pair gives no point (textureless view, band too narrow)
_EMPTY_STEREO = ("no valid pixel", "no point left")
# a keyframe cloud after the voxel filter has a few thousand points: one thread searches it in ~2 ms,
# two threads spent 20 ms waiting for each other on a loaded 2-core machine (bench/obstacles)
_SEARCH_THREADS = 1


@dataclass
class Keyframe:
    id: int
    timestamp: float
    T_world_kf: np.ndarray
    hulls: list[LocalHull]
    polygons: list[FlatPolygon] = field(default_factory=list)  # as drawn with the current pose
    in_map: bool = False
    clustered: PointCloud | None = None  # clustered points (keyframe frame, labels) when kept

    @property
    def position(self) -> np.ndarray:
        return self.T_world_kf[:3, 3]


@dataclass
class KeyframeOutcome:
    id: int | None
    status: str  # mapped | skipped
    reason: str = ""
    clusters: int = 0
    polygons: int = 0
    timings_ms: dict[str, float] = field(default_factory=dict)


class ObstacleMap:
    """Growing tiled level maps from keyframes; see the module docstring for the chain."""

    def __init__(self, config: ObstacleConfig | None = None, keep_points: bool = False):
        self.config = (config or ObstacleConfig()).validate()
        c = self.config
        self.grid = TileGrid(float(c.resolution), int(c.tile_size))
        self.R_map_world = map_rotation(c.up)
        self.levels = LevelMap(self.grid, c.level_spacing, c.reference_altitude, c.max_tiles_per_polygon,
                               c.max_levels_per_polygon)
        self.keyframes: dict[int, Keyframe] = {}
        self.keep_points = keep_points
        self.skipped: Counter[str] = Counter()
        self.hull_stats = HullStats()
        self.outcomes: list[KeyframeOutcome] = []
        self._next_id = 0

    # -- per keyframe, in its own frame (3.3.3 - 3.3.5) -------------------------------------------
    def clusters_of(self, cloud: PointCloud) -> tuple[PointCloud, np.ndarray, dict[str, float]]:
        """Filtered cloud, region-growing labels (-1 = none) and stage times. Raises InputError when
        too few points survive filtering."""
        from mapfuse.filters.grid import voxel_grid
        from mapfuse.filters.outliers import radius_outlier_removal
        from mapfuse.filters.segmentation import region_growing
        from mapfuse.geometry.neighbors import NeighborIndex

        c = self.config
        times = {}
        t0 = time.perf_counter()
        cloud, _ = PointCloud(cloud.points).drop_nonfinite()
        if c.voxel_size > 0 and len(cloud):
            cloud = voxel_grid(cloud, c.voxel_size)
        if len(cloud) > c.neighbors and c.min_neighbors > 0:
            index = NeighborIndex(cloud.points, _SEARCH_THREADS)
            _, d2 = index.knn(cloud.points, 2)
            # the UAV obstacle-map thesis's cloud resolution: mean NN distance
            resolution = float(np.sqrt(d2[:, 1]).mean())
            cloud = radius_outlier_removal(cloud, c.radius_factor * resolution, c.min_neighbors, index=index)
        t1 = time.perf_counter()
        times["filter_ms"] = 1e3 * (t1 - t0)
        if len(cloud) <= c.neighbors:
            raise InputError(f"{len(cloud)} points left after filtering (region growing needs more than "
                             f"{c.neighbors})")
        labels = region_growing(cloud, k=c.neighbors, smoothness_deg=c.smoothness_deg, curvature=c.curvature,
                                min_size=c.min_cluster_points, index=NeighborIndex(cloud.points, _SEARCH_THREADS))
        times["cluster_ms"] = 1e3 * (time.perf_counter() - t1)
        return cloud, labels, times

    def stereo_cloud(self, left: np.ndarray, right: np.ndarray, calib,
                     times: dict[str, float] | None = None) -> PointCloud:
        """Keyframe cloud from a stereo pair in the left camera frame (thesis 3.3.1-3.3.2): the steps
        of mapfuse.sensors.stereo_to_cloud, timed apart so that 'from disparity on' can be measured."""
        import cv2

        from mapfuse.sensors.stereo import SGBMConfig, disparity_band, disparity_to_cloud, rectify_pair, sgbm_disparity

        c = self.config
        cv2.setNumThreads(c.threads)
        t0 = time.perf_counter()
        l_r, r_r, Q, P1, R1 = rectify_pair(left, right, calib, c.scale, return_rotation=True)
        d0, nd = disparity_band(P1[0, 0], calib.baseline, c.min_depth, c.max_depth)
        sgbm = SGBMConfig(block_size=c.block_size, uniqueness_ratio=c.uniqueness_ratio, min_disparity=d0,
                          num_disparities=nd)
        disp = sgbm_disparity(l_r, r_r, sgbm)
        t1 = time.perf_counter()
        cloud = disparity_to_cloud(disp, Q, None, c.min_depth, c.max_depth, c.stripe, R_rect_left=R1)
        if times is not None:
            times["disparity_ms"] = 1e3 * (t1 - t0)
            times["cloud_ms"] = 1e3 * (time.perf_counter() - t1)
        return cloud

    # -- adding, removing, re-posing ---------------------------------------------------------------
    def add_stereo_keyframe(self, left: np.ndarray, right: np.ndarray, calib, T_world_cam: np.ndarray,
                            timestamp: float = 0.0) -> KeyframeOutcome:
        t0 = time.perf_counter()
        if not self._pose_ok(T_world_cam):
            return self._skip("invalid_pose", "pose has NaN/inf or is not a rigid transform")
        stereo_times: dict[str, float] = {}
        try:
            cloud = self.stereo_cloud(left, right, calib, stereo_times)
        except InputError as exc:
            if not any(m in str(exc) for m in _EMPTY_STEREO):
                raise  # unusable images or calibration: the caller's error, not a skippable keyframe
            return self._skip("empty_after_filtering", str(exc))
        out = self.add_keyframe(cloud, T_world_cam, timestamp)
        if out.status == "mapped":
            rest = out.timings_ms["total_ms"]
            out.timings_ms = {**stereo_times, **out.timings_ms}
            out.timings_ms["after_disparity_ms"] = stereo_times["cloud_ms"] + rest
            out.timings_ms["total_ms"] = 1e3 * (time.perf_counter() - t0)
        return out

    def add_keyframe(self, cloud: PointCloud | np.ndarray, T_world_kf: np.ndarray, timestamp: float = 0.0,
                     keyframe_id: int | None = None) -> KeyframeOutcome:
        """Cloud in the keyframe's own frame plus its pose T_world_kf: clusters, hulls, levels updated.
        Bad keyframes (non-finite pose, empty cloud, pose thousands of tiles away) are skipped and
        counted in ``skipped``; the returned outcome says why."""
        t0 = time.perf_counter()
        T = np.asarray(T_world_kf, float)
        refused = self._refuse_pose(T)
        if refused:
            return refused
        cloud = cloud if isinstance(cloud, PointCloud) else PointCloud(np.asarray(cloud, float).reshape(-1, 3))
        try:
            filtered, labels, times = self.clusters_of(cloud)
        except InputError as exc:
            return self._skip("empty_after_filtering", str(exc))
        t1 = time.perf_counter()
        hulls = cluster_hulls(filtered.points, labels, self.hull_stats)
        times["hull_ms"] = 1e3 * (time.perf_counter() - t1)
        kid = self._new_id(keyframe_id)
        kf = Keyframe(kid, float(timestamp), T.copy(), hulls)
        if self.keep_points:
            kf.clustered = PointCloud(filtered.points[labels >= 0], labels=labels[labels >= 0])
        self.keyframes[kid] = kf
        t2 = time.perf_counter()
        self._draw(kf)
        times["levels_ms"] = 1e3 * (time.perf_counter() - t2)
        times["total_ms"] = 1e3 * (time.perf_counter() - t0)
        out = KeyframeOutcome(kid, "mapped", clusters=int(labels.max() + 1) if len(labels) else 0,
                              polygons=len(kf.polygons), timings_ms=times)
        self.outcomes.append(out)
        return out

    def add_hulls(self, hulls: list[LocalHull], T_world_kf: np.ndarray, timestamp: float = 0.0,
                  keyframe_id: int | None = None) -> KeyframeOutcome:
        """Keyframe whose clusters were already hulled (re-use across maps, benches)."""
        T = np.asarray(T_world_kf, float)
        refused = self._refuse_pose(T)
        if refused:
            return refused
        kid = self._new_id(keyframe_id)
        kf = self.keyframes[kid] = Keyframe(kid, float(timestamp), T.copy(), list(hulls))
        t0 = time.perf_counter()
        self._draw(kf)
        out = KeyframeOutcome(kid, "mapped", clusters=len(hulls), polygons=len(kf.polygons),
                              timings_ms={"levels_ms": 1e3 * (time.perf_counter() - t0)})
        self.outcomes.append(out)
        return out

    def remove_keyframe(self, keyframe_id: int) -> None:
        """Take a keyframe's obstacles off the map (its hulls stay stored for a later rebuild)."""
        kf = self._keyframe(keyframe_id)
        for poly in kf.polygons:
            self.levels.remove(poly)
        kf.polygons = []
        kf.in_map = False

    def update_pose(self, keyframe_id: int, T_world_kf: np.ndarray) -> None:
        """A corrected pose: the keyframe's old polygons come off, new ones are drawn."""
        T = np.asarray(T_world_kf, float)
        if not self._pose_ok(T):
            raise InputError(f"keyframe {keyframe_id}: corrected pose has NaN/inf or is not rigid")
        kf = self._keyframe(keyframe_id)
        self.remove_keyframe(keyframe_id)
        kf.T_world_kf = T.copy()
        self._draw(kf)

    def rebuild_local(self, poses: dict[int, np.ndarray] | None = None, centre: np.ndarray | None = None,
                      radius: float | None = None) -> list[int]:
        """Loop closure (thesis 3.3.8): the map is cleared and rebuilt only from the keyframes whose
        (corrected) positions lie within ``radius`` (map plane) of ``centre`` (default: the newest
        keyframe). Returns the ids re-added; the others stay stored, off the map."""
        radius = self.config.rebuild_radius if radius is None else float(radius)
        if not radius > 0:
            raise InputError(f"rebuild radius must be positive, got {radius}")
        corrected = {}
        for kid, T in (poses or {}).items():  # all checked before the map changes
            T = np.asarray(T, float)
            if not self._pose_ok(T):
                raise InputError(f"keyframe {kid}: corrected pose has NaN/inf or is not rigid")
            corrected[self._keyframe(kid).id] = T.copy()
        for kid, T in corrected.items():
            self.keyframes[kid].T_world_kf = T
        if not self.keyframes:
            return []
        newest = max(self.keyframes)
        c = self.keyframes[newest].position if centre is None else np.asarray(centre, float)
        self.levels.clear()
        kept = []
        for kf in self.keyframes.values():
            kf.polygons, kf.in_map = [], False
            d = (self.R_map_world @ (kf.position - c))[:2]
            if np.hypot(*d) <= radius:
                self._draw(kf)
                kept.append(kf.id)
        return kept

    def rebuild_all(self, poses: dict[int, np.ndarray] | None = None) -> None:
        self.rebuild_local(poses, radius=np.inf)

    # -- queries (see mapfuse.maps.query for the planner API) --------------------------------------
    def to_map(self, points_world: np.ndarray) -> np.ndarray:
        return np.asarray(points_world, float).reshape(-1, 3) @ self.R_map_world.T

    def level_numbers(self) -> list[int]:
        return sorted(self.levels.levels)

    def polygons(self, level: int | None = None) -> list[FlatPolygon]:
        out = [p for kf in self.keyframes.values() if kf.in_map for p in kf.polygons]
        if level is None:
            return out
        return [p for p in out if p.levels[0] <= level <= p.levels[1]]

    def metrics(self) -> dict:
        mapped = [o for o in self.outcomes if o.status == "mapped"]

        def stat(key):
            v = np.array([o.timings_ms[key] for o in mapped if key in o.timings_ms])
            if not len(v):
                return None
            return {"mean": float(v.mean()), "median": float(np.median(v)), "max": float(v.max())}

        levels = {}
        for k in self.level_numbers():
            lo, hi = self.levels.level_range(k)
            levels[str(k)] = {"altitude_min": lo, "altitude_max": hi, "tiles": len(self.levels.levels[k]),
                              "polygons": len(self.polygons(k))}
        return {
            "keyframes": {"given": len(self.outcomes), "mapped": len(mapped), "in_map": sum(kf.in_map for kf in
                          self.keyframes.values()), "skipped": dict(self.skipped)},
            "clusters": self.hull_stats.hulls + self.hull_stats.too_few_points,
            "hulls": self.hull_stats.hulls,
            "degenerate_clusters": {"too_few_points": self.hull_stats.too_few_points,
                                    "flat_fallbacks": self.hull_stats.flat_fallbacks},
            "polygons": len(self.polygons()),
            "polygons_skipped": {"too_many_tiles": self.levels.skips.too_many_tiles,
                                 "too_many_levels": self.levels.skips.too_many_levels},
            "levels": {"count": len(levels), "spacing": self.config.level_spacing,
                       "reference_altitude": self.config.reference_altitude, "per_level": levels},
            "tiles": {"level_tiles": self.levels.tile_count(), "explored": len(self.levels.explored),
                      "resolution_px_per_m": self.grid.resolution, "size_px": self.grid.size,
                      "memory_bytes": self.levels.memory_bytes()},
            "time_per_keyframe_ms": {k: stat(k) for k in ("disparity_ms", "cloud_ms", "filter_ms", "cluster_ms",
                                                          "hull_ms", "levels_ms", "after_disparity_ms", "total_ms")},
        }

    # -- internals -----------------------------------------------------------------------------------
    def _draw(self, kf: Keyframe) -> None:
        inflate = self.config.inflate_px / self.grid.resolution
        R = kf.T_world_kf[:3, :3]
        t = kf.T_world_kf[:3, 3]
        self.levels.explore((self.R_map_world @ t)[:2])
        kf.polygons = []
        for ci, h in enumerate(kf.hulls):
            poly = flatten(h.vertices @ R.T + t, self.R_map_world, inflate)
            if poly is None:
                continue
            poly.cluster, poly.keyframe = ci, kf.id
            if self.levels.add(poly):
                kf.polygons.append(poly)
        kf.in_map = True

    def _pose_ok(self, T: np.ndarray) -> bool:
        T = np.asarray(T, float)
        return T.shape == (4, 4) and bool(np.all(np.isfinite(T))) and tf.is_valid_transform(T, tol=1e-4)

    def _refuse_pose(self, T: np.ndarray) -> KeyframeOutcome | None:
        """A skip (counted) for a non-finite pose or one thousands of tiles from the explored map."""
        if not self._pose_ok(T):
            return self._skip("invalid_pose", "pose has NaN/inf or is not a rigid transform")
        key = tuple(int(v) for v in self.grid.key_of((self.R_map_world @ T[:3, 3])[:2].reshape(1, 2))[0])
        dist = self.levels.distance_outside(key)
        if np.isfinite(dist) and dist > self.config.max_tile_jump:
            return self._skip("pose_far_outside_tiles", f"keyframe at tile {key} is {dist:.0f} tiles outside the "
                              f"explored map (max_tile_jump {self.config.max_tile_jump})")
        return None

    def _skip(self, reason: str, message: str) -> KeyframeOutcome:
        self.skipped[reason] += 1
        log.warning("keyframe skipped (%s): %s", reason, message)
        out = KeyframeOutcome(None, "skipped", reason=f"{reason}: {message}")
        self.outcomes.append(out)
        return out

    def _new_id(self, keyframe_id: int | None) -> int:
        if keyframe_id is None:
            keyframe_id = self._next_id
        if keyframe_id in self.keyframes:
            raise InputError(f"keyframe id {keyframe_id} already in the map")
        self._next_id = max(self._next_id, int(keyframe_id) + 1)
        return int(keyframe_id)

    def _keyframe(self, keyframe_id: int) -> Keyframe:
        try:
            return self.keyframes[keyframe_id]
        except KeyError:
            raise InputError(f"no keyframe with id {keyframe_id} in the map") from None
