"""The main job: register a moving robot's map to a geo-referenced map and geo-reference its trajectory.

``T_reference_moving`` (a similarity) maps moving-frame points into the reference frame. The trajectory
of the moving robot is carried by the same transform; with a ground truth, its error is reported before
("uncorrected": placed by the initial guess, identity without one) and after the correction.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from pydantic import Field

from mapfuse.core import transforms as tf
from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import InputError, RegistrationError
from mapfuse.core.trajectory import Trajectory
from mapfuse.eval.association import associate
from mapfuse.eval.metrics import error_stats
from mapfuse.io.jsonable import jsonable
from mapfuse.core.typed_config import Bool, Fraction, Int, Pos, config_from_dict, typed_config
from mapfuse.registration.config import FineConfig, GlobalConfig, Method
from mapfuse.registration.global_search import rms_radius
from mapfuse.registration.pipeline import PipelineResult, register_coarse_to_fine

log = logging.getLogger(__name__)

ROBOT_REFERENCE, ROBOT_MOVING = 0, 1


@typed_config
class GeorefConfig:
    with_scale: Bool = True
    fine_method: Method = "gicp"  # fine_config.method, when given, must agree with it
    units_per_metre: Pos = 1.0  # reference units per metre (e.g. 3.28084 for feet)
    max_dt: Pos = 0.02  # ground-truth association: stamps within this of a ground-truth sample span
    up_axis: Int = Field(2, ge=0, le=2)  # reference frame axis that points up (horizontal phase detection)
    horizontal_phase_tolerance_m: Pos = 0.15  # |height - cruise height| below this counts as horizontal
    min_fitness: Fraction = 0.2
    global_config: dict = field(default_factory=dict)  # GlobalConfig keys
    fine_config: dict = field(default_factory=dict)  # FineConfig keys

    def __post_init__(self):
        # nested keys are checked now, not after the global stage has run for minutes
        config_from_dict(GlobalConfig, self.global_config, "GeorefConfig.global_config")
        fine = config_from_dict(FineConfig, self.fine_config, "GeorefConfig.fine_config")
        if "method" in self.fine_config and self.fine_method != "gicp" and fine.method != self.fine_method:
            raise InputError(f"GeorefConfig: fine_method {self.fine_method!r} and fine_config.method "
                             f"{fine.method!r} disagree; set one of them")

    def fine(self) -> FineConfig:
        """The fine stage's config: fine_config, its method from fine_config.method or fine_method."""
        data = dict(self.fine_config)
        data.setdefault("method", self.fine_method)
        return config_from_dict(FineConfig, data, "GeorefConfig.fine_config")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class GeorefResult:
    T_reference_moving: np.ndarray
    scale: float
    registration: PipelineResult
    trajectory: Trajectory  # geo-referenced
    trajectory_uncorrected: Trajectory
    moving_georeferenced: PointCloud
    metrics: dict
    config: GeorefConfig
    # where the "uncorrected" trajectory is placed: the user's guess; without one, its first matched pose put on
    # the ground truth's (a raw SLAM frame compared with geo coordinates would be a number that means nothing);
    # identity when neither is given
    T_initial: np.ndarray
    uncorrected_basis: str = "initial guess"


def first_pose_alignment(ground_truth: Trajectory, trajectory: Trajectory, max_dt: float) -> np.ndarray:
    """T with T @ trajectory's first matched pose == the ground truth there (rigid, scale 1): the trajectory as
    dead reckoning from a known start, the baseline a geo-referencing without a guess is measured against."""
    a = associate(ground_truth, trajectory, "interpolate", max_dt)
    return a.reference.poses[0] @ tf.invert(a.estimate.poses[0])


def check_planarity(cloud: PointCloud, name: str, ratio: float = 1e-4) -> None:
    """Refuse a cloud whose points lie on one plane or line: no registration can fix all six DoF."""
    c = cloud.points - cloud.points.mean(axis=0)
    w = np.linalg.eigvalsh(c.T @ c / len(c))
    if w[-1] <= 0 or w[1] / w[-1] < ratio:
        raise InputError(f"{name} map is (nearly) a line: registration would be unconstrained")
    if w[0] / w[-1] < ratio:
        raise InputError(f"{name} map is (nearly) a single plane: registration would leave directions unconstrained")


