"""`mapfuse localize` as one library call: track a 2D laser log or a 3D scan sequence in a fixed prior map and
write the output set (trajectory, metrics, config).

In 2D the first pose is searched around ``initial`` (X Y YAW) or over the whole map; in 3D it comes from global
registration against the whole map, ``initial`` (a TUM line: X Y Z QX QY QZ QW) being one more start.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from mapfuse.core.errors import InputError
from mapfuse.jobs.progress import Progress, Report, silent_progress, silent_report
from mapfuse.mapping.sources.open import SequenceInputs, is_2d_log, open_sequence

# numpy is imported inside the functions: `mapfuse localize --help` reads this tuple
LOCALIZE_3D_SECTIONS = ("odometry3d", "localize3d", "rgbd", "scans3d", "stereo3d")


@dataclass
class LocalizeRequest:
    """What to track in which prior map; ``config`` is the YAML as a dict (2D: Odometry2DConfig keys; 3D: the
    sections in LOCALIZE_3D_SECTIONS); None: read from ``config_file``, or the defaults without one."""

    scans: str | None
    map: str
    output: str | Path
    config: dict | None = None
    config_file: str | None = None  # where ``config`` comes from: an input the output must not touch
    initial: list[float] | None = None
    search_radius: float = 0.0
    max_scans: int | None = None
    ground_truth: str | None = None  # 3D: a reference in the map frame; ATE without alignment
    overwrite: bool = False
    sequence: SequenceInputs = field(default_factory=SequenceInputs)

    def inputs(self) -> list:
        s = self.sequence
        return [self.scans, self.map, self.config_file, s.times, self.ground_truth, s.calib, s.calib_right]


@dataclass
class LocalizeRun:
    dimensions: int  # 2 or 3
    output: Path
    metrics: dict
    extra: dict
    events: dict


def run_localize(req: LocalizeRequest, progress: Progress = silent_progress,
                 report: Report = silent_report) -> LocalizeRun:
    from mapfuse.io.outputs import OutputSet

    OutputSet(req.output, inputs=req.inputs(), overwrite=req.overwrite).check()  # before any work
    if req.config is None:
        from mapfuse.io.safe_yaml import load_config_file

        req = replace(req, config=load_config_file(req.config_file))
    s = req.sequence
    if s.left or s.right:
        if req.scans:
            raise InputError(f"give SCANS ({req.scans}) or --left / --right stereo pairs, not both")
        return _localize_3d(req, progress, report)
    if not req.scans:
        raise InputError("nothing to localise: give SCANS or --left / --right stereo pairs")
    if not is_2d_log(Path(req.scans)):
        return _localize_3d(req, progress, report)
    return _localize_2d(req)


def _localize_2d(req: LocalizeRequest) -> LocalizeRun:
    import numpy as np

    from mapfuse.io import read_cloud
    from mapfuse.io.bags import is_bag
    from mapfuse.io.outputs import OutputSet
    from mapfuse.mapping.config import from_dict
    from mapfuse.mapping.planar.config import Odometry2DConfig
    from mapfuse.mapping.planar.localize import localize_log
    from mapfuse.mapping.sources.laser_bags import read_laser_bag
    from mapfuse.mapping.sources.sequences import read_carmen

    s = req.sequence
    for flag, value in (("times", s.times), ("intrinsics", s.intrinsics), ("depth_scale", s.depth_scale),
                        ("ground_truth", req.ground_truth), ("calib", s.calib), ("calib_right", s.calib_right)):
        if value is not None:
            raise InputError(f"--{flag.replace('_', '-')} is for 3D scan sequences; {req.scans} is a 2D laser log")
    if req.initial is not None and len(req.initial) != 3:
        raise InputError(f"--initial for a 2D log is X Y YAW, got {len(req.initial)} values")
    cfg = from_dict(Odometry2DConfig, req.config)
    log_ = read_laser_bag(req.scans) if is_bag(req.scans) else read_carmen(req.scans)
    if req.max_scans:
        if req.max_scans < 1:
            raise InputError("--max-scans must be positive")
        log_ = log_.subset(slice(0, req.max_scans))
    prior = read_cloud(req.map)
    if req.initial is None and req.search_radius:
        raise InputError("--search-radius searches around --initial; without --initial the whole map is searched")
    res = localize_log(log_, prior.points[:, :2], cfg, None if req.initial is None else np.array(req.initial),
                       req.search_radius)
    with OutputSet(req.output, inputs=req.inputs(), overwrite=req.overwrite) as tmp:
        metrics = _write_2d(tmp, req, log_, res, cfg)
    return LocalizeRun(2, Path(req.output), metrics, {}, res.events)


def _write_2d(out: Path, req: LocalizeRequest, log_, res, cfg) -> dict:
    import numpy as np

    from mapfuse.core.se2 import planar_to_se3
    from mapfuse.core.trajectory import Trajectory
    from mapfuse.io.trajectories import write_trajectory
    from mapfuse.mapping.config import to_dict
    from mapfuse.mapping.metrics import time_stats, write_json

    write_trajectory(out / "trajectory.tum", Trajectory(log_.stamps, planar_to_se3(res.poses)), "tum")
    metrics = {"scans": len(log_), "time_per_scan": time_stats(res.times_s), "events": res.events,
               "inlier_fraction": {"median": float(np.median(res.inlier_fraction)),
                                   "min": float(res.inlier_fraction.min())},
               "initial_search": res.initial_search}
    write_json(out / "metrics.json", metrics)
    write_json(out / "config.json", {"input": req.scans, "map": req.map, "initial": req.initial,
                                     "search_radius": req.search_radius, **to_dict(cfg)})
    return metrics


def initial_pose_3d(values: list[float] | None):
    """A TUM line's X Y Z QX QY QZ QW as a 4x4 pose (the quaternion normalised when near unit length)."""
    import numpy as np

    from mapfuse.core import transforms as tf

    if values is None:
        return None
    if len(values) != 7:
        raise InputError(f"--initial for 3D scans is X Y Z QX QY QZ QW (a TUM line), got {len(values)} values")
    q = np.array(values[3:])
    if not 0.5 < np.linalg.norm(q) < 2.0:
        raise InputError(f"--initial: the quaternion {q.tolist()} is not near unit length")
    return tf.make_transform(tf.quat_to_matrix(q / np.linalg.norm(q), "xyzw"), values[:3])


