"""`mapfuse anchor`: real SLAM trajectories (evo_trajectories: ORB-SLAM monocular keyframes on TUM fr2_desk
and fr1_xyz, OpenVINS on EuRoC V1_01, ORB-SLAM on KITTI 00) fitted to their ground truth used as 1 Hz position
fixes, moved into projected coordinates (UTM zone 32 range, rotated 30 deg). The multipath jumps and the NMEA
file are made from those fixes (no real GNSS log is in ../shared/data), and say so."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mapfuse.core import transforms as tf
from mapfuse.core.alignment import umeyama
from mapfuse.core.errors import InputError
from mapfuse.eval.association import associate
from mapfuse.io import read_trajectory
from mapfuse.jobs.anchor import AnchorConfig, Positions, fit_anchor, read_positions

G = tf.translation_matrix([500_000.0, 5_500_000.0, 100.0]) @ tf.make_transform(tf.euler_zyx_to_matrix(0, 0, np.radians(30)))
CASES = {"fr2_desk": ("fr2_desk_groundtruth.txt", "fr2_desk_ORB_kf_mono.txt", None),
         "fr1_xyz": ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-ORB_kf_mono.txt", None),
         "V101": ("V101_gt.txt", "V101_openvins.txt", None),
         "KITTI00": ("KITTI_00_gt.txt", "KITTI_00_ORB.txt", "KITTI_00_gt_times.txt")}


def load(data_dir, name):
    d = data_dir / "evo_trajectories"
    g, e, times = CASES[name]
    if times:
        ts = np.loadtxt(d / times)
        return read_trajectory(d / g, "kitti", timestamps=ts), read_trajectory(d / e, "kitti", timestamps=ts)
    return read_trajectory(d / g), read_trajectory(d / e)


def fixes(gt):
    step = max(1, int(round(1.0 / np.median(np.diff(gt.timestamps)))))
    return gt.select(slice(0, None, step)).transformed(G)


@pytest.mark.parametrize("name", list(CASES))
def test_fit_matches_the_least_squares_answer_and_ignores_jumps(data_dir, name):
    gt, est = load(data_dir, name)
    fix = fixes(gt)
    clean = fit_anchor(est, Positions(fix.timestamps, fix.positions, "gt"))
    p = clean.metrics["positions"]
    assert p["matched"] >= 15 and p["outliers"] <= max(1, p["matched"] // 50)
    # without jumps the robust steps keep the least-squares answer on the same fixes ...
    from mapfuse.eval.association import interpolate_poses

    poses, _ = interpolate_poses(est, fix.timestamps[clean.matched], AnchorConfig().max_gap_s)
    same = umeyama(poses[:, :3, 3], fix.positions[clean.matched], with_scale=True)
    assert tf.transform_errors(clean.T_crs_map, same)["rotation_error_deg"] < 0.05 or p["outliers"]
    # ... and the scale of evo's Sim(3) alignment over every pose pair (1 Hz fixes carry the same scale)
    a = associate(gt.transformed(G), est, "interpolate", 0.02)
    ref = umeyama(a.estimate.positions, a.reference.positions, with_scale=True)
    assert tf.transform_errors(clean.T_crs_map, ref)["scale_error"] < 0.03  # fr1_xyz: 18 fixes over 0.5 m: 2 %
    # jumps of 5-30 m on a sixth of the fixes (multipath, made here): every one flagged, the fit unmoved
    rng = np.random.default_rng(3)
    bad = rng.choice(len(fix), len(fix) // 6, replace=False)
    moved = fix.positions.copy()
    moved[bad] += rng.uniform(5, 30, (len(bad), 3)) * rng.choice([-1, 1], (len(bad), 3))
    hit = fit_anchor(est, Positions(fix.timestamps, moved, "gt + jumps"))
    flagged = set(hit.matched[~hit.inliers].tolist())
    assert set(bad[np.isin(bad, hit.matched)].tolist()) <= flagged
    assert len(flagged) <= len(bad) + max(1, p["matched"] // 50)
    assert tf.transform_errors(hit.T_crs_map, clean.T_crs_map)["rotation_error_deg"] < 0.2
    assert hit.metrics["residuals"]["rmse"] < 1.2 * clean.metrics["residuals"]["rmse"] + 0.01


def test_cli_nmea_and_csv_give_the_same_map_in_the_crs(tmp_path, data_dir, capsys):
    import laspy
    import pyproj

    from mapfuse.cli.main import main
    from mapfuse.io import read_cloud

    gt, est = load(data_dir, "fr2_desk")
    fix = fixes(gt)
    (tmp_path / "fixes.csv").write_text("timestamp,easting,northing,height\n" + "".join(
        f"{t!r},{x!r},{y!r},{z!r}\n" for t, (x, y, z) in zip(fix.timestamps.tolist(), fix.positions.tolist())))
    # the same fixes as a receiver would send them: GGA (latitude / longitude, MSL height + geoid separation),
    # RMC for the date, checksums; written here from the fixes (no real NMEA log in ../shared/data)
    to_ll = pyproj.Transformer.from_crs("EPSG:32632", "EPSG:4979", always_xy=True)
    lon, lat, h = to_ll.transform(*fix.positions.T)
    lines = []
    for t, lo, la, hh in zip(fix.timestamps, lon, lat, h):
        day = int(t // 86400) * 86400
        sod = t - day
        hms = f"{int(sod // 3600):02d}{int(sod % 3600 // 60):02d}{sod % 60:09.6f}"
        date = __import__("time").strftime("%d%m%y", __import__("time").gmtime(day))
        lat_s = f"{int(la):02d}{(la - int(la)) * 60:010.7f}"
        lon_s = f"{int(lo):03d}{(lo - int(lo)) * 60:010.7f}"
        for body in (f"GPRMC,{hms},A,{lat_s},N,{lon_s},E,0.0,0.0,{date},,,A",
                     f"GPGGA,{hms},{lat_s},N,{lon_s},E,4,12,0.8,{hh - 47.5:.4f},M,47.5,M,,"):
            check = 0
            for ch in body:
                check ^= ord(ch)
            lines.append(f"${body}*{check:02X}")
    lines.insert(3, "$GPGGA,garbled*00")  # a sentence with a wrong checksum is skipped
    (tmp_path / "fixes.nmea").write_text("\n".join(lines) + "\n")
    map_file = data_dir / "stanford_bunny_scans/data/bun000.ply"
    common = [str(map_file), str(data_dir / "evo_trajectories/fr2_desk_ORB_kf_mono.txt"), "--crs", "EPSG:32632"]
    assert main(["anchor", *common, "--positions", str(tmp_path / "fixes.csv"), "-o", str(tmp_path / "a")]) == 0
    assert main(["anchor", *common, "--positions", str(tmp_path / "fixes.nmea"), "-o", str(tmp_path / "b")]) == 0
    assert "positions matched" in capsys.readouterr().out
    ma, mb = (json.loads((tmp_path / d / "metrics.json").read_text()) for d in ("a", "b"))
    Ta, Tb = np.array(ma["T_crs_map"]), np.array(mb["T_crs_map"])
    assert tf.transform_errors(Ta, Tb)["translation_error"] < 0.002 and abs(ma["scale"] - mb["scale"]) < 1e-4
    with laspy.open(str(tmp_path / "a/map_anchored.las")) as fh:
        assert fh.header.parse_crs().to_epsg() == 32632
    moved = read_cloud(tmp_path / "a/map_anchored.las").points
    assert np.allclose(moved, tf.apply(Ta, read_cloud(map_file).points), atol=0.002)
    anchored = read_trajectory(tmp_path / "a/trajectory_anchored.tum")
    assert np.allclose(anchored.positions, tf.apply(Ta, est.positions), atol=1e-6)
    rows = (tmp_path / "a/residuals.csv").read_text().splitlines()
    assert rows[0].startswith("timestamp_s,dx") and len(rows) == ma["positions"]["matched"] + 1
    assert (tmp_path / "a/trajectory_anchored_wgs84.csv").exists()


def test_bad_positions_are_refused_with_one_line(tmp_path, data_dir, capsys):
    from mapfuse.cli.main import main

    gt, est = load(data_dir, "fr2_desk")
    fix = fixes(gt)
    line = fix.positions.copy()
    line[:, 1:] = line[0, 1:]  # a straight line: the rotation about it is free
    with pytest.raises(InputError, match="lie on a line"):
        fit_anchor(est, Positions(fix.timestamps, line + np.arange(len(line))[:, None] * [1, 0, 0], "line"))
    with pytest.raises(InputError, match="fall within the trajectory's time"):
        fit_anchor(est, Positions(fix.timestamps + 1e5, fix.positions, "late"))
    (tmp_path / "p.csv").write_text("t,x,y\n1,2,3\n")
    with pytest.raises(InputError, match="no z column"):
        read_positions(tmp_path / "p.csv")
    common = [str(data_dir / "stanford_bunny_scans/data/bun000.ply"),
              str(data_dir / "evo_trajectories/fr2_desk_ORB_kf_mono.txt"), "--positions", str(tmp_path / "p.csv")]
    for extra, says in ((["--crs", "EPSG:4326"], "not projected"), (["--crs", "EPSG:32632"], "no z column")):
        assert main(["anchor", *common, *extra, "-o", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err
        assert says in err and err.count("\n") == 1
        assert not (tmp_path / "out").exists()
    assert AnchorConfig().inlier_sigmas == 6.0
