"""2D mapping on the real Freiburg / Radish CARMEN logs: reader, odometry, loops, relation metric, `mapfuse map`."""

from __future__ import annotations

import bz2
import json

import numpy as np
import pytest

from mapfuse.core.errors import FileFormatError
from mapfuse.core.se2 import planar_to_se3
from mapfuse.core.trajectory import Trajectory
from mapfuse.eval.relations import read_relations, relation_errors, relation_metric
from mapfuse.mapping.config import MapConfig
from mapfuse.mapping.planar.config import Odometry2DConfig
from mapfuse.mapping.planar.mapper import map_laser_log
from mapfuse.mapping.planar.odometry import run_odometry2d
from mapfuse.mapping.sources.sequences import read_carmen

LOGS = "laser2d_radish_freiburg_slam_eval"
ACES_SUBSET = 3000  # scans: the first loop of the log (the whole log is mapped in bench/suites/mapping2d.py)


@pytest.fixture(scope="session")
def aces(data_dir):
    return read_carmen(data_dir / LOGS / "aces.clf.bz2")


@pytest.fixture(scope="session")
def aces_relations(data_dir):
    return read_relations(data_dir / LOGS / "aces.relations")


@pytest.fixture(scope="session")
def aces_mapped(aces):
    log = aces.subset(slice(0, ACES_SUBSET))
    return log, map_laser_log(log, MapConfig())


def _subset_relations(rel, log):
    return rel[(rel[:, 0] >= log.stamps[0]) & (rel[:, 1] <= log.stamps[-1])]


def test_carmen_reader_reads_every_flaser_scan(aces):
    assert len(aces) == 7374
    assert aces.ranges.shape == (7374, 180)
    # the stamps are the ipc_timestamps the relations file uses
    assert aces.stamps[0] == pytest.approx(70.179699 + 0.0, abs=1.0)
    assert np.all(np.diff(aces.stamps) >= 0)


def test_relations_match_scan_stamps_exactly(aces, aces_relations):
    stamps = set(aces.stamps.tolist())
    assert all(t in stamps for t in aces_relations[:, 0]) and all(t in stamps for t in aces_relations[:, 1])


def _write_log(path, lines):
    path.write_text("\n".join(lines) + "\n")
    return path


def _first_flaser_lines(data_dir, n):
    out = []
    with bz2.open(data_dir / LOGS / "aces.clf.bz2", "rt") as fh:
        for line in fh:
            if line.startswith("FLASER"):
                out.append(line.rstrip("\n"))
                if len(out) == n:
                    break
    return out


