"""The jobs are library calls: `mapfuse map` and `mapfuse localize` from Python, on the real ACES log, write the
same output set the commands write and return their metrics."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mapfuse.core.errors import InputError
from mapfuse.io import read_trajectory
from mapfuse.jobs.localize import LocalizeRequest, run_localize
from mapfuse.jobs.map import MapRequest, run_map

LOGS = "laser2d_radish_freiburg_slam_eval"


def test_map_then_localize_from_python(data_dir, tmp_path):
    log = str(data_dir / LOGS / "aces.clf.bz2")
    stages = []

    def progress(total, stage):
        stages.append((total, stage))
        from contextlib import nullcontext

        return nullcontext(type("Bar", (), {"update": lambda self, n=1: None})())

    run = run_map(MapRequest(log, tmp_path / "map", max_scans=400, no_loops=True), progress)
    assert run.kind == "2D laser scans" and stages == [(400, "odometry")]
    assert run.metrics["scans"] == 400 and run.metrics["loops"]["accepted"] == 0
    assert json.loads((tmp_path / "map" / "metrics.json").read_text())["scans"] == 400
    mapped = read_trajectory(tmp_path / "map" / "trajectory.tum")
    assert len(mapped) == 400

    x, y, yaw = mapped.poses[0][0, 3], mapped.poses[0][1, 3], np.arctan2(mapped.poses[0][1, 0], mapped.poses[0][0, 0])
    loc = run_localize(LocalizeRequest(log, str(tmp_path / "map" / "map.ply"), tmp_path / "loc", max_scans=200,
                                       initial=[float(x), float(y), float(yaw)]))
    assert loc.dimensions == 2 and loc.metrics["scans"] == 200
    tracked = read_trajectory(tmp_path / "loc" / "trajectory.tum")
    # tracking its own one-pass map stays on the mapping run's path (measured: median 0.076 m, max 0.56 m at the
    # end of the 200 scans; localisation accuracy on one-pass maps is tested with the 2D mapper's tests)
    err = np.linalg.norm(tracked.poses[:, :2, 3] - mapped.poses[:200, :2, 3], axis=1)
    assert np.median(err) < 0.15 and err.max() < 1.0


def test_map_job_refuses_before_any_work(data_dir, tmp_path):
    log = data_dir / LOGS / "aces.clf.bz2"
    with pytest.raises(InputError, match="nothing to map"):
        run_map(MapRequest(None, tmp_path / "out"))
    with pytest.raises(InputError, match="neither a CARMEN log"):
        run_map(MapRequest(str(log.parent / "README.txt"), tmp_path / "out"))
    assert not (tmp_path / "out").exists()