def check_trajectory_in_map(trajectory: Trajectory, cloud: PointCloud, name: str) -> None:
    """A trajectory expressed in another frame than its map lies far away from the map."""
    c = cloud.points.mean(axis=0)
    radius = rms_radius(cloud.points)
    far = np.linalg.norm(trajectory.positions - c, axis=1) > 5.0 * radius + 1e-9
    if far.mean() > 0.5:
        raise InputError(f"{name} trajectory lies outside its map ({far.mean():.0%} of poses beyond 5 map radii): "
                         "the trajectory and the map are not in the same frame")


def horizontal_phase(heights: np.ndarray, tolerance: float) -> np.ndarray:
    """Mask of poses at cruise height (median height +- tolerance): excludes take-off and landing."""
    return np.abs(heights - np.median(heights)) <= tolerance


def trajectory_errors(ground_truth: Trajectory, estimate: Trajectory, cfg: GeorefConfig) -> dict:
    """MAE/RMSE over all matched poses and over the horizontal phase, in metres, no alignment."""
    a = associate(ground_truth, estimate, "interpolate", cfg.max_dt)
    diff = (a.reference.positions - a.estimate.positions) / cfg.units_per_metre
    e = np.linalg.norm(diff, axis=1)
    heights = a.reference.positions[:, cfg.up_axis] / cfg.units_per_metre
    phase = horizontal_phase(heights, cfg.horizontal_phase_tolerance_m)
    allst, hst = error_stats(e), error_stats(e[phase]) if phase.any() else None
    out = {"mae_m": allst["mae_m"], "rmse_m": allst["rmse_m"], "max_m": allst["max_m"],
           "matched_poses": a.matched, "horizontal_phase_poses": int(phase.sum())}
    if hst:
        out.update(mae_horizontal_m=hst["mae_m"], rmse_horizontal_m=hst["rmse_m"])
    else:
        out.update(mae_horizontal_m=None, rmse_horizontal_m=None)
    return out


def georeference(reference: PointCloud, moving: PointCloud, trajectory: Trajectory,
                 ground_truth: Trajectory | None = None, init: np.ndarray | None = None,
                 config: GeorefConfig | None = None) -> GeorefResult:
    cfg = config or GeorefConfig()
    if not (np.isfinite(cfg.units_per_metre) and cfg.units_per_metre > 0):  # NaN fails every comparison
        raise InputError(f"units_per_metre must be positive, got {cfg.units_per_metre}")
    t0 = time.perf_counter()
    check_planarity(reference, "reference")
    check_planarity(moving, "moving")
    check_trajectory_in_map(trajectory, moving, "moving")
    if ground_truth is not None:  # fail before the expensive work when the stamps cannot match
        associate(ground_truth, trajectory, "interpolate", cfg.max_dt)
    gcfg = config_from_dict(GlobalConfig, cfg.global_config, "GeorefConfig.global_config")
    fcfg = cfg.fine()
    reg = register_coarse_to_fine(moving, reference, init=init, with_scale=cfg.with_scale, global_config=gcfg,
                                  fine_config=fcfg, min_fitness=cfg.min_fitness,
                                  source_positions=trajectory.positions, up_axis=cfg.up_axis)
    if not reg.trustworthy:
        raise RegistrationError(f"registration unreliable: {reg.reason}")
    T = reg.T_target_source
    basis = "initial guess"
    if init is not None:
        T_initial = np.asarray(init, float)
    elif ground_truth is not None:
        T_initial, basis = first_pose_alignment(ground_truth, trajectory, cfg.max_dt), "first pose"
    else:
        T_initial = np.eye(4)
    corrected = trajectory.transformed(T)
    uncorrected = trajectory.transformed(T_initial)
    moved = moving.transformed(T)
    t_reg = time.perf_counter() - t0
    metrics = {
        "T_reference_moving": T,
        "scale": reg.scale,
        "registration": {
            "fitness": reg.fine_result.fitness,
            "inlier_rmse": reg.fine_result.inlier_rmse / cfg.units_per_metre,
            "inlier_rmse_units": reg.fine_result.inlier_rmse,
            "consensus": reg.global_result.consensus if reg.global_result else None,
            "global_fitness": reg.global_result.fitness if reg.global_result else None,
            "global_coverage": reg.global_result.coverage if reg.global_result else None,
            "chosen_start": reg.chosen,
            "fine_method": reg.fine_result.method,
            "converged": reg.fine_result.converged,
            "covariance": reg.fine_result.covariance,
            "covariance_order": reg.fine_result.covariance_order,
            # about the moving map's centroid: a rotation's uncertainty is not a lever arm to a far origin
            "covariance_about": "source_centroid",
            "covariance_point": reg.fine_result.covariance_point,
            "std_rotation_deg": reg.fine_result.standard_deviations["rotation_deg"],
            "std_translation_m": reg.fine_result.standard_deviations["translation_m"] / cfg.units_per_metre,
            "derived": reg.derived,
        },
        "time_per_stage_s": dict(reg.time_per_stage_s),
        "points": {"reference": len(reference), "moving": len(moving)},
        "units_per_metre": cfg.units_per_metre,
    }
    if ground_truth is not None:
        t1 = time.perf_counter()
        unc = trajectory_errors(ground_truth, uncorrected, cfg)
        cor = trajectory_errors(ground_truth, corrected, cfg)
        metrics["trajectory"] = {
            "uncorrected": unc,
            "corrected": cor,
            "improvement": unc["rmse_m"] / max(cor["rmse_m"], 1e-12),
            "uncorrected_basis": ("the initial guess" if basis == "initial guess" else
                                  "no guess: the trajectory put on the ground truth's first matched pose (rigid)"),
            "association": "ground truth interpolated at the trajectory stamps",
            "horizontal_phase": f"poses within {cfg.horizontal_phase_tolerance_m} m of the median height",
        }
        metrics["time_per_stage_s"]["evaluation_s"] = time.perf_counter() - t1
    metrics["time_per_stage_s"]["georef_total_s"] = t_reg
    return GeorefResult(T, reg.scale, reg, corrected, uncorrected, moved, jsonable(metrics), cfg, T_initial, basis)