def test_corrupt_line_is_skipped_and_counted(data_dir, tmp_path):
    lines = _first_flaser_lines(data_dir, 200)
    lines[50] = lines[50][: len(lines[50]) // 2]  # truncated mid-line
    log = read_carmen(_write_log(tmp_path / "cut.clf", lines), max_bad_fraction=0.05)
    assert len(log) == 199 and log.skipped_lines == [51]


def test_too_many_corrupt_lines_or_no_known_laser_is_an_error_stamps_going_back_a_warning(data_dir, tmp_path,
                                                                                           caplog):
    lines = _first_flaser_lines(data_dir, 50)
    bad = [line[:40] for line in lines]
    with pytest.raises(FileFormatError, match="corrupt"):
        read_carmen(_write_log(tmp_path / "bad.clf", bad))
    tok = lines[20].split()
    tok[-3] = str(float(tok[-3]) - 100.0)  # ipc_timestamp 100 s before its predecessor
    lines[20] = " ".join(tok)
    with caplog.at_level("WARNING"):
        back = read_carmen(_write_log(tmp_path / "back.clf", lines))
    assert len(back) == 50 and back.stamp_backsteps == 1 and "mapped in log order" in caplog.text
    assert back.stamps[20] == float(tok[-3])  # kept in file order, not sorted
    with pytest.raises(FileFormatError, match=r"no laser message of a known kind.*the log holds PARAM \(2\), ODOM \(1\)"):
        read_carmen(_write_log(tmp_path / "empty.clf", ["# nothing", "PARAM a 1 nohost 0", "PARAM b 2 nohost 0",
                                                          "ODOM 0 0 0 0 0 0 1.0 nohost 1.0"]))


def _first_lines(data_dir, name, kind, n):
    out = []
    with bz2.open(data_dir / LOGS / name, "rt") as fh:
        for line in fh:
            if line.startswith(kind):
                out.append(line.split())
                if len(out) == n:
                    break
    return out


def _placed(points, pose):
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return points @ np.array([[c, s], [-s, c]]) + pose[:2]


@pytest.fixture(scope="module")
def fr_clinic(data_dir):
    return read_carmen(data_dir / LOGS / "fr-clinic_robotlaser.clf.bz2")


def test_robotlaser_scans_carry_their_own_field_and_the_laser_offset(data_dir, fr_clinic):
    """fr-clinic's ROBOTLASER1 lines: the scan points in the robot frame, placed at the log's robot pose, are
    the raw beams (the line's own start angle and resolution) placed at the log's laser pose."""
    log = fr_clinic
    assert log.kind == "ROBOTLASER1" and len(log) == 6917
    np.testing.assert_allclose(np.median(log.laser_offset, axis=0), [0.22, 0.0, 0.0], atol=1e-4)  # README: 0.22 m
    lines = _first_lines(data_dir, "fr-clinic_robotlaser.clf.bz2", "ROBOTLASER1", 1500)
    checked = 0
    for i in (0, 1, 2, 3, 700, 1499):  # the laser interleaves four start angles; a moving robot at 700, 1499
        tok = lines[i]
        start, res, n = float(tok[2]), float(tok[4]), int(tok[8])
        r = np.array(tok[9:9 + n], dtype=float)
        k = 10 + n + int(tok[9 + n])
        laser, robot = np.array(tok[k:k + 3], dtype=float), np.array(tok[k + 3:k + 6], dtype=float)
        assert log.stamps[i] == float(tok[-3]) and np.allclose(log.odometry[i], robot)
        ok = (r > 0.05) & (r < 40.0)
        a = start + res * np.arange(n)[ok]
        raw = _placed(np.column_stack([r[ok] * np.cos(a), r[ok] * np.sin(a)]), laser)
        np.testing.assert_allclose(_placed(log.points(i, 0.05, 40.0), log.odometry[i]), raw, atol=1e-5)
        checked += len(raw)
    assert checked > 500 and np.hypot(*log.odometry[1499, :2]) > 5.0


def test_rawlaser_and_old_flaser_lines_read_as_the_same_scans(data_dir, fr_clinic, aces, tmp_path):
    """RAWLASER1 (no pose: the last ODOM message is the robot's) and FLASER lines without host and logger
    stamp, written from the first real lines of fr-clinic and ACES, read as those scans."""
    robot = fr_clinic.subset(slice(0, 60))
    raw_lines = []
    for tok in _first_lines(data_dir, "fr-clinic_robotlaser.clf.bz2", "ROBOTLASER1", 60):
        n = int(tok[8])
        k = 10 + n + int(tok[9 + n])
        stamp = float(tok[-3])
        raw_lines.append(" ".join(["ODOM", *tok[k + 3:k + 6], "0 0 0", repr(stamp - 0.01), "host", "0"]))
        raw_lines.append(" ".join(["RAWLASER1", *tok[1:k], *tok[-3:]]))
    raw = read_carmen(_write_log(tmp_path / "raw.clf", raw_lines))
    assert raw.kind == "RAWLASER1" and raw.laser_offset is None
    np.testing.assert_array_equal(raw.stamps, robot.stamps)
    np.testing.assert_allclose(raw.odometry, robot.odometry)
    np.testing.assert_allclose(raw.points(5, 0.05, 40.0), robot.points_laser_frame(5, 0.05, 40.0))
    aces = aces.subset(slice(0, 30))
    old = [" ".join(tok[:-2]) for tok in _first_lines(data_dir, "aces.clf.bz2", "FLASER", 30)]
    got = read_carmen(_write_log(tmp_path / "old.clf", old))
    np.testing.assert_array_equal(got.stamps, aces.stamps)
    np.testing.assert_array_equal(got.ranges, aces.ranges)
    np.testing.assert_array_equal(got.odometry, aces.odometry)


def test_bz2_log_without_newlines_is_refused_before_it_is_held_whole(data_dir, tmp_path):
    # a real log's first scans, then 64 MB of one newline-free line packed into ~100 bytes of bz2
    lines = _first_flaser_lines(data_dir, 5)
    bomb = tmp_path / "bomb.clf.bz2"
    with bz2.open(bomb, "wb") as fh:
        fh.write(("\n".join(lines) + "\n").encode())
        for _ in range(64):
            fh.write(b"0" * (1 << 20))
    assert bomb.stat().st_size < 10_000
    with pytest.raises(FileFormatError, match="line 6 is longer"):
        read_carmen(bomb)


def test_relation_metric_is_zero_for_the_relations_themselves(aces_relations):
    # a trajectory built by chaining relations that share stamps reproduces those relations exactly:
    # take two relations as a 3-pose trajectory (synthetic poses, real relations)
    r = aces_relations[0]
    T1 = np.eye(4)
    c, s = np.cos(r[7]), np.sin(r[7])
    T2 = np.eye(4)
    T2[:2, :2] = [[c, -s], [s, c]]
    T2[:2, 3] = r[2:4]
    traj = Trajectory(np.array([r[0], r[1]]), np.stack([T1, T2]))
    t, a = relation_errors(traj, aces_relations[:1])
    assert t[0] < 1e-9 and a[0] < 1e-6


def test_odometry_beats_wheel_odometry_in_rotation(aces_mapped, aces_relations):
    log, res = aces_mapped
    rel = _subset_relations(aces_relations, log)
    raw = relation_metric(Trajectory(log.stamps, planar_to_se3(log.odometry)), rel)
    odo = relation_metric(Trajectory(log.stamps, planar_to_se3(res.odometry_poses)), rel)
    assert raw.matched == odo.matched == len(rel) > 400
    # measured on this subset: raw 0.97 deg, mapfuse odometry ~0.36 deg; translation stays near 3-4 cm
    assert odo.rotation["mean_deg"] < 0.5 * raw.rotation["mean_deg"]
    assert odo.rotation["mean_deg"] < 0.5
    assert odo.translation["mean_m"] < 0.05
    assert res.odometry.events["registration_failed"] < 0.01 * len(log)


def test_loops_are_found_verified_and_do_not_hurt(aces_mapped, aces_relations):
    log, res = aces_mapped
    accepted = [c for c in res.loops if c.accepted]
    assert len(accepted) >= 3
    assert all(c.inlier_fraction >= 0.7 and c.rmse_m <= 0.04 for c in accepted)
    assert res.optimization is not None and res.optimization.final_cost < res.optimization.initial_cost
    rel = _subset_relations(aces_relations, log)
    odo = relation_metric(Trajectory(log.stamps, planar_to_se3(res.odometry_poses)), rel)
    lc = relation_metric(Trajectory(log.stamps, planar_to_se3(res.poses)), rel)
    assert lc.translation["mean_m"] <= odo.translation["mean_m"] + 0.002
    assert lc.rotation["mean_deg"] <= odo.rotation["mean_deg"] + 0.02


@pytest.mark.parametrize("name,beams", [("intel", 180), ("fr079", 360), ("mit-csail", 361),
                                        ("fr-clinic_robotlaser", 181)])
def test_other_freiburg_logs_map_without_error(data_dir, name, beams):
    log = read_carmen(data_dir / LOGS / f"{name}.clf.bz2").subset(slice(0, 400))
    assert log.ranges.shape[1] == beams
    res = run_odometry2d(log, Odometry2DConfig())
    assert np.all(np.isfinite(res.poses))
    assert res.events["registration_failed"] <= 4
    assert len(res.keyframes) > 10


def test_map_command_writes_the_results_folder(data_dir, tmp_path):
    from mapfuse.cli.main import main

    out = tmp_path / "aces"
    rc = main(["map", str(data_dir / LOGS / "aces.clf.bz2"), "-o", str(out), "--max-scans", "1500",
               "--relations", str(data_dir / LOGS / "aces.relations"), "--no-progress"])
    assert rc == 0
    for f in ("trajectory.tum", "trajectory.kitti", "map.ply", "posegraph.g2o", "loops.json", "metrics.json",
              "report.html", "config.json"):
        assert (out / f).is_file(), f
    tum = np.loadtxt(out / "trajectory.tum")
    assert tum.shape == (1500, 8)
    m = json.loads((out / "metrics.json").read_text())
    assert m["scans"] == 1500 and m["time_per_scan"]["median_ms"] > 0
    assert m["relations"]["odometry_only"]["matched"] > 100
    # the relation metric through `mapfuse eval --relations` on the written trajectory agrees
    rc = main(["eval", "--relations", str(data_dir / LOGS / "aces.relations"), str(out / "trajectory_odometry.tum"),
               "-o", str(tmp_path / "ev")])
    assert rc == 0
    ev = json.loads((tmp_path / "ev" / "metrics.json").read_text())["relations"]
    got = next(iter(ev.values()))["translation"]["mean_m"]
    assert got == pytest.approx(m["relations"]["odometry_only"]["translation"]["mean_m"], rel=1e-6)


def test_map_command_lod_viewer_is_part_of_the_output_set(data_dir, tmp_path):
    """`mapfuse map --lod`: the written map as an octree (every map point in one leaf) with both trajectories,
    inside the results folder's manifest."""
    from mapfuse.cli.main import main
    from mapfuse.io import read_cloud
    from mapfuse.io.outputs import verify_manifest
    from mapfuse.lod.potree import PotreeReader

    out = tmp_path / "aces"
    assert main(["map", str(data_dir / LOGS / "aces.clf.bz2"), "-o", str(out), "--max-scans", "300", "--no-loops",
                 "--no-progress", "--lod"]) == 0
    reader = PotreeReader(out / "viewer/lod")
    assert sum(n.count for n in reader.nodes if n.leaf) == len(read_cloud(out / "map.ply"))
    config = json.loads((out / "viewer/config.json").read_text())
    assert [t["name"] for t in config["trajectories"]] == ["mapfuse (optimised)", "odometry"]
    assert len(config["trajectories"][0]["positions"]) == 300
    names = {f["name"] for f in verify_manifest(out)["files"]}
    assert "viewer/lod/octree.bin" in names and "map.ply" in names


def test_map_command_rejects_bad_input(tmp_path, capsys):
    from mapfuse.cli.main import main

    assert main(["map", str(tmp_path / "missing.clf"), "-o", str(tmp_path / "o")]) != 0
    (tmp_path / "junk.clf").write_text("FLASER 3 1 2\nFLASER x\n")
    assert main(["map", str(tmp_path / "junk.clf"), "-o", str(tmp_path / "o2")]) != 0
    err = capsys.readouterr().err
    assert "error" in err and not (tmp_path / "o2").exists()


def test_localize_on_the_prior_map_of_the_same_area(data_dir, aces_mapped, aces_relations, tmp_path):
    """Track scans 2000-2999 in the map of scans 1800-2999 from a perturbed start found by the search.

    The map is one pass of the corridor: a map of all 3000 scans overlays passes whose residual
    misalignment doubles walls, and tracking in it gets lost (see BENCHMARKS.md).
    """
    import dataclasses

    from mapfuse.cli.main import main
    from mapfuse.io import write_cloud
    from mapfuse.mapping.planar.outputs import map_cloud_2d

    log, res = aces_mapped
    kf = res.odometry.keyframes
    # loop-closed poses (measured, bench/localize_aces.py: 0 of 1000 failed, inliers 0.99)
    one_pass = dataclasses.replace(res, odometry=dataclasses.replace(res.odometry, keyframes=kf[kf >= 1800]))
    write_cloud(tmp_path / "prior.ply", map_cloud_2d(one_pass, 0.05))
    start = 2000
    x, y, yaw = res.poses[start]
    sub = tmp_path / "part.clf"
    # the scans from `start` on, as their own CARMEN log (real lines of the ACES log)
    lines, k = [], 0
    with bz2.open(data_dir / LOGS / "aces.clf.bz2", "rt") as fh:
        for line in fh:
            if line.startswith("FLASER"):
                if start <= k < ACES_SUBSET:
                    lines.append(line.rstrip("\n"))
                k += 1
    _write_log(sub, lines)
    out = tmp_path / "loc"
    rc = main(["localize", "--map", str(tmp_path / "prior.ply"), str(sub), "--initial", str(x + 0.4), str(y - 0.3),
               str(yaw + 0.08), "--search-radius", "1.0", "-o", str(out)])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["initial_search"]["accepted"] and m["events"]["registration_failed"] <= 3  # of 1000
    assert m["inlier_fraction"]["median"] > 0.9 and "correction_gated" in m["events"]
    tum = np.loadtxt(out / "trajectory.tum")
    # the localised poses agree with the mapping's own poses of the same scans (measured: 8.0 cm median, at
    # most 0.93 m, 261 corrections gated; without the gate, on this round's libraries, 11 cm and up to 7.8 m
    # after a jump along the corridor at scan 2585; earlier rounds 6.9 cm / 1.04 m without it)
    ref = res.poses[start:ACES_SUBSET]
    d = np.hypot(tum[:, 1] - ref[:, 0], tum[:, 2] - ref[:, 1])
    assert np.median(d) < 0.1 and d.max() < 1.6
    rel = _subset_relations(aces_relations, log.subset(slice(start, ACES_SUBSET)))
    yaw_l = 2 * np.arctan2(tum[:, 6], tum[:, 7])
    loc = relation_metric(Trajectory(tum[:, 0], planar_to_se3(np.column_stack([tum[:, 1], tum[:, 2], yaw_l]))), rel)
    odo = relation_metric(Trajectory(log.stamps, planar_to_se3(res.odometry_poses)), rel)
    # measured: localised 0.067 m / 0.68 deg (round 1: 0.071 m / 0.72 deg; last round's regression: 0.108 m /
    # 1.25 deg), predicted by the odometry's increments and held to them by a prior (without: 0.085 m /
    # 0.83 deg on this map); the odometry 0.026 m / 0.37 deg: tracking in a fixed map is still worse
    assert loc.translation["mean_m"] < 0.08 and loc.rotation["mean_deg"] < 0.8
    assert odo.translation["mean_m"] < loc.translation["mean_m"] + 0.05


def test_map_ground_truth_and_eval_on_a_log_whose_stamps_step_back(data_dir, tmp_path, capsys):
    """The first 300 scans of the Intel log (real: its host clock steps back 13 times in them, up to 0.7 s):
    `mapfuse map --ground-truth` and `mapfuse eval --assoc index` run on the map's own trajectory, which
    keeps the scans' stamps in log order; time association refuses it with a clear error."""
    from mapfuse.cli.main import main
    from mapfuse.io import write_trajectory

    lines = []
    with bz2.open(data_dir / LOGS / "intel.clf.bz2", "rt") as fh:
        for line in fh:
            if line.startswith("FLASER"):
                lines.append(line.rstrip("\n"))
                if len(lines) == 300:
                    break
    log = read_carmen(_write_log(tmp_path / "intel300.clf", lines))
    assert log.stamp_backsteps == 13
    # the log's wheel odometry, one pose per scan with the scan's stamp, as the reference
    wheel = Trajectory(log.stamps, planar_to_se3(log.odometry))
    write_trajectory(tmp_path / "wheel.tum", wheel, "tum")
    out = tmp_path / "intel"
    rc = main(["map", str(tmp_path / "intel300.clf"), "-o", str(out), "--no-loops", "--no-progress",
               "--ground-truth", str(tmp_path / "wheel.tum")])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["ate"]["association"] == "index" and m["ate"]["matched_poses"] == 300
    assert m["ate"]["ate"]["rmse_m"] < 0.5  # scan matching vs wheel odometry over ~300 scans
    tum = np.loadtxt(out / "trajectory.tum")
    assert np.array_equal(tum[:, 0], np.round(log.stamps, 6)) or np.allclose(tum[:, 0], log.stamps, atol=1e-6)
    # a reference at another rate (every 3rd pose, in stamp order) pairs by time with the scans sorted
    order = np.argsort(log.stamps, kind="stable")[::3]
    write_trajectory(tmp_path / "wheel_sorted.tum", Trajectory(log.stamps[order], planar_to_se3(log.odometry[order])),
                     "tum")
    rc = main(["map", str(tmp_path / "intel300.clf"), "-o", str(tmp_path / "intel_t"), "--no-loops",
               "--no-progress", "--ground-truth", str(tmp_path / "wheel_sorted.tum")])
    assert rc == 0
    mt = json.loads((tmp_path / "intel_t" / "metrics.json").read_text())["ate"]
    assert mt["association"].startswith("time") and mt["matched_poses"] >= 90
    assert mt["ate"]["rmse_m"] == pytest.approx(m["ate"]["ate"]["rmse_m"], abs=0.05)
    capsys.readouterr()
    rc = main(["eval", str(tmp_path / "wheel.tum"), str(out / "trajectory.tum"), "--assoc", "index"])
    assert rc == 0
    rc = main(["eval", str(tmp_path / "wheel.tum"), str(out / "trajectory.tum")])
    assert rc != 0 and "not non-decreasing" in capsys.readouterr().err


def _flaser_slice(data_dir, name, start, stop):
    out, k = [], 0
    with bz2.open(data_dir / LOGS / f"{name}.clf.bz2", "rt") as fh:
        for line in fh:
            if line.startswith("FLASER"):
                if start <= k < stop:
                    out.append(line.rstrip("\n"))
                k += 1
                if k >= stop:
                    break
    return out


@pytest.fixture(scope="session")
def aces_one_pass_map(aces_mapped, tmp_path_factory):
    """The map of one pass of the corridor (keyframes 1500-2999 placed by the odometry), as a prior map."""
    import dataclasses

    from mapfuse.io import write_cloud
    from mapfuse.mapping.planar.outputs import map_cloud_2d

    log, res = aces_mapped
    kf = res.odometry.keyframes
    one_pass = dataclasses.replace(res, poses=res.odometry_poses,
                                   odometry=dataclasses.replace(res.odometry, keyframes=kf[kf >= 1500]))
    path = tmp_path_factory.mktemp("prior") / "prior.ply"
    write_cloud(path, map_cloud_2d(one_pass, 0.05))
    return path


def test_localize_without_initial_pose_searches_the_whole_map(data_dir, aces_mapped, aces_one_pass_map, tmp_path):
    """No --initial: the first pose of ACES scans 2000-2199 is found over the whole prior map (~50 x 80 m,
    every heading) and the track follows the mapping's own poses."""
    from mapfuse.cli.main import main

    log, res = aces_mapped
    sub = _write_log(tmp_path / "part.clf", _flaser_slice(data_dir, "aces", 2000, 2200))
    out = tmp_path / "loc"
    assert main(["localize", "--map", str(aces_one_pass_map), str(sub), "-o", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    found = np.array(m["initial_search"]["pose"])
    ref = res.odometry_poses[2000]
    # measured: 4.5 cm, 0.1 deg from the mapping's pose; the second-best place scores 0.60 of 0.96; this map
    # asks for ~3 M exhaustive hypotheses, so branch and bound searches it (search "auto")
    assert m["initial_search"]["search"] == "branch_and_bound"
    assert np.hypot(*(found[:2] - ref[:2])) < 0.15 and abs(np.rad2deg(found[2] - ref[2])) < 1.5
    assert m["initial_search"]["second_score"] < 0.9 * m["initial_search"]["score"]
    tum = np.loadtxt(out / "trajectory.tum")
    d = np.hypot(tum[:, 1] - res.odometry_poses[2000:2200, 0], tum[:, 2] - res.odometry_poses[2000:2200, 1])
    assert np.median(d) < 0.1


def test_global_localisation_refuses_a_place_the_map_does_not_hold(data_dir, aces_one_pass_map, tmp_path, capsys):
    """Intel's first scans (another building) on the ACES map: an error, never a confidently wrong pose."""
    from mapfuse.cli.main import main

    sub = _write_log(tmp_path / "intel.clf", _flaser_slice(data_dir, "intel", 0, 20))
    out = tmp_path / "loc"
    assert main(["localize", "--map", str(aces_one_pass_map), str(sub), "-o", str(out)]) != 0
    assert "global localisation" in capsys.readouterr().err and not out.exists()


@pytest.mark.parametrize("key", ["localize_gate_sigmas", "localize_prior_sigma_m"])
def test_localize_rejects_a_gate_or_prior_that_is_not_positive(data_dir, aces_one_pass_map, tmp_path, capsys, key):
    """A zero or negative gate would hold every scan on its odometry without a word: one line naming the key,
    a non-zero exit and no output folder."""
    from mapfuse.cli.main import main

    sub = _write_log(tmp_path / "part.clf", _flaser_slice(data_dir, "aces", 2000, 2010))
    (tmp_path / "bad.yaml").write_text(f"{key}: -1\n")
    out = tmp_path / "loc"
    assert main(["localize", "--map", str(aces_one_pass_map), str(sub), "--initial", "0", "0", "0",
                 "--config", str(tmp_path / "bad.yaml"), "-o", str(out)]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"Odometry2DConfig.{key}: must be > 0" in err[0] and not out.exists()


def test_point_grid_searches_equal_the_kd_tree_on_a_real_map(aces_mapped):
    """The compiled grid searches (odometry, loops, localisation) are exact: the same neighbours as scipy's
    KD-tree, on the ACES map and the points of scans placed near it, at the radii the matcher uses."""
    from scipy.spatial import cKDTree

    from mapfuse.mapping.planar.grid import PointGrid2D
    from mapfuse.mapping.planar.loops import DistanceField
    from mapfuse.mapping.planar.outputs import map_cloud_2d

    log, res = aces_mapped
    pts = map_cloud_2d(res, 0.05).points[:, :2]
    q = np.vstack([res.odometry.scan_points[k] for k in res.odometry.keyframes[::50]]).astype(float)
    q = q + np.array([0.03, -0.02])  # off the map points themselves
    tree, grid = cKDTree(pts), PointGrid2D(pts, 0.25)
    for r in (0.1, 0.3, 1.0):
        d_ref, i_ref = tree.query(q, distance_upper_bound=r)
        i, d = grid.nearest(q, r)
        assert np.array_equal(i, np.where(np.isfinite(d_ref), i_ref, -1))
    d_ref, _ = tree.query(q, k=7, distance_upper_bound=0.5)
    _, d = grid.knn(q, 7, 0.5)
    assert np.allclose(np.where(np.isfinite(d), d, -1), np.where(np.isfinite(d_ref), d_ref, -1))
    field = DistanceField(pts, 0.1, 1.0)
    hyps = np.column_stack([res.poses[::300, 0], res.poses[::300, 1], res.poses[::300, 2]])
    assert np.allclose(field.score(q[:300], hyps, 0.2), field.score_numpy(q[:300], hyps, 0.2))


def test_odometry_at_the_scan_stamps_agrees_with_scan_matching(aces_mapped):
    """ACES's FLASER lines carry the last ODOM message received; interpolated at the scan stamps (and at the
    estimated laser-to-odometry offset) the wheel yaw increments agree better with the scan matcher's."""
    from mapfuse.core.se2 import wrap
    from mapfuse.mapping.planar.scan_time_odometry import estimate_time_offset, odometry_at_scan_stamps

    log, res = aces_mapped
    assert log.odom_messages is not None and len(log.odom_messages) > len(log)
    interp, n = odometry_at_scan_stamps(log, 0.5)
    assert n >= 0.99 * len(log)
    assert abs(res.odometry.events["odometry_at_scan_stamp"] - n) <= 5  # the mapping's are at the shifted stamps

    def yaw_rms(p):
        return np.degrees(np.sqrt(np.mean(wrap(np.diff(res.odometry.poses[:, 2]) - np.diff(p[:, 2])) ** 2)))

    # the scans before the 3 s dropout at scan 2944, across which the interpolated wheel yaw is wrong (-60 deg
    # in the 0.16 s after it; the odometry's recovery gives -83 deg across the gap, +4 deg after it): one such
    # step rules the rms of the yaw disagreement
    k = 2900
    off, rms, rms0 = estimate_time_offset(log.subset(slice(0, k)), res.odometry.poses[:k], 0.25, 0.0125, 0.5)
    # measured on these 3000 scans: FLASER copy 0.75 deg, at the stamps 0.63, at the offset (-0.08 s) 0.40
    assert yaw_rms(interp) < yaw_rms(log.odometry) - 0.05
    assert np.degrees(rms) < np.degrees(rms0) - 0.1 and -0.15 < off < -0.03
    # the mapping's own estimate, from its first pass over 1000 scans (measured -0.092 s)
    assert abs(res.odometry.events["odometry_time_offset_s"] - off) < 0.03


def test_odometry_interpolation_never_pairs_across_a_clock_step(data_dir, tmp_path):
    """Intel's host clock steps back (real, first 1500 scans with their ODOM lines): a scan is interpolated
    only between the ODOM messages next to it in the log, so it stays near its FLASER odometry; a log without
    ODOM lines keeps the FLASER odometry untouched."""
    from mapfuse.mapping.planar.scan_time_odometry import odometry_at_scan_stamps

    lines, k = [], 0
    with bz2.open(data_dir / LOGS / "intel.clf.bz2", "rt") as fh:
        for line in fh:
            if line.startswith("FLASER"):
                k += 1
            if line.startswith(("FLASER", "ODOM")):
                lines.append(line.rstrip("\n"))
            if k == 1500:
                break
    log = read_carmen(_write_log(tmp_path / "intel.clf", lines))
    assert np.any(np.diff(log.odom_messages[:, 0]) < 0)  # the ODOM clock steps back too
    interp, n = odometry_at_scan_stamps(log, 0.5)
    assert n > 0.8 * len(log)  # measured 1304 of 1500; the others have no bracketing pair next to them
    step = np.hypot(*np.diff(log.odometry[:, :2], axis=0).T)
    moved = np.hypot(*(interp[:, :2] - log.odometry[:, :2]).T)
    assert moved.max() < 3 * step.max() + 0.05  # within about one message of motion, never across the log
    flaser_only = read_carmen(_write_log(tmp_path / "intel_flaser.clf", [ln for ln in lines if ln.startswith("FLASER")]))
    same, n0 = odometry_at_scan_stamps(flaser_only, 0.5)
    assert n0 == 0 and np.array_equal(same, flaser_only.odometry)


def test_branch_and_bound_finds_the_exhaustive_searchs_best(data_dir, aces_mapped, aces_one_pass_map):
    """Branch and bound over the real one-pass ACES map returns exactly the best (and the best rival) of the
    exhaustive score over every free cell and heading, and global localisation with it finds ACES 2000 where
    the mapping put it; Intel's first scans are refused as with the exhaustive search."""
    from mapfuse.core.errors import InputError
    from mapfuse.io import read_cloud
    from mapfuse.mapping.planar.branch_bound import branch_and_bound
    from mapfuse.mapping.planar.config import GlobalLocalization2DConfig
    from mapfuse.mapping.planar.global_localize import global_localize, query_points
    from mapfuse.mapping.planar.grid import field_scores
    from mapfuse.mapping.planar.loops import DistanceField

    log, res = aces_mapped
    m = read_cloud(aces_one_pass_map).points[:, :2]
    part = log.subset(slice(2000, 2200))
    q = query_points(part, Odometry2DConfig(), 10)
    q = q[:: max(1, len(q) // 60)]
    field = DistanceField(m, 0.4, margin=0.4)  # coarse enough for the exhaustive reference to stay cheap
    grid = field.score_grid(0.4)
    free = field.dist >= 0.2
    yaws = np.deg2rad(np.arange(-180.0, 180.0, 6.0))
    best, score, rival, rival_score, scored = branch_and_bound(grid, field.origin, field.res, free, q, yaws, 5, 1.0)
    ii, jj = np.nonzero(free)
    xy = np.column_stack([ii, jj]) * field.res + field.origin + field.res / 2
    hyps = np.column_stack([np.repeat(xy, len(yaws), axis=0), np.tile(yaws, len(xy))])
    all_scores = field_scores(grid, float(field.origin[0]), float(field.origin[1]), field.res, q, hyps)
    k = int(np.argmax(all_scores))
    assert score == pytest.approx(all_scores[k], abs=1e-12) and np.allclose(best, hyps[k])
    far = np.hypot(*(hyps[:, :2] - hyps[k, :2]).T) >= 1.0
    assert rival_score == pytest.approx(all_scores[far].max(), abs=1e-12)
    assert scored < len(hyps) / 4  # a fraction of the exhaustive count
    g = GlobalLocalization2DConfig(search="branch_and_bound")
    found = global_localize(part, m, Odometry2DConfig(), g)
    ref = res.odometry_poses[2000]
    assert np.hypot(*(found.pose[:2] - ref[:2])) < 0.15 and abs(np.rad2deg(found.pose[2] - ref[2])) < 1.5
    intel = read_carmen(_write_log(aces_one_pass_map.parent / "intel.clf",
                                   _flaser_slice(data_dir, "intel", 0, 20)))
    with pytest.raises(InputError, match="global localisation"):
        global_localize(intel, m, Odometry2DConfig(), g)


def _with_wrong_loop(res, offset_m: float, robust: str):
    """The mapped graph from its odometry poses, with one wrong loop between two keyframes 500 keyframes
    apart: their relative pose in the map shifted by ``offset_m`` along the first one's heading (a look-alike
    stretch of corridor), with the confidence of the map's first true loop."""
    from mapfuse.core.se2 import between
    from mapfuse.mapping.posegraph import Edge, PoseGraph

    kfs = res.odometry.keyframes
    a, b = int(kfs[300]), int(kfs[800])
    true_loop = next(e for e in res.graph.edges if e.kind == "loop")
    wrong = Edge(a, b, between(res.poses[a], res.poses[b]) + np.array([offset_m, 0.0, 0.0]),
                 true_loop.information.copy(), "loop", robust, true_loop.robust_scale)
    poses = {i: res.odometry_poses[i].copy() for i in range(len(res.odometry_poses))}
    return PoseGraph(2, poses, [*res.graph.edges, wrong]), wrong


def test_a_wrong_loop_is_removed_and_the_map_it_breaks_is_flagged(aces_mapped):
    """On the ACES map of the first 3,000 scans: a wrong loop 6 m off is removed after the optimisation and
    the map is as without it; one 3 m off lies within what 1,300 scans of odometry allow (the residual check
    cannot see it), and forced in it breaks the map: the map-quality check flags that, not the good map
    (measured, whole map / worst window: good 0.024 / 0.078, broken 0.041 / 0.191; window limit 0.15)."""
    from mapfuse.mapping.planar.mapper import optimise_with_loop_check
    from mapfuse.mapping.planar.quality import map_quality_2d
    from mapfuse.mapping.posegraph import optimize

    log, res = aces_mapped
    cfg = MapConfig()
    assert res.quality is not None and not res.quality["poor"], res.quality
    graph, wrong = _with_wrong_loop(res, 6.0, cfg.loops2d.robust_kernel)
    opt, removed = optimise_with_loop_check(graph, cfg, [])
    assert removed == 1 and all(e is not wrong for e in graph.edges)
    checked = np.array([opt.graph.poses[i] for i in range(len(log))])
    assert np.hypot(*(checked[:, :2] - res.poses[:, :2]).T).max() < 0.01
    forced, _ = _with_wrong_loop(res, 3.0, "none")
    broken = optimize(forced)
    broken_poses = np.array([broken.graph.poses[i] for i in range(len(log))])
    assert np.hypot(*(broken_poses[:, :2] - res.poses[:, :2]).T).max() > 2.0
    q = map_quality_2d(log, broken_poses, res.odometry.keyframes, cfg.quality2d, cfg.odometry2d.min_range,
                       cfg.odometry2d.max_range)
    assert q["poor"] and "broken" in q["warning"], (q["conflict_fraction"], q["worst_window_conflict_fraction"],
                                                    res.quality["conflict_fraction"],
                                                    res.quality["worst_window_conflict_fraction"])
    assert q["worst_window_conflict_fraction"] > 2 * res.quality["worst_window_conflict_fraction"]


def test_a_map_the_quality_check_calls_broken_is_written_and_exits_unreliable(data_dir, tmp_path, capsys):
    """`mapfuse map` with a quality limit no map meets (a config key, as a user could set it): the results
    folder is written with the verdict in metrics.json, the warning is on stderr and the exit code is 3."""
    from mapfuse.cli.common import EXIT_UNRELIABLE
    from mapfuse.cli.main import main

    cfg = tmp_path / "strict.yaml"
    cfg.write_text("quality2d:\n  max_window_conflict_fraction: 0.0\n")
    out = tmp_path / "aces"
    rc = main(["map", str(data_dir / LOGS / "aces.clf.bz2"), "-o", str(out), "--max-scans", "300", "--no-loops",
               "--no-progress", "--config", str(cfg)])
    assert rc == EXIT_UNRELIABLE
    m = json.loads((out / "metrics.json").read_text())
    assert m["map_quality"]["poor"] and (out / "map.ply").is_file() and (out / "report.html").is_file()
    assert "map looks broken" in capsys.readouterr().err


def test_wheel_noise_is_measured_on_the_log(data_dir, aces_mapped):
    """ACES's wheels, at the scan stamps, agree with the scan matcher within the configured floors, which stay;
    mit-csail's are FLASER copies a period late: their measured floors are several times the configured."""
    from mapfuse.mapping.planar.mapper import measured_wheel_floors

    pg = MapConfig().posegraph
    _, res = aces_mapped
    used = res.odometry.events["wheel_sigma_floors"]
    assert used["used_m"] == pg.wheel_sigma_floor_m and used["used_deg"] == pytest.approx(
        np.degrees(pg.wheel_sigma_floor_rad), abs=1e-3)
    assert used["measured_deg"] < np.degrees(pg.wheel_sigma_floor_rad)
    mit = read_carmen(data_dir / LOGS / "mit-csail.clf.bz2").subset(slice(0, 600))
    odo = run_odometry2d(mit, Odometry2DConfig())
    floor_m, floor_rad = measured_wheel_floors(odo.poses, mit.odometry, pg, np.ones(len(mit), dtype=bool))
    assert floor_m > 3 * pg.wheel_sigma_floor_m and floor_rad > 1.5 * pg.wheel_sigma_floor_rad


def test_odometry_recovers_from_a_turn_the_wheels_got_wrong(data_dir):
    """mit-csail scans 1450-1699: the FLASER odometry stands still for four scans, then turns 85 deg in one
    (scan 1584). ICP from that prediction settles on a wrong pose; the recovery searches the poses around the
    prediction, and the scans through the turn land on the walls the scans before it saw (measured: 91% and
    76% of the points of the turn's first and third scan within 10 cm of them; without it 9% and 12%)."""
    import dataclasses

    from scipy.spatial import cKDTree

    log = read_carmen(data_dir / LOGS / "mit-csail.clf.bz2").subset(slice(1450, 1700))
    assert abs(log.odometry[134, 2] - log.odometry[133, 2]) > np.radians(80)

    def placed(i, poses):
        return _placed(log.points(i, 0.05, 40.0), poses[i])

    for recovery in (True, False):
        odo = run_odometry2d(log, dataclasses.replace(Odometry2DConfig(), recovery=recovery))
        assert (odo.events.get("recovered", 0) >= 1) == recovery
        before = cKDTree(np.vstack([placed(i, odo.poses) for i in range(120, 134)]))
        on_walls = [np.mean(before.query(placed(j, odo.poses))[0] < 0.1) for j in (134, 136)]
        if recovery:
            assert min(on_walls) > 0.6, on_walls
        else:
            assert max(on_walls) < 0.3, on_walls


def test_wheels_that_contradict_the_scan_matcher_are_left_out(data_dir):
    """fr079 scans 800-1000: the wheels count forward while the scan matcher sees the robot back up (0.1 m a
    scan, 20-40 sigma apart). Fused anyway, the chain's own map contradicts itself (scan points where its
    other scans saw free space; over scans 800-1200: 0.078 fused, 0.013 for the scan matches alone); with
    those wheel increments gated out it is within 0.01 of the scan matches alone."""
    import dataclasses

    from mapfuse.mapping.planar.mapper import odometry_graph, time_aligned_log
    from mapfuse.mapping.planar.quality import map_conflicts

    cfg = MapConfig()
    log, at_stamp, _ = time_aligned_log(read_carmen(data_dir / LOGS / "fr079.clf.bz2").subset(slice(0, 1000)), cfg)
    odo = run_odometry2d(log, cfg.odometry2d, None, at_stamp)

    def conflicts(poses):
        scans = []
        for i in range(800, 1000, 2):
            c, s = np.cos(poses[i, 2]), np.sin(poses[i, 2])
            R = np.array([[c, s], [-s, c]])
            scans.append((log.sensor_origin(i) @ R + poses[i, :2], log.points(i, 0.05, 40.0) @ R + poses[i, :2]))
        return map_conflicts(scans, cfg.quality2d)["conflict_fraction"]

    chains = {}
    ungated = 1e12  # sigmas: no wheel increment is that far off (the config refuses inf)
    for gate in (cfg.posegraph.wheel_gate_sigmas, ungated):
        c = dataclasses.replace(cfg, posegraph=dataclasses.replace(cfg.posegraph, wheel_gate_sigmas=gate))
        events = {}
        g = odometry_graph(odo.poses, odo.covariances, c, log.odometry, None, events)
        chains[gate] = (np.array([g.poses[i] for i in range(len(log))]), events["wheel_increments_gated"])
    (gated, n_gated), (fused, n_fused) = chains[cfg.posegraph.wheel_gate_sigmas], chains[ungated]
    assert n_gated > 10 and n_fused == 0
    scan_only = conflicts(odo.poses)
    assert conflicts(gated) < scan_only + 0.01
    assert conflicts(fused) > conflicts(gated) + 0.03


def test_the_quality_check_uses_rays_as_long_as_the_logs_beams_allow(data_dir, aces):
    """The check's longest ray follows the log's own beam step (a beam two cells wide): 11.5 m for ACES's
    1-deg beams and fr-clinic's ROBOTLASER1 field, 23 m for fr079's 0.5-deg beams; never past max_ray_m."""
    import dataclasses

    from mapfuse.mapping.planar.quality import beam_step, max_ray_length

    q = MapConfig().quality2d
    fr079 = read_carmen(data_dir / LOGS / "fr079.clf.bz2").subset(slice(0, 10))
    clinic = read_carmen(data_dir / LOGS / "fr-clinic_robotlaser.clf.bz2").subset(slice(0, 10))
    assert max_ray_length(q, beam_step(aces)) == pytest.approx(2 * 0.1 / np.radians(1.0), rel=1e-3)
    assert max_ray_length(q, beam_step(clinic)) == pytest.approx(2 * 0.1 / np.radians(1.0), rel=1e-3)
    assert max_ray_length(q, beam_step(fr079)) == pytest.approx(2 * 0.1 / np.radians(0.5), rel=1e-3)
    assert max_ray_length(dataclasses.replace(q, max_ray_m=8.0), beam_step(fr079)) == 8.0