def _localize_3d(req: LocalizeRequest, progress: Progress, report: Report) -> LocalizeRun:
    from mapfuse.io import read_cloud
    from mapfuse.io.outputs import OutputSet
    from mapfuse.mapping.config import MapConfig, from_dict, to_dict
    from mapfuse.mapping.scan3d.config import Localize3DConfig
    from mapfuse.mapping.scan3d.localize import localize_scans
    from mapfuse.mapping.scan3d.outputs import write_localization_3d

    if req.search_radius:
        raise InputError("--search-radius is for 2D logs; in 3D the first pose is searched over the whole map")
    raw = dict(req.config)
    unknown = sorted(set(raw) - set(LOCALIZE_3D_SECTIONS))
    if unknown:
        raise InputError(f"{req.config_file or 'config'}: unknown section(s) {', '.join(unknown)} for 3D "
                         f"localisation; known: {', '.join(LOCALIZE_3D_SECTIONS)}")
    loc_cfg = from_dict(Localize3DConfig, raw.pop("localize3d", None))
    cfg = from_dict(MapConfig, raw)
    initial = initial_pose_3d(req.initial)
    seq, kind = open_sequence(replace(req.sequence, scans=req.scans), cfg)
    if req.max_scans:
        if req.max_scans < 1:
            raise InputError("--max-scans must be positive")
        seq = seq.subset(req.max_scans)
    prior = read_cloud(req.map)
    s = req.sequence
    report(f"{req.scans or s.left}: {len(seq)} {kind}; prior map {req.map}: {len(prior)} points")
    with progress(len(seq), "localize") as bar:
        res = localize_scans(seq.clouds(), prior.points, cfg.odometry3d, loc_cfg, initial, bar.update)
    extra = {}
    if req.ground_truth:
        from mapfuse.core.trajectory import Trajectory
        from mapfuse.eval import ate
        from mapfuse.io import read_trajectory

        # the map frame is the reference's: no alignment, the error is the localisation's own
        est = Trajectory(seq.stamps, res.poses)
        extra["ate"] = ate(read_trajectory(req.ground_truth), est, align="none").to_dict()
    source = str(req.scans) if req.scans else {"left": s.left, "right": s.right, "calib": s.calib}
    config = {"input": source, "map": req.map, "kind": kind, "stamps": seq.stamp_source, "initial": req.initial,
              "max_scans": req.max_scans, "odometry3d": to_dict(cfg)["odometry3d"], "localize3d": to_dict(loc_cfg)}
    with OutputSet(req.output, inputs=req.inputs(), overwrite=req.overwrite) as tmp:  # a whole set, or nothing
        metrics = write_localization_3d(tmp, res, seq.stamps, prior.points, config, extra)
    return LocalizeRun(3, Path(req.output), metrics, extra, res.events)

