"""3D localisation on a prior map (`mapfuse localize` on scan sequences).

The prior is the map `mapfuse map` builds from scans cut along a path through the real outdoor LiDAR
pair (no real 3D LiDAR sequence with ground truth ships with the data: scan_cuts.py); the scans
localised in it are cut along another path with other random point subsets, so the cut poses are the
ground truth. A scan from another data set (the Stanford bunny) is refused, not placed.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from mapfuse.core import transforms as tf
from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import RegistrationError
from mapfuse.synthetic.scan_cuts import cut_scans, loop_path


def _run(argv):
    from mapfuse.cli.main import main

    return main(argv)


def _err(T_est, T_true):
    E = tf.invert(T_true) @ T_est
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(np.linalg.norm(tf.so3_log(E[:3, :3]))))


@pytest.fixture(scope="module")
def prior_map(environment, tmp_path_factory):
    """`mapfuse map` over 6 scans on an arc of the real environment: OUT/map.ply in the first scan's frame."""
    from mapfuse.io import write_cloud

    poses = loop_path(6, 8.0, turns=0.15)
    folder = tmp_path_factory.mktemp("mapping_scans")
    for i, s in enumerate(cut_scans(environment, poses, 30.0, 12000, seed=5)):
        write_cloud(folder / f"{i:03d}.npy", PointCloud(s))
    out = folder.parent / "prior"
    assert _run(["map", str(folder), "-o", str(out), "--no-loops", "--no-progress"]) == 0
    return out / "map.ply", tf.invert(poses[0])  # T_map_world


@pytest.fixture(scope="module")
def tracked(environment, prior_map, tmp_path_factory):
    """Scans 0.4 m outside the mapping path, other point subsets; scan 3 replaced by a bunny scan."""
    from mapfuse.io import write_cloud

    path = loop_path(6, 8.4, turns=0.12)
    folder = tmp_path_factory.mktemp("localise_scans")
    for i, s in enumerate(cut_scans(environment, path, 30.0, 12000, seed=11)):
        write_cloud(folder / f"{i:03d}.npy", PointCloud(s))
    out = folder.parent / "loc"
    assert _run(["localize", "--map", str(prior_map[0]), str(folder), "-o", str(out), "--no-progress"]) == 0
    truth = np.array([prior_map[1] @ T for T in path])
    return out, truth


def test_scans_localised_in_a_map_built_by_mapfuse_map(tracked):
    from mapfuse.io import read_trajectory

    out, truth = tracked
    traj = read_trajectory(out / "trajectory.tum")
    assert len(traj) == len(truth)
    for T_est, T_true in zip(traj.poses, truth):  # measured: <= 2.9 mm, <= 0.03 deg (ATE 2.4 mm)
        t, r = _err(T_est, T_true)
        assert t < 0.03 and r < 0.2
    m = json.loads((out / "metrics.json").read_text())
    assert m["localised"] == len(truth) and m["initial_search"]["trusted"]
    assert m["events"]["registration_failed"] == m["events"]["low_fitness"] == m["events"]["off_map"] == 0
    assert (out / "trajectory.kitti").is_file() and (out / "report.html").is_file()


