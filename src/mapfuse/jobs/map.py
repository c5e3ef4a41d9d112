"""`mapfuse map` as one library call: a scan sequence in, an output set (trajectory, map, pose graph, loops,
metrics, report, config) out.

A CARMEN laser log or a bag with a LaserScan topic goes through the 2D mapper; a folder or glob of clouds, an RGB-D folder, a EuRoC folder or
stereo image globs go through the 3D mapper (:func:`mapfuse.mapping.sources.open.open_sequence` decides which
reader). The output folder is checked before any work and written as a whole set, or not at all.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from mapfuse.core.errors import InputError
from mapfuse.jobs.progress import Progress, Report, silent_progress, silent_report
from mapfuse.mapping.config import MapConfig
from mapfuse.mapping.sources.open import SequenceInputs, is_2d_log, open_sequence


@dataclass
class MapRequest:
    """What to map and where to write it; ``config`` is the mapping section (None: read from ``config_file``, or
    the defaults without one)."""

    scans: str | None
    output: str | Path
    config: MapConfig | None = None
    config_file: str | None = None  # a YAML of the mapping section; an input the output must not touch
    no_loops: bool = False
    max_scans: int | None = None
    relations: str | None = None  # Freiburg relations (2D logs): the relation metric
    ground_truth: str | None = None  # a reference trajectory: ATE
    map_format: str = "ply"
    lod: bool = False  # also write viewer/: the map's octree and web page
    overwrite: bool = False
    method: str | None = None  # 3D odometry registration, replacing the config's
    odometry_prior: str | None = None  # 3D: a trajectory whose increments replace the prediction
    as_2d: bool = False  # a 3D sequence projected to 2D scans (config projection2d) through the 2D mapper
    sequence: SequenceInputs = field(default_factory=SequenceInputs)

    def inputs(self) -> list:
        s = self.sequence
        return [self.scans, self.config_file, self.relations, self.ground_truth, s.times, self.odometry_prior,
                s.calib, s.calib_right]


@dataclass
class MapRun:
    """A finished run: what was mapped, the metrics written to metrics.json, and a warning when the map's own
    quality check found it unreliable (the results are still written, to look at where it broke)."""

    kind: str  # "2D laser scans", "clouds", "RGB-D frames", "stereo pairs"
    output: Path
    metrics: dict
    extra: dict
    warning: str | None = None


def run_map(req: MapRequest, progress: Progress = silent_progress, report: Report = silent_report) -> MapRun:
    from mapfuse.io.outputs import OutputSet

    OutputSet(req.output, inputs=req.inputs(), overwrite=req.overwrite).check()  # before any work
    cfg = _config(req)
    if req.no_loops:
        cfg.loops2d.enabled = False
    seq_in = req.sequence
    if seq_in.left or seq_in.right:
        if req.scans:
            raise InputError(f"give SCANS ({req.scans}) or --left / --right stereo pairs, not both")
        return _map_sequence(req, cfg, progress, report)
    if not req.scans:
        raise InputError("nothing to map: give SCANS or --left / --right stereo pairs")
    src = Path(req.scans)
    if not is_2d_log(src):
        if not src.exists() and not any(ch in req.scans for ch in "*?["):
            raise InputError(f"{src}: no such file or folder")
        if src.is_file():
            raise InputError(f"{src}: a single file is neither a CARMEN log (.clf[.gz|.bz2]) nor a sequence; "
                             "give a folder or a glob of clouds")
        return _map_sequence(req, cfg, progress, report)
    if req.as_2d:
        raise InputError(f"{src} is a 2D laser log already; --as-2d is for 3D sequences")
    return _map_2d(req, cfg, src, progress, report)


def _map_sequence(req: MapRequest, cfg: MapConfig, progress: Progress, report: Report) -> MapRun:
    """A 3D sequence: through the 3D mapper, or projected to 2D scans through the 2D mapper (--as-2d)."""
    return _map_2d(req, cfg, None, progress, report) if req.as_2d else _map_3d(req, cfg, progress, report)


def _max_scans(req: MapRequest) -> bool:
    """Whether the run is cut to the first ``max_scans`` scans (at least 2: a map needs two)."""
    if req.max_scans is not None and req.max_scans < 2:
        raise InputError("--max-scans must be at least 2")
    return bool(req.max_scans)


def _read_log(req: MapRequest, src: Path):
    from mapfuse.io.bags import is_bag
    from mapfuse.mapping.sources.laser_bags import read_laser_bag
    from mapfuse.mapping.sources.sequences import read_carmen

    if req.sequence.calib or req.sequence.calib_right:
        raise InputError("--calib is for stereo pairs; a 2D laser log needs none")
    log_ = read_laser_bag(src) if is_bag(src) else read_carmen(src)
    if _max_scans(req):
        log_ = log_.subset(slice(0, req.max_scans))
    return log_


def _projected_log(req: MapRequest, cfg: MapConfig):
    from mapfuse.mapping.sources.projected import projected_log

    if req.odometry_prior or req.method:
        raise InputError("--odometry-prior / --method are for the 3D mapper; --as-2d runs the 2D mapper")
    seq, kind = _open(req, cfg)
    return projected_log(seq.clouds(), seq.stamps, cfg.projection2d, str(req.scans or req.sequence.left)), kind


def _open(req: MapRequest, cfg: MapConfig):
    seq, kind = open_sequence(replace(req.sequence, scans=req.scans), cfg)
    if _max_scans(req):
        seq = seq.subset(req.max_scans)
    return seq, kind


def _config(req: MapRequest) -> MapConfig:
    """The run's own copy: the flags below change it, the caller's config stays as given."""
    if req.config is not None:
        return copy.deepcopy(req.config)
    from mapfuse.io.safe_yaml import load_config_file
    from mapfuse.mapping.config import from_dict

    return from_dict(MapConfig, load_config_file(req.config_file))


def _map_2d(req: MapRequest, cfg: MapConfig, src: Path | None, progress: Progress, report: Report) -> MapRun:
    from mapfuse.io.outputs import OutputSet
    from mapfuse.mapping.config import to_dict
    from mapfuse.mapping.planar.mapper import map_laser_log
    from mapfuse.mapping.planar.outputs import write_results_2d

    if src is not None:
        log_, kind = _read_log(req, src), "2D laser scans"
        report(f"{src.name}: {len(log_)} {log_.kind} scans, {log_.beams} beams")
    else:
        log_, kind = _projected_log(req, cfg)
        kind = f"{kind} projected to 2D scans"
        report(f"{req.scans or req.sequence.left}: {len(log_)} {kind}, {log_.beams} bearings")
    with progress(len(log_), "odometry") as bar:
        result = map_laser_log(log_, cfg, bar.update)
    extra = {}
    if req.relations:
        extra["relations"] = relations_for(result, req.relations, log_.odometry)
    if req.ground_truth:
        extra["ate"] = ate_for(result, req.ground_truth)
    config = {"input": str(src or req.scans or req.sequence.left), "max_scans": req.max_scans, **to_dict(cfg)}
    with OutputSet(req.output, inputs=req.inputs(), overwrite=req.overwrite) as tmp:  # a whole set, or nothing
        metrics = write_results_2d(tmp, result, log_, config, req.map_format, extra)
        if req.lod:
            write_map_viewer(tmp / "viewer", result, cfg)
    q = metrics.get("map_quality") or {}
    return MapRun(kind, Path(req.output), metrics, extra, q["warning"] if q.get("poor") else None)


def _map_3d(req: MapRequest, cfg: MapConfig, progress: Progress, report: Report) -> MapRun:
    from mapfuse.io.outputs import OutputSet
    from mapfuse.mapping.config import to_dict
    from mapfuse.mapping.scan3d.mapper import map_scans
    from mapfuse.mapping.scan3d.outputs import write_results_3d

    if req.relations:
        raise InputError("--relations is the Freiburg metric of 2D laser logs; use --ground-truth for 3D sequences")
    if req.no_loops:
        cfg.loops3d.enabled = False
    if req.method:
        cfg.odometry3d.method = req.method
    s = req.sequence
    seq, kind = _open(req, cfg)
    prior = None
    if req.odometry_prior:
        prior = prior_poses(req.odometry_prior, seq.stamps, seq.stamp_source, cfg.scans3d.prior_max_dt)
    report(f"{req.scans or s.left}: {len(seq)} {kind}, stamps from {seq.stamp_source}")
    with progress(len(seq), "odometry") as bar:
        result = map_scans(seq.clouds(), seq.stamps, cfg, prior, bar.update)
    extra = {}
    if req.ground_truth:
        extra.update(errors_against(result, req.ground_truth))
    voxel = float(cfg.map_voxel3d or result.odometry.voxel_size)
    source = str(req.scans) if req.scans else {"left": s.left, "right": s.right, "calib": s.calib}
    config = {"input": source, "kind": kind, "stamps": seq.stamp_source, "max_scans": req.max_scans,
              "odometry_prior": req.odometry_prior, **to_dict(cfg)}
    with OutputSet(req.output, inputs=req.inputs(), overwrite=req.overwrite) as tmp:  # a whole set, or nothing
        metrics = write_results_3d(tmp, result, config, voxel, req.map_format, extra)
        if req.lod:
            write_map_viewer_3d(tmp / "viewer", result, voxel)
    return MapRun(kind, Path(req.output), metrics, extra)


def prior_poses(path: str, stamps: np.ndarray, stamp_source: str, max_dt: float) -> np.ndarray:
    """One pose per scan: by index when the counts agree, else the prior's pose nearest each scan's stamp."""
    from mapfuse.io import read_trajectory

    traj = read_trajectory(path)
    if len(traj) == len(stamps):
        return traj.poses
    if stamp_source == "index":
        raise InputError(f"{path}: {len(traj)} poses for {len(stamps)} scans without stamps (the prior needs one "
                         "pose per scan, or scans with stamps to pair by time)")
    ts = traj.timestamps
    j = np.clip(np.searchsorted(ts, stamps), 1, len(ts) - 1)
    j = np.where(np.abs(ts[j - 1] - stamps) <= np.abs(ts[j] - stamps), j - 1, j)
    dt = np.abs(ts[j] - stamps)
    if np.any(dt > max_dt):
        i = int(np.flatnonzero(dt > max_dt)[0])
        raise InputError(f"{path}: no prior pose within {max_dt:g} s of scan {i} (stamp {stamps[i]:.6f}; "
                         f"nearest {dt[i]:.3g} s away)")
    return traj.poses[j]


def relations_for(result, path: str, wheel_odometry=None) -> dict:
    """The Freiburg relation metric of the wheel odometry, the scan-matching odometry and the optimised poses."""
    from mapfuse.core.se2 import planar_to_se3
    from mapfuse.core.trajectory import Trajectory
    from mapfuse.eval.relations import read_relations, relation_metric

    rel = read_relations(path)
    out = {}
    if wheel_odometry is not None:
        out["wheel_odometry"] = relation_metric(Trajectory(result.stamps, planar_to_se3(wheel_odometry)), rel).to_dict()
    out["odometry_only"] = relation_metric(Trajectory(result.stamps, planar_to_se3(result.odometry_poses)), rel).to_dict()
    if result.optimization is not None:
        out["loop_closure"] = relation_metric(Trajectory(result.stamps, planar_to_se3(result.poses)), rel).to_dict()
    return out


def ate_for(result, path: str) -> dict:
    """ATE of a 2D run against a reference trajectory, paired by time (or by index when the log's stamps step
    back and the reference has one pose per scan)."""
    from mapfuse.core.se2 import planar_to_se3
    from mapfuse.core.trajectory import Trajectory
    from mapfuse.eval import ate
    from mapfuse.io import read_trajectory

    est = Trajectory(result.stamps, planar_to_se3(result.poses))
    if not np.any(np.diff(result.stamps) < 0):
        return {**ate(read_trajectory(path), est, align="se3").to_dict(), "association": "time"}
    # the log's stamps step back (host clock jitter): a reference with one pose per scan pairs by index;
    # any other pairs by time with the scans in stamp order (a stable sort: jittered neighbours swap)
    gt = read_trajectory(path, ordered_stamps=False)
    if len(gt) == len(est):
        return {**ate(gt, est, align="se3", assoc="index").to_dict(), "association": "index"}
    try:
        gt.check_monotonic()
    except InputError as exc:
        raise InputError(f"{path}: {exc}; with stamps out of order the ground truth needs one pose per scan "
                         f"({len(est)}, paired by index)") from None
    order = np.argsort(result.stamps, kind="stable")
    return {**ate(gt, est.select(order), align="se3").to_dict(), "association": "time (scans in stamp order)"}


def errors_against(result, path: str) -> dict:
    """ATE (SE(3)-aligned) and frame-to-frame RPE of the optimised and the odometry-only trajectories."""
    from mapfuse.core.trajectory import Trajectory
    from mapfuse.eval import ate
    from mapfuse.eval.metrics import rpe
    from mapfuse.io import read_trajectory

    gt = read_trajectory(path)
    out = {}
    for key, poses in (("", result.poses), ("_odometry", result.odometry_poses)):
        est = Trajectory(result.stamps, poses)
        out["ate" + key] = ate(gt, est, align="se3").to_dict()
        out["rpe" + key] = rpe(gt, est, 1, "frames")
    return out


def write_map_viewer(folder: Path, result, cfg: MapConfig) -> None:
    """The voxelised 2D map as a level-of-detail octree with the trajectories, inside the output set."""
    from mapfuse.mapping.planar.outputs import map_cloud_2d
    from mapfuse.viewer import export_map_viewer

    def positions(xy_yaw: np.ndarray) -> np.ndarray:  # planar poses on the map's z = 0 plane
        return np.column_stack([xy_yaw[:, 0], xy_yaw[:, 1], np.zeros(len(xy_yaw))])

    cloud = map_cloud_2d(result, cfg.map_voxel)
    tracks = {"mapfuse (optimised)": positions(result.poses), "odometry": positions(result.odometry_poses)}
    export_map_viewer(folder, cloud, tracks, "mapfuse map", overwrite=True)


def write_map_viewer_3d(folder: Path, result, voxel: float) -> None:
    """The voxelised map (with its colours) as a level-of-detail octree and web page, with the trajectories."""
    from mapfuse.mapping.scan3d.mapper import map_cloud_3d
    from mapfuse.viewer import export_map_viewer

    tracks = {"mapfuse (optimised)": result.poses[:, :3, 3], "odometry": result.odometry_poses[:, :3, 3]}
    export_map_viewer(folder, map_cloud_3d(result, voxel), tracks, "mapfuse map", overwrite=True)
