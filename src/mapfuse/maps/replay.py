"""A mapping run replayed into an obstacle map as the vehicle lived it (UAV obstacle-map thesis, 3.3.8): keyframes
enter with the poses the odometry gave at the time, and each loop closure the run accepted triggers the local
rebuild with the corrected poses, after which the vehicle goes on from its corrected pose."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.errors import InputError


@dataclass
class MappingRun:
    """What a `mapfuse map` output folder says about its poses: per scan the odometry's and the optimised pose,
    and the scans at which a loop was accepted (the newer scan of each accepted loop, in order)."""

    stamps: np.ndarray
    odometry: np.ndarray  # (N, 4, 4)
    optimised: np.ndarray  # (N, 4, 4)
    loop_scans: list[int] = field(default_factory=list)


def read_mapping_run(folder: str | Path) -> MappingRun:
    import json

    from mapfuse.io import read_trajectory

    folder = Path(folder)
    files = [folder / n for n in ("trajectory_odometry.tum", "trajectory.tum", "loops.json")]
    missing = [f.name for f in files if not f.is_file()]
    if missing:
        raise InputError(f"{folder}: not a `mapfuse map` output folder (no {', '.join(missing)})")
    odo, opt = read_trajectory(files[0], "tum"), read_trajectory(files[1], "tum")
    if len(odo) != len(opt):
        raise InputError(f"{folder}: {len(odo)} odometry poses but {len(opt)} optimised ones")
    try:
        loops = json.loads(files[2].read_text())["loops"]
        scans = sorted({int(c["query"]) for c in loops if c.get("accepted")})
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{files[2]}: not a loops file ({exc})") from None
    if scans and not 0 <= scans[-1] < len(odo):
        raise InputError(f"{files[2]}: loop at scan {scans[-1]} beyond the {len(odo)} poses")
    return MappingRun(odo.timestamps, odo.poses, opt.poses, scans)


def replay(omap, clouds, run: MappingRun, progress=None) -> list[dict]:
    """Add ``clouds`` (one per scan, in the run's order) to ``omap``: odometry poses until a loop, then the local
    rebuild with the optimised poses of the scans so far, then odometry increments from the corrected pose.
    Returns one record per rebuild. The optimised poses are the run's final ones: those of the scans up to a
    loop are what the graph knew then, up to later loops' corrections."""
    events, loops = [], set(run.loop_scans)
    anchor = np.eye(4)  # T_corrected_odometry of the last correction
    for i, cloud in enumerate(clouds):
        omap.add_keyframe(cloud, anchor @ run.odometry[i], float(run.stamps[i]))
        if progress is not None:
            progress(1)
        if i not in loops:
            continue
        ids = [o.id for o in omap.outcomes]
        corrected = {kid: run.optimised[j] for j, kid in enumerate(ids) if kid is not None}
        kept = omap.rebuild_local(corrected)
        anchor = run.optimised[i] @ tf.invert(run.odometry[i])
        events.append({"at_scan": i, "keyframes_re_added": len(kept)})
    return events