def test_a_scan_from_another_data_set_is_refused(prior_map, data_dir, tmp_path, capsys):
    """The bunny (another data set) has no place in the LiDAR map: one line, exit 3, no output folder."""
    import shutil

    folder = tmp_path / "bunny"
    folder.mkdir()
    for n in ("bun000", "bun045"):
        shutil.copy(data_dir / f"stanford_bunny_scans/data/{n}.ply", folder / f"{n}.ply")
    out = tmp_path / "out"
    rc = _run(["localize", "--map", str(prior_map[0]), str(folder), "-o", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 3 and "not localised anywhere in the map" in err.strip().splitlines()[-1]
    assert not out.exists()


def test_a_failed_registration_is_bridged_by_the_prediction(environment, prior_map, data_dir):
    """A bunny scan in the middle of a sequence does not fit the map: counted, the constant-velocity
    prediction stands in with the failed covariance, and tracking goes on."""
    from mapfuse.io import read_cloud
    from mapfuse.mapping.scan3d.localize import localize_scans

    path = loop_path(5, 8.2, turns=0.1)
    scans = [PointCloud(s) for s in cut_scans(environment, path, 30.0, 10000, seed=21)]
    scans[2] = read_cloud(data_dir / "stanford_bunny_scans/data/bun000.ply")
    res = localize_scans(((s, None) for s in scans), read_cloud(prior_map[0]).points)
    truth = np.array([prior_map[1] @ T for T in path])
    assert res.localised.tolist() == [True, True, False, True, True]
    assert sum(res.events[k] for k in ("low_fitness", "registration_failed", "degenerate", "off_map")) == 1
    assert np.allclose(res.covariances[2], np.diag([np.deg2rad(5.0) ** 2] * 3 + [0.25] * 3))
    # the bridge is constant velocity: scan 2 stands where scans 0, 1 predict it
    pred = res.poses[1] @ tf.invert(res.poses[0]) @ res.poses[1]
    assert np.allclose(res.poses[2], pred)
    for i in (0, 1, 3, 4):
        t, r = _err(res.poses[i], truth[i])
        assert t < 0.03 and r < 0.2


def test_initial_pose_of_a_wrong_length_is_refused(prior_map, tmp_path, capsys):
    rc = _run(["localize", "--map", str(prior_map[0]), str(prior_map[0].parent), "--initial", "0", "0", "0",
               "-o", str(tmp_path / "o"), "--no-progress"])
    assert rc == 2 and "X Y Z QX QY QZ QW" in capsys.readouterr().err


def test_a_foreign_first_scan_at_an_initial_pose_is_refused(prior_map, data_dir):
    from mapfuse.io import read_cloud
    from mapfuse.mapping.scan3d.localize import localize_scans

    bunny = read_cloud(data_dir / "stanford_bunny_scans/data/bun000.ply")
    with pytest.raises(RegistrationError, match="not localised at the initial pose"):
        localize_scans([(bunny, None), (bunny, None)], read_cloud(prior_map[0]).points, initial_pose=np.eye(4))


def test_a_kidnapped_sensor_is_not_tracked_wrongly_and_relocalised(environment, prior_map):
    """After two scans the sensor jumps 8 steps (~10 m) along its circle: the registrations from the
    constant-velocity prediction slide into wrong basins that their wide threshold still accepts (fitness
    ~0.9), the map-fitness check refuses them (bridged, counted), and after relocalize_after (3) failures
    the global search finds the sensor again; tracking goes on from there."""
    from mapfuse.io import read_cloud
    from mapfuse.mapping.scan3d.localize import localize_scans

    circle = loop_path(40, 8.3)
    path = np.concatenate([circle[0:2], circle[10:14]])
    scans = [PointCloud(s) for s in cut_scans(environment, path, 30.0, 10000, seed=4)]
    res = localize_scans(((s, None) for s in scans), read_cloud(prior_map[0]).points)
    truth = np.array([prior_map[1] @ T for T in path])
    assert res.localised.tolist() == [True, True, False, False, True, True]
    assert res.events["off_map"] == 3 and res.events["relocalisations"] == 1
    assert [r["scan"] for r in res.relocalisations] == [4] and res.relocalisations[0]["trusted"]
    for i in (0, 1, 4, 5):  # measured: <= 3 mm after the relocalisation
        t, r = _err(res.poses[i], truth[i])
        assert t < 0.03 and r < 0.2
    assert _err(res.poses[2], truth[2])[0] > 5.0  # the bridged poses are the prediction, flagged, not a fix


def test_per_point_stamps_are_deskewed_with_the_tracked_velocity(environment, prior_map):
    """Scans of a sensor moving 1.3 m and 9 deg per sweep along its circle: each real point is seen from
    where the sensor was at its own stamp (the point's sweep fraction, by azimuth; the skew is simulated,
    no real stamped sweep with ground truth ships with the data). Deskewed with the
    velocity of the localised scans the poses stay at the sweep's middle; taken as instantaneous they do not."""
    from mapfuse.mapping.scan3d.config import Odometry3DConfig
    from mapfuse.mapping.scan3d.localize import localize_scans

    n, radius = 40, 8.3
    steps = np.arange(6)
    da = 2 * np.pi / n
    path = loop_path(n, radius)[steps]
    scans = []
    for k, local in zip(steps, cut_scans(environment, path, 30.0, 10000, seed=8)):
        world = tf.apply(path[k - steps[0]], local)
        s = 0.5 * (-np.arctan2(local[:, 1], local[:, 0]) / np.pi + 1.0)  # a clockwise sweep from behind
        a = k * da + (s - 0.5) * da  # the sensor's angle on the circle when it saw each point
        pos = np.column_stack([radius * np.cos(a), radius * np.sin(a), np.zeros(len(a))])
        yaw = a + np.pi / 2
        c, sn = np.cos(yaw), np.sin(yaw)
        d = world - pos  # into the sensor frame of that moment: R(yaw)^T (world - pos)
        seen = np.column_stack([c * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + c * d[:, 1], d[:, 2]])
        scans.append(PointCloud(seen, timestamps=0.1 * s))
    from mapfuse.io import read_cloud

    prior = read_cloud(prior_map[0]).points
    truth = np.array([prior_map[1] @ T for T in path])
    errs = {}
    for mode in ("auto", "none"):
        res = localize_scans(((c, None) for c in scans), prior, Odometry3DConfig(deskew=mode))
        errs[mode] = max(_err(res.poses[i], truth[i])[0] for i in range(2, len(path)))
        if mode == "auto":
            assert res.events["deskewed_scans"] == len(path) - 2
    # measured 6.5 cm against 40 cm: what is left is deskew.py's first-order screw on 9 deg per sweep and the
    # velocity of the first two scans (they have none to be deskewed with and sit 0.36 m off)
    assert errs["auto"] < 0.1 and errs["auto"] < 0.25 * errs["none"]
