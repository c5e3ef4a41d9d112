"""The panoramic-camera thesis's filter chain for an RGB-D rig, frame by frame (its Figs. 3.8-3.13):

depth image -> range limit, median decimation, 4-pass edge-preserving EMA (the camera's intrinsic filters)
-> back-projection -> per-camera pass-through box (x limit from Eq. 3.2) -> merged into the rig frame by each
camera's extrinsic -> voxel -> radius outlier removal -> the closest N points -> temporal union with the previous
frame's P_prior moved by T_delta -> plane fitting seeded by the prior's plane labels -> P_filt (no ground: what
SLAM gets) and P_prior (fitted planes with the ground: the next frame's prior).

The rig is described in YAML (cameras with intrinsics, depth scale, image globs and T_rig_camera; the rig's
poses); the chain's settings are :class:`RigPipelineConfig` (``preset: thesis`` gives the thesis's values).
"""

from __future__ import annotations

import glob
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
from pydantic import Field

from mapfuse.core import transforms as tf
from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import FileFormatError, InputError
from mapfuse.core.trajectory import Trajectory
from mapfuse.core.typed_config import Bool, Int, NonNeg, Num, Pos, typed_config


@typed_config
class RigPipelineConfig:
    """Every threshold of the chain; defaults are the panoramic-camera thesis's (section 3.3.3) except the
    pass-through box, which depends on the rig (``preset: thesis`` sets the thesis's)."""

    # camera intrinsic filters (3.3.3.1): range limit (the D455's recommended range), median decimation
    # kernel / stride, spatial edge-preserving EMA (magnitude = passes, alpha, delta in depth units: mm)
    max_range_m: Pos = 8.0
    decimation_kernel: Int = Field(3, ge=1)
    decimation_stride: Int = Field(3, ge=1)
    spatial_magnitude: Int = Field(3, ge=0)
    spatial_alpha: Pos = Field(0.5, le=1)
    spatial_delta: Pos = 20.0
    # per-camera pass-through box in the camera frame (3.3.3.2); x_max None: Eq. 3.2, z_max tan(FoV_x / 2)
    pass_through: Bool = False
    x_max_m: Optional[Pos] = None
    y_min_m: Num = -1.0
    y_max_m: Num = 3.0
    z_min_m: NonNeg = 0.5
    z_max_m: Pos = 6.0
    # merged cloud (3.3.3.2): voxel, radius outliers (>= 10 neighbours within 0.1 m), the closest 15,000
    voxel_m: Pos = 0.05
    outlier_radius_m: Pos = 0.1
    outlier_min_neighbors: Int = Field(10, ge=0)
    max_points: Int = Field(15_000, ge=1)
    # temporal averaging (3.3.3.3): match distance below the planes' inlier tolerance, weight of the new point
    temporal: Bool = True
    temporal_match_m: Pos = 0.02
    temporal_new_weight: float = Field(0.5, ge=0, le=1)
    # plane fitting (3.3.3.4, Alg. 2-3) and the ground split (Fig. 3.13); up in the rig frame (camera: -y)
    plane_k: Int = Field(12, ge=3)
    plane_delta: Pos = 0.01
    plane_angle_deg: Pos = Field(10.0, lt=90)
    plane_min_points: Int = Field(50, ge=3)
    up: tuple[Num, Num, Num] = (0.0, -1.0, 0.0)
    ground_tilt_deg: Pos = Field(10.0, lt=90)
    ground_tolerance_m: Pos = 0.1
    # the map written beside the frames: every frame's P_filt in the world frame on this voxel
    map_voxel_m: Pos = 0.05

    def to_dict(self) -> dict:
        return asdict(self)


PRESETS = {"thesis": {"pass_through": True}}  # the box of its Eq. 3.3: x from Eq. 3.2, y -1..3, z 0.5..6