def fused_map(reference: PointCloud, moving_georeferenced: PointCloud) -> PointCloud:
    """Both clouds in the reference frame; ``labels`` says which robot (0 reference, 1 moving)."""
    a = PointCloud(reference.points, colors=reference.colors,
                   labels=np.full(len(reference), ROBOT_REFERENCE))
    b = PointCloud(moving_georeferenced.points, colors=moving_georeferenced.colors,
                   labels=np.full(len(moving_georeferenced), ROBOT_MOVING))
    return PointCloud.concatenate([a, b])


def write_outputs(result: GeorefResult, reference: PointCloud, moving: PointCloud, outdir: str | Path,
                  ground_truth: Trajectory | None = None, extra_config: dict | None = None, *,
                  overwrite: bool = True, inputs=(), geo=None, extra_writers=()) -> list[Path]:
    """Write the whole output set (mapfuse.io.outputs.OutputSet): it replaces ``outdir`` in one step, or,
    on any failure, ``outdir`` keeps what it held. ``geo`` (mapfuse.jobs.geo_outputs.GeoContext) adds the
    CRS-carrying outputs: LAS maps, GeoJSON and CSV latitude/longitude of the trajectory. Each of
    ``extra_writers`` is called with the temporary folder, so what it writes belongs to the same set."""
    from mapfuse.eval.report import georef_report
    from mapfuse.io import write_cloud, write_trajectory
    from mapfuse.io.outputs import MANIFEST, OutputSet
    from mapfuse.io.transforms import write_transform

    outdir = Path(outdir)
    with OutputSet(outdir, inputs=inputs, overwrite=overwrite) as tmp:
        write_trajectory(tmp / "trajectory_georeferenced.tum", result.trajectory, "tum")
        write_trajectory(tmp / "trajectory_georeferenced.kitti", result.trajectory, "kitti")
        write_cloud(tmp / "moving_georeferenced.ply", result.moving_georeferenced)
        fused = fused_map(reference, result.moving_georeferenced)
        write_cloud(tmp / "fused_map.ply", fused)
        write_transform(tmp / "T_reference_moving.txt", result.T_reference_moving)
        if geo is not None:
            from mapfuse.jobs.geo_outputs import write_geo_outputs

            write_geo_outputs(tmp, geo, result.trajectory, result.moving_georeferenced, fused)
        (tmp / "metrics.json").write_text(json.dumps(result.metrics, indent=2))
        config = {"georef": result.config.to_dict(), **(extra_config or {})}
        (tmp / "config.json").write_text(json.dumps(jsonable(config), indent=2))
        georef_report(tmp, result, reference, moving, ground_truth)
        for write_extra in extra_writers:
            write_extra(tmp)
        names = sorted(p.name for p in tmp.iterdir())
    return [outdir / n for n in names + [MANIFEST]]


__all__ = ["GeorefConfig", "GeorefResult", "georeference", "write_outputs", "fused_map"]
