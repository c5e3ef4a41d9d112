"""Typed configuration of the mapping pipeline: every threshold lives here, with why it has its value."""

from __future__ import annotations

from dataclasses import MISSING, asdict, field, fields, is_dataclass
from typing import Optional

from mapfuse.core.errors import InputError
from mapfuse.core.typed_config import Bool, Int, Num, typed_config
from mapfuse.mapping.planar.config import Loop2DConfig, MapQualityConfig, Odometry2DConfig
from mapfuse.mapping.scan3d.config import Loop3DConfig, Odometry3DConfig, PoseGraph3DConfig
from mapfuse.mapping.sources.config import Projection2DConfig, RGBDConfig, Scans3DConfig, Stereo3DConfig


@typed_config
class PoseGraphConfig:
    max_iterations: Int = 100
    relative_error_tol: Num = 1e-8
    absolute_error_tol: Num = 1e-8
    # scan-to-map covariances say ~1 mm per scan; the log's drift (1 m over its long relations) says
    # the odometry is far less certain, and loops can only pull when the chain is weighted honestly
    odometry_sigma_floor_m: Num = 0.005
    odometry_sigma_floor_rad: Num = 0.002
    # the log's wheel odometry as a second factor on each scan increment, fused with the scan match by
    # information: locally its translation is good (the Freiburg relations are built on it), its yaw is not
    # (0.86 deg vs 0.35 deg for scan matching on ACES's short relations), hence the loose yaw sigma
    wheel_odometry: Bool = True
    wheel_sigma_floor_m: Num = 0.002
    wheel_sigma_per_m: Num = 0.02
    wheel_sigma_floor_rad: Num = 0.01
    wheel_sigma_rad_per_rad: Num = 0.2
    # the wheels' noise measured on the log itself against the scan matcher (mapper2d.measured_wheel_floors);
    # the measured floors replace the ones above where larger. Yaw: over windows of wheel_noise_window_scans
    # (a bias counts as well as noise). Measured yaw per scan with the defaults: aces 0.15 deg and fr-clinic
    # 0.12 deg (the 0.57 deg floor stays), fr079 0.9, intel 1.4 (a yaw bias: 28 rad over the log), mit-csail
    # 1.9. Translation per scan, only where the odometry is a lagging copy (FLASER / ROBOTLASER without ODOM
    # messages at the scan stamps): mit-csail 11 mm floor (the model says 2 mm): its map conflict fraction
    # 0.104 with the configured floors, 0.065 with the measured ones or without wheel factors
    wheel_noise_from_log: Bool = True
    wheel_noise_min_step_m: Num = 0.01  # scans that move less say nothing about the translation noise
    wheel_noise_window_scans: Int = 50  # 4-10 s of these logs: long enough for a bias to show
    # a wheel increment whose wheels contradict the scan matcher is left out of its edge (the scan match
    # alone): the motion over wheel_gate_window_scans increments each side, by scans and by wheels, further
    # apart than wheel_gate_sigmas (Mahalanobis, both chains' covariances summed). fr079's wheels count forward
    # while the scan matcher (its chain consistent: 0.014 conflict fraction in its worst 400-scan stretch)
    # sees the robot back up 0.1 m a scan, 20-40 sigma. Over a window the scan matcher's one-scan jitter
    # cancels, which a one-increment test misses (ACES, Intel: +0.13 m then +0.04 m where the wheels say
    # +0.07 twice: 10-16 sigma); one increment at 10 sigma gated 39 of ACES's edges (relations 0.0344 ->
    # 0.0349 m). On the first 2,000 scans of each log, gated over +-2 scans at 10 / 20 / 30 sigma: aces 0/0/0,
    # fr-clinic 0/0/0, intel 3/1/0, mit-csail 23/5/1, fr079 146/111/75, and fr079's worst 400-scan stretch of
    # the fused chain (0.160 ungated) 0.017 / 0.020 / 0.108. At 10 sigma the whole Intel log gated 17 and its
    # stretch 10752-11271 broke (map quality 0.041 / 0.549); at 20: 0.0105 / 0.045. The increment itself must
    # also lie beyond half the gate: a window holding a recovered scan's jump gated two good ACES increments
    # (scans 2943, 2948 of the first 3,000: the localisation test's map moved, 8 -> 11 cm median); with it,
    # on the first 2,000 scans: aces 0, fr-clinic 0, intel 0, mit-csail 5, fr079 91 (worst stretch 0.037)
    wheel_gate_sigmas: Num = 20.0
    wheel_gate_window_scans: Int = 2


@typed_config
class MapConfig:
    odometry2d: Odometry2DConfig = field(default_factory=Odometry2DConfig)
    loops2d: Loop2DConfig = field(default_factory=Loop2DConfig)
    posegraph: PoseGraphConfig = field(default_factory=PoseGraphConfig)
    quality2d: MapQualityConfig = field(default_factory=MapQualityConfig)
    map_voxel: Num = 0.05  # m, voxel of the written map
    # 3D scan sequences (mapping/scan3d/config.py); map_voxel3d None: the odometry's voxel
    odometry3d: Odometry3DConfig = field(default_factory=Odometry3DConfig)
    loops3d: Loop3DConfig = field(default_factory=Loop3DConfig)
    rgbd: RGBDConfig = field(default_factory=RGBDConfig)
    posegraph3d: PoseGraph3DConfig = field(default_factory=PoseGraph3DConfig)
    map_voxel3d: Optional[Num] = None
    scans3d: Scans3DConfig = field(default_factory=Scans3DConfig)
    stereo3d: Stereo3DConfig = field(default_factory=Stereo3DConfig)
    # 3D scans or camera clouds as 2D scans for the 2D mapper (`mapfuse map --as-2d`)
    projection2d: Projection2DConfig = field(default_factory=Projection2DConfig)


def to_dict(cfg) -> dict:
    return asdict(cfg)


def from_dict(cls, data: dict | None):
    """Build a config dataclass from nested dicts: an unknown key is an error that names it, and the values
    are validated (types, as the `mapping` branch of the pydantic tree in mapfuse.config does)."""
    from pydantic import TypeAdapter, ValidationError

    from mapfuse.core.typed_config import error_line

    obj = _from_dict(cls, data)
    try:
        return TypeAdapter(cls).validate_python(asdict(obj))
    except ValidationError as exc:
        raise InputError(error_line(exc, cls.__name__)) from None


def _from_dict(cls, data: dict | None):
    data = data or {}
    if not isinstance(data, dict):
        raise InputError(f"config for {cls.__name__} must be a mapping")
    known = {f.name: f for f in fields(cls)}
    kwargs = {}
    for k, v in data.items():
        if k not in known:
            raise InputError(f"unknown config key {k!r} for {cls.__name__}; known: {', '.join(known)}")
        default = known[k].default_factory() if known[k].default_factory is not MISSING else None
        if is_dataclass(default):
            kwargs[k] = _from_dict(type(default), v)
        else:
            kwargs[k] = v
    return cls(**kwargs)