@dataclass
class Camera:
    name: str
    K: np.ndarray
    depth_files: list[str]
    color_files: list[str] | None
    depth_scale: float
    T_rig_camera: np.ndarray
    width: int = 0


@dataclass
class Rig:
    cameras: list[Camera]
    poses: Trajectory  # T_world_rig per frame
    source: str


@dataclass
class FrameResult:
    p_filt: PointCloud
    p_prior: PointCloud
    stages: dict = field(default_factory=dict)  # stage -> points after it
    seconds: float = 0.0


def _matrix(value, what: str, shape: tuple[int, int]) -> np.ndarray:
    try:
        m = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{what}: expected a {shape[0]}x{shape[1]} matrix of numbers") from None
    if m.shape != shape or not np.all(np.isfinite(m)):
        raise InputError(f"{what}: expected a finite {shape[0]}x{shape[1]} matrix, got shape {m.shape}")
    return m


def read_rig(path: str | Path) -> tuple[Rig, dict]:
    """The rig YAML: ``cameras`` (name, ``depth`` glob, optional ``color`` glob, ``K`` [fx, fy, cx, cy] or 3x3,
    ``depth_scale`` units per metre, optional ``T_rig_camera`` 4x4), ``poses`` (file) with ``poses_format``
    (tum, kitti, or xyzquat: 'tx ty tz qx qy qz qw' per line, frame index as time) and an optional ``config``
    mapping (RigPipelineConfig keys). Relative paths are relative to the YAML file."""
    from mapfuse.io import read_trajectory
    from mapfuse.io.safe_yaml import load_yaml_file

    path = Path(path)
    data = load_yaml_file(path)
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a mapping with 'cameras' and 'poses'")
    unknown = set(data) - {"cameras", "poses", "poses_format", "config"}
    if unknown:
        raise InputError(f"{path}: unknown key {sorted(unknown)[0]!r} (cameras, poses, poses_format, config)")
    base = path.parent
    cams = data.get("cameras")
    if not isinstance(cams, list) or not cams:
        raise InputError(f"{path}: 'cameras' must be a non-empty list")
    cameras = []
    for i, c in enumerate(cams):
        where = f"{path}: cameras[{i}]"
        if not isinstance(c, dict) or "depth" not in c or "K" not in c:
            raise InputError(f"{where}: needs at least 'depth' (glob) and 'K'")
        k = np.array(c["K"], dtype=float) if not isinstance(c["K"], str) else None
        if k is None or k.shape not in ((4,), (3, 3)):
            raise InputError(f"{where}: K must be [fx, fy, cx, cy] or a 3x3 matrix")
        K = k if k.shape == (3, 3) else np.array([[k[0], 0, k[2]], [0, k[1], k[3]], [0, 0, 1.0]])
        depth_files = sorted(glob.glob(str(base / c["depth"])))
        if not depth_files:
            raise InputError(f"{where}: no depth image matches {c['depth']!r}")
        color_files = sorted(glob.glob(str(base / c["color"]))) if c.get("color") else None
        if color_files is not None and len(color_files) != len(depth_files):
            raise InputError(f"{where}: {len(color_files)} colour and {len(depth_files)} depth images")
        T = _matrix(c.get("T_rig_camera", np.eye(4)), f"{where}: T_rig_camera", (4, 4))
        if not tf.is_valid_transform(T):
            raise InputError(f"{where}: T_rig_camera is not a rigid transform")
        scale = float(c.get("depth_scale", 1000.0))
        if not np.isfinite(scale) or scale <= 0:
            raise InputError(f"{where}: depth_scale must be positive, got {scale}")
        cameras.append(Camera(str(c.get("name", f"camera{i}")), K, depth_files, color_files, scale, T))
    n = len(cameras[0].depth_files)
    if any(len(c.depth_files) != n for c in cameras):
        raise InputError(f"{path}: the cameras have different numbers of depth images")
    if "poses" not in data:
        raise InputError(f"{path}: 'poses' (T_world_rig per frame) is required")
    fmt = data.get("poses_format", "tum")
    pose_file = base / str(data["poses"])
    if fmt == "xyzquat":
        poses = _read_xyzquat(pose_file)
    elif fmt in ("tum", "kitti"):
        poses = read_trajectory(pose_file, fmt)
    else:
        raise InputError(f"{path}: poses_format must be tum, kitti or xyzquat, got {fmt!r}")
    if len(poses) != n:
        raise InputError(f"{path}: {len(poses)} poses for {n} frames")
    config = data.get("config") or {}
    if not isinstance(config, dict):
        raise InputError(f"{path}: 'config' must be a mapping of RigPipelineConfig keys")
    return Rig(cameras, poses, str(path)), config


def _read_xyzquat(path: Path) -> Trajectory:
    from mapfuse.io.safe_yaml import read_text_file

    rows = [ln.split() for ln in read_text_file(path, "poses").splitlines() if ln.strip() and not ln.startswith("#")]
    try:
        v = np.array(rows, dtype=float)
    except ValueError:
        raise FileFormatError(f"{path}: expected 'tx ty tz qx qy qz qw' per line") from None
    if v.ndim != 2 or v.shape[1] != 7 or not np.all(np.isfinite(v)):
        raise FileFormatError(f"{path}: expected 7 finite numbers per line (tx ty tz qx qy qz qw)")
    norms = np.linalg.norm(v[:, 3:], axis=1)
    if np.any(np.abs(norms - 1) > 1e-3):
        raise FileFormatError(f"{path}: quaternion {int(np.argmax(np.abs(norms - 1)))} is not of unit length")
    poses = np.tile(np.eye(4), (len(v), 1, 1))
    for i, row in enumerate(v):
        poses[i, :3, :3] = tf.quat_to_matrix(row[3:] / np.linalg.norm(row[3:]), "xyzw")
        poses[i, :3, 3] = row[:3]
    return Trajectory(np.arange(len(v), dtype=float), poses)


def make_config(preset: str | None, overrides: dict, source: str = "config") -> RigPipelineConfig:
    if preset and preset not in PRESETS:
        raise InputError(f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
    data = dict(PRESETS[preset]) if preset else {}
    data.update(overrides)
    try:
        return RigPipelineConfig(**data)
    except InputError as exc:
        raise InputError(f"{source}: {exc}") from None
    except TypeError as exc:
        raise InputError(f"{source}: {exc}") from None


def camera_cloud(cam: Camera, frame: int, cfg: RigPipelineConfig) -> PointCloud:
    """One camera's frame through the intrinsic filters and its pass-through box, in the rig frame."""
    import cv2

    from mapfuse.filters.depth import decimate_depth, depth_range, spatial_edge_preserving
    from mapfuse.sensors.depth import depth_to_cloud

    depth = cv2.imread(cam.depth_files[frame], cv2.IMREAD_UNCHANGED)
    if depth is None or depth.ndim != 2:
        raise FileFormatError(f"{cam.depth_files[frame]}: not a single-channel depth image")
    h, w = depth.shape
    d = depth_range(depth.astype(np.float64), 0.0, cfg.max_range_m * cam.depth_scale)
    d = decimate_depth(d, cfg.decimation_kernel, cfg.decimation_stride)
    if cfg.spatial_magnitude:
        d = spatial_edge_preserving(d, cfg.spatial_alpha, cfg.spatial_delta, cfg.spatial_magnitude)
    # decimation shrinks the image: the intrinsics shrink with it (pixel centres of the kernel's blocks)
    s = w / d.shape[1]
    K = cam.K.copy()
    K[0, 0] /= s
    K[1, 1] /= h / d.shape[0]
    K[0, 2] = (K[0, 2] + 0.5) / s - 0.5
    K[1, 2] = (K[1, 2] + 0.5) / (h / d.shape[0]) - 0.5
    color = None
    if cam.color_files:
        img = cv2.imread(cam.color_files[frame], cv2.IMREAD_COLOR)
        if img is None:
            raise FileFormatError(f"{cam.color_files[frame]}: cannot read the colour image")
        color = cv2.resize(img, (d.shape[1], d.shape[0]), interpolation=cv2.INTER_AREA)[:, :, ::-1]
    cloud = depth_to_cloud(d, K, cam.depth_scale, color=color, max_depth=cfg.max_range_m)
    if cfg.pass_through:
        x_max = cfg.x_max_m if cfg.x_max_m is not None else cfg.z_max_m * w / (2.0 * cam.K[0, 0])  # Eq. 3.2
        p = cloud.points
        keep = (np.abs(p[:, 0]) <= x_max) & (p[:, 1] >= cfg.y_min_m) & (p[:, 1] <= cfg.y_max_m) & \
            (p[:, 2] >= cfg.z_min_m) & (p[:, 2] <= cfg.z_max_m)
        cloud = cloud.select(keep)
    return cloud.transformed(cam.T_rig_camera)


class RigPipeline:
    """Frame after frame: call :meth:`frame` in order; the previous P_prior is kept for the temporal filter."""

    def __init__(self, rig: Rig, config: RigPipelineConfig | None = None) -> None:
        self.rig, self.cfg = rig, config or RigPipelineConfig()
        self.prior: PointCloud | None = None
        self.prior_pose: np.ndarray | None = None

    def frame(self, i: int) -> FrameResult:
        from mapfuse.filters.grid import keep_closest, voxel_grid
        from mapfuse.filters.outliers import radius_outlier_removal
        from mapfuse.filters.planes import plane_fitting, split_ground
        from mapfuse.filters.temporal import temporal_union

        cfg, t0, stages = self.cfg, time.perf_counter(), {}
        clouds = [camera_cloud(c, i, cfg) for c in self.rig.cameras]
        merged = PointCloud.concatenate(clouds) if len(clouds) > 1 else clouds[0]
        stages["merged"] = len(merged)
        cloud = voxel_grid(merged, cfg.voxel_m)
        stages["voxel"] = len(cloud)
        cloud = radius_outlier_removal(cloud, cfg.outlier_radius_m, cfg.outlier_min_neighbors)
        stages["radius_outliers"] = len(cloud)
        cloud = keep_closest(cloud, cfg.max_points)
        stages["closest"] = len(cloud)
        if len(cloud) <= cfg.plane_k:
            raise InputError(f"frame {i}: {len(cloud)} points left after the filters; nothing to fit planes to")
        pose = self.rig.poses.poses[i]
        if cfg.temporal and self.prior is not None:
            T_delta = tf.invert(pose) @ self.prior_pose  # the previous rig frame into this one
            cloud = temporal_union(cloud, self.prior, T_delta, cfg.temporal_match_m, cfg.temporal_new_weight)
            stages["temporal"] = len(cloud)
        prior_labels = cloud.labels if cloud.labels is not None else None
        planes = plane_fitting(cloud, k=cfg.plane_k, delta=cfg.plane_delta, angle_deg=cfg.plane_angle_deg,
                               min_points=cfg.plane_min_points, sensor_origin=np.zeros(3), prior_labels=prior_labels)
        p_filt, p_prior = split_ground(planes, cfg.up, cfg.ground_tilt_deg, cfg.ground_tolerance_m)
        stages["planes"] = int(len(planes.planes))
        stages["p_filt"], stages["p_prior"] = len(p_filt), len(p_prior)
        self.prior, self.prior_pose = p_prior, pose
        return FrameResult(p_filt, p_prior, stages, time.perf_counter() - t0)


__all__ = ["PRESETS", "Rig", "RigPipeline", "RigPipelineConfig", "camera_cloud", "make_config", "read_rig"]
