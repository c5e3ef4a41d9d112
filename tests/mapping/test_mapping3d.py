"""3D mapping on real data: the bunny turntable loop, the slambook2 RGB-D frames, Scan Context loops on
scans cut from the real outdoor LiDAR pair, and bad input through `mapfuse map`."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import bunny_pose

from mapfuse.core import transforms as tf
from mapfuse.core.errors import InputError
from mapfuse.mapping.config import MapConfig, from_dict
from mapfuse.mapping.scan3d.config import Loop3DConfig, Odometry3DConfig
from mapfuse.mapping.scan3d.deskew import deskew, normalized_stamps
from mapfuse.mapping.scan3d.loops import LoopDetector3D, path_travel
from mapfuse.mapping.scan3d.odometry import Odometry3D
from mapfuse.synthetic.scan_cuts import cut_scans, loop_path

BUNNY = ["bun000", "bun045", "bun090", "bun180", "bun270", "bun315"]
SLAMBOOK_K = ["518", "519", "325.5", "253.5"]


def _err(T_est, T_true):
    E = tf.invert(T_true) @ T_est
    return float(np.degrees(np.linalg.norm(tf.so3_log(E[:3, :3])))), float(np.linalg.norm(E[:3, 3]))


def _run(argv):
    from mapfuse.cli.main import main

    return main(argv)



@pytest.fixture(scope="module")
def bunny_map(data_dir):
    from mapfuse.io import read_cloud
    from mapfuse.mapping.scan3d.mapper import map_scans

    d = data_dir / "stanford_bunny_scans/data"
    gt = np.array([bunny_pose(data_dir, n + ".ply") for n in BUNNY])
    # the turntable's nominal angles (the file names) about the vertical axis: an odometry prior that is
    # off by up to 11 deg and 5 cm (bun045 is at 34 deg, shifted), which the registration must correct
    prior = np.array([tf.make_transform(tf.euler_zyx_to_matrix(0, np.deg2rad(float(n[3:])), 0)) for n in BUNNY])
    cfg = from_dict(MapConfig, {
        "odometry3d": {"voxel_size": 0.003, "initial_threshold": 0.01, "global_registration": "always",
                       "window_keyframes": 1, "sensor_at_origin": False},
        "loops3d": {"up_axis": 1, "free_space": False, "sc_max_range": 0.12}})
    res = map_scans(((read_cloud(d / f"{n}.ply"), None) for n in BUNNY), np.arange(6.0), cfg, prior)
    return res, gt


def test_bunny_loop_closure_beats_odometry(bunny_map):
    res, gt = bunny_map
    assert len(res.poses) == 6
    accepted = [c for c in res.loops if c.accepted]
    assert any({c.query, c.candidate} == {5, 0} for c in accepted)  # the turn closes bun315 -> bun000
    for c in accepted:  # no false loop entered the graph (bun270 -> bun000, 90 deg apart: 0.55 deg, 0.8 mm)
        rot, trans = _err(np.array(c.relative_pose), tf.invert(gt[c.candidate]) @ gt[c.query])
        assert rot < 1.0 and trans < 0.002
    odo_rot, odo_t = _err(res.odometry_poses[-1], gt[-1])
    lc_rot, lc_t = _err(res.poses[-1], gt[-1])
    assert lc_rot < 0.6 * odo_rot and lc_t < 0.6 * odo_t  # measured: 0.45 -> 0.09 deg, 0.67 -> 0.16 mm
    assert res.optimization.final_cost < res.optimization.initial_cost
    for i in range(6):  # every scan registered within half a degree along the turn
        assert _err(res.poses[i], gt[i])[0] < 0.6


def test_rgbd_frames_against_reference_poses(data_dir, tmp_path):
    d = data_dir / "rgbd_5frames_slambook2"
    gt = tmp_path / "gt.tum"  # pose.txt is 'tx ty tz qx qy qz qw' per frame 1..5: as TUM with the frame number
    gt.write_text("".join(f"{i} {line}\n" for i, line in enumerate(d.joinpath("pose.txt").read_text().split("\n"), 1)
                          if line.strip()))
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("odometry3d:\n  global_registration: always\n")  # 0.2-0.7 m and up to 25 deg between frames
    out = tmp_path / "out"
    rc = _run(["map", str(d), "-o", str(out), "--intrinsics", *SLAMBOOK_K, "--depth-scale", "1000",
               "--ground-truth", str(gt), "--config", str(cfg), "--no-progress"])
    assert rc == 0
    for name in ("trajectory.tum", "trajectory.kitti", "map.ply", "posegraph.g2o", "loops.json", "metrics.json",
                 "report.html", "config.json"):
        assert (out / name).is_file(), name
    assert len([ln for ln in (out / "trajectory.tum").read_text().splitlines() if not ln.startswith("#")]) == 5
    m = json.loads((out / "metrics.json").read_text())
    # the reference itself is 5-13 cm uncertain in depth (its README)
    assert m["ate"]["ate"]["rmse_m"] < 0.05
    assert m["rpe"]["rotation"]["max_deg"] < 2.5
    assert m["scans"] == 5 and m["events"]["global_untrusted"] == 0


def test_real_lidar_pair_as_a_two_scan_sequence(data_dir, tmp_path):
    """The two consecutive real sweeps (PCD, named by their stamps): the odometry's second pose is the pair's
    reference T_target_source (itself ~1.5 cm / 0.2 deg uncertain, its README)."""
    from mapfuse.io import read_trajectory

    d = data_dir / "lidar_pair_koide_gicp/fast_gicp"
    out = tmp_path / "out"
    assert _run(["map", str(d / "*.pcd"), "-o", str(out), "--no-progress"]) == 0
    traj = read_trajectory(out / "trajectory.tum")
    np.testing.assert_allclose(traj.timestamps, [251370668.0, 251371071.0])
    rot, trans = _err(traj.poses[1], np.loadtxt(d / "relative.txt"))
    assert rot < 0.4 and trans < 0.04  # measured 0.17 deg / 2.4 cm


def test_scan_context_finds_a_revisit_on_cut_scans(environment):
    # first lap: 16 scans on a 6 m circle; then the place of scan 0 revisited 0.5 m further out, yawed 10 deg
    lap = loop_path(16, 6.0)
    revisit = loop_path(1, 6.5)[0] @ tf.make_transform(tf.euler_zyx_to_matrix(0, 0, np.deg2rad(10.0)))
    poses = np.concatenate([lap, revisit[None]])
    scans = cut_scans(environment, poses, 30.0, 20000, seed=3)
    det = LoopDetector3D(Loop3DConfig(proximity=False), voxel=0.5, max_range=30.0)
    for k, s in enumerate(scans):
        det.describe(k, s)
    dist, _ = path_travel(poses)
    found = det.candidates(16, np.arange(14), poses, dist)
    assert [j for j, *_ in found][:1] == [0]
    j, source, d, T0 = found[0]
    assert source == "scan_context" and d < 0.4
    chk = det.verify(16, 0, scans[16], scans[0], T0, source, d, np.eye(4))  # no pose estimate needed
    assert chk.accepted, chk.reason
    rot, trans = _err(np.array(chk.relative_pose), tf.invert(poses[0]) @ poses[16])
    assert rot < 0.5 and trans < 0.1


def test_cloud_folder_end_to_end_with_a_corrupt_scan(environment, tmp_path):
    from mapfuse.core.cloud import PointCloud
    from mapfuse.core.trajectory import Trajectory
    from mapfuse.io import write_cloud
    from mapfuse.io.trajectories import write_trajectory

    poses = loop_path(10, 8.0, turns=0.25)  # 12.6 m of arc, 9 deg per scan
    scans = cut_scans(environment, poses, 30.0, 15000, seed=5)
    folder = tmp_path / "scans"
    folder.mkdir()
    for i, s in enumerate(scans):
        write_cloud(folder / f"{i:06d}.npy", PointCloud(s))
    (folder / "000006.npy").write_bytes(b"\x93NUMPY broken")  # one unreadable scan in the sequence
    (folder / "times.txt").write_text("".join(f"{0.1 * i:.1f}\n" for i in range(10)))
    gt = tmp_path / "gt.tum"
    write_trajectory(gt, Trajectory(np.arange(10) * 0.1, poses), "tum")
    out = tmp_path / "out"
    assert _run(["map", str(folder), "-o", str(out), "--ground-truth", str(gt), "--no-progress",
                 "--map-format", "las"]) == 0
    assert (out / "map.las").is_file() and (out / "posegraph.g2o").read_text().count("VERTEX_SE3:QUAT") == 10
    m = json.loads((out / "metrics.json").read_text())
    assert m["events"]["skipped_scans"] == 1 and m["skipped_scans"][0]["scan"] == 6
    rows = [ln for ln in (out / "trajectory.tum").read_text().splitlines() if not ln.startswith("#")]
    assert len(rows) == 10 and rows[6].split()[0] == "0.6"  # one pose per input scan, the skipped one too
    assert m["ate"]["ate"]["rmse_m"] < 0.25  # the skipped scan stands at the constant-velocity prediction
    assert m["rpe_odometry"]["rotation"]["median_deg"] < 0.3


@pytest.mark.parametrize("case", ["empty", "mixed", "backwards", "file"])
def test_bad_sequences_fail_with_one_line(case, tmp_path, capsys, lidar_pair):
    from mapfuse.core.cloud import PointCloud
    from mapfuse.io import write_cloud

    folder = tmp_path / "s"
    folder.mkdir()
    pts = lidar_pair[0].points[::20]
    if case != "empty":
        write_cloud(folder / "a.npy", PointCloud(pts))
        write_cloud(folder / "b.npy", PointCloud(pts))
    if case == "mixed":
        write_cloud(folder / "c.ply", PointCloud(pts))
    if case == "backwards":
        (folder / "times.txt").write_text("2.0\n1.0\n")
    target = folder / "a.npy" if case == "file" else folder
    out = tmp_path / "out"
    rc = _run(["map", str(target), "-o", str(out), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0 and not out.exists()
    assert {"empty": "no point clouds", "mixed": "mixed cloud formats", "backwards": "not increasing",
            "file": "neither a CARMEN log"}[case] in err[-1]


def test_tum_layout_with_associations(data_dir, tmp_path):
    """The real slambook2 depth frames laid out as TUM (stamped names, associations.txt, rgb first)."""
    from mapfuse.mapping.sources.config import RGBDConfig
    from mapfuse.mapping.sources.rgbd import rgbd_sequence

    src = data_dir / "rgbd_5frames_slambook2"
    (tmp_path / "depth").mkdir()
    (tmp_path / "rgb").mkdir()
    lines = []
    for i in range(1, 6):
        t = 1305031102.0 + 0.2 * i
        (tmp_path / "depth" / f"{t:.6f}.pgm").symlink_to(src / "depth" / f"{i}.pgm")
        (tmp_path / "rgb" / f"{t:.6f}.png").symlink_to(src / "color" / f"{i}.png")
        lines.append(f"{t + 0.01:.6f} rgb/{t:.6f}.png {t:.6f} depth/{t:.6f}.pgm")
    (tmp_path / "associations.txt").write_text("\n".join(lines) + "\n")
    cfg = RGBDConfig(fx=518.0, fy=519.0, cx=325.5, cy=253.5, depth_scale=1000.0)
    seq = rgbd_sequence(tmp_path, cfg)
    assert seq.stamp_source == "associations" and len(seq) == 5
    np.testing.assert_allclose(seq.stamps, 1305031102.0 + 0.2 * np.arange(1, 6), atol=1e-6)  # the depth stamps
    cloud, why = next(seq.clouds())
    assert why is None and 20000 < len(cloud) < 80000 and cloud.points[:, 2].max() <= cfg.max_depth
    (tmp_path / "associations.txt").write_text(lines[1] + "\n" + lines[0] + "\n")
    with pytest.raises(InputError, match="not increasing"):
        rgbd_sequence(tmp_path, cfg)


def test_rgbd_without_intrinsics_is_refused(data_dir, tmp_path, capsys):
    rc = _run(["map", str(data_dir / "rgbd_5frames_slambook2"), "-o", str(tmp_path / "o"), "--no-progress"])
    assert rc != 0 and "intrinsics" in capsys.readouterr().err


def test_deskew_moves_each_point_by_its_share_of_the_sweep_motion(lidar_pair):
    """Stamps from a real scan's azimuths; each point moves by its fraction of the motion about the sweep's middle."""
    pts = lidar_pair[0].points[::10]
    delta = tf.make_transform(tf.euler_zyx_to_matrix(0, 0, np.deg2rad(4.0)), [1.0, 0.2, 0.0])
    s = normalized_stamps(pts, None, "azimuth")
    assert s.min() >= 0 and s.max() <= 1 and s.max() - s.min() > 0.99  # a full turn
    out = deskew(pts, s, delta)
    for frac in (0.0, 0.5, 1.0):
        i = int(np.argmin(np.abs(s - frac)))
        f = s[i] - 0.5
        expect = tf.euler_zyx_to_matrix(0, 0, np.deg2rad(4.0) * f) @ pts[i] + f * np.array([1.0, 0.2, 0.0])
        np.testing.assert_allclose(out[i], expect, atol=1e-9)
    assert np.abs(out - pts).max() > 0.4
    assert normalized_stamps(pts, np.zeros(len(pts)), "auto") is None  # one stamp per scan: nothing to do
    t = np.linspace(5.0, 5.1, len(pts))  # a 'time' field in seconds
    np.testing.assert_allclose(normalized_stamps(pts, t, "auto")[[0, -1]], [0.0, 1.0])


def test_azimuth_deskew_undoes_a_clockwise_sweep_of_a_moving_sensor(lidar_pair):
    """Real points seen from a sensor that moves 1 m forward during one clockwise sweep (as a Velodyne turns):
    each point is observed at the time its azimuth comes round; deskewing with the sweep's motion puts the
    points back where a sensor standing at the sweep's middle sees them."""
    pts = lidar_pair[0].points[::10]
    v = np.array([1.0, 0.0, 0.0])  # m per sweep
    s_true = 0.5 * (-np.arctan2(pts[:, 1], pts[:, 0]) / np.pi + 1.0)  # clockwise from behind the sensor
    seen = pts - (s_true - 0.5)[:, None] * v  # the sensor is (s - 0.5) v further on when it sees the point
    s = normalized_stamps(seen, None, "azimuth")
    out = deskew(seen, s, tf.make_transform(np.eye(3), v))
    before, after = np.linalg.norm(seen - pts, axis=1), np.linalg.norm(out - pts, axis=1)
    assert np.median(after) < 0.1 * np.median(before)


def test_odometry_config_is_checked():
    with pytest.raises(InputError, match="method"):
        Odometry3D(Odometry3DConfig(method="icp"))
    with pytest.raises(InputError, match="global_registration"):
        Odometry3D(Odometry3DConfig(global_registration="sometimes"))
    with pytest.raises(InputError, match="unknown config key"):
        from_dict(MapConfig, {"odometry3d": {"voxel": 1.0}})


def test_per_point_time_field_is_read_and_deskews(lidar_pair, tmp_path):
    """A PLY with an Ouster-style 't' field (the real scan's azimuth as sweep time) is deskewed per scan."""
    from plyfile import PlyData, PlyElement

    from mapfuse.io import read_cloud

    pts = lidar_pair[0].points[::5]
    t = 0.1 * normalized_stamps(pts, None, "azimuth")  # a 10 Hz sweep
    v = np.zeros(len(pts), dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("t", "f8")])
    v["x"], v["y"], v["z"], v["t"] = pts[:, 0], pts[:, 1], pts[:, 2], t
    PlyData([PlyElement.describe(v, "vertex")]).write(str(tmp_path / "scan.ply"))
    cloud = read_cloud(tmp_path / "scan.ply")
    np.testing.assert_allclose(cloud.timestamps, t)
    odo = Odometry3D(Odometry3DConfig(max_range=50.0))
    odo.add(cloud)
    odo.add(cloud)  # constant velocity from one pose is no motion: nothing to compensate
    assert odo.events["deskewed_scans"] == 0
    odo.add(cloud, prior_increment=tf.make_transform(np.eye(3), [0.02, 0.0, 0.0]))
    assert odo.events["deskewed_scans"] == 1
    assert _err(odo.poses[2], np.eye(4))[1] < 0.05


def test_ply_texture_coordinates_are_not_read_as_stamps(lidar_pair, tmp_path):
    """'s' / 't' texture coordinates of a mesh export are not a sweep time: no stamps, no deskewing."""
    from plyfile import PlyData, PlyElement

    from mapfuse.io import read_cloud

    pts = lidar_pair[0].points[::50]
    v = np.zeros(len(pts), dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("s", "f4"), ("t", "f4")])
    v["x"], v["y"], v["z"], v["s"], v["t"] = pts[:, 0], pts[:, 1], pts[:, 2], 0.3, np.linspace(0, 1, len(pts))
    PlyData([PlyElement.describe(v, "vertex")]).write(str(tmp_path / "mesh.ply"))
    assert read_cloud(tmp_path / "mesh.ply").timestamps is None


def test_degenerate_registration_is_replaced_by_the_prediction():
    """A flat plane leaves in-plane motion free (a corridor's problem). Synthetic: no real scan in the data is
    plane enough (the LiDAR pair's ground within 5 cm still pins the translation down)."""
    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(-15, 15, (20000, 2)), np.full(20000, -1.8)]
    odo = Odometry3D(Odometry3DConfig(max_range=20.0, global_registration="never"))
    odo.add(plane)
    odo.add(tf.apply(tf.make_transform(t=[0.3, 0.0, 0.0]), plane))
    assert odo.events["degenerate"] == 1
    np.testing.assert_allclose(odo.poses[1], np.eye(4))  # the constant-velocity prediction (no motion yet)
    assert np.sqrt(odo.covs[1][3, 3]) == pytest.approx(Odometry3DConfig().failed_sigma_m)


def test_local_map_covariances_kept_across_keyframes_equal_a_full_estimate(environment):
    """The odometry re-estimates only the map points a keyframe touched (new neighbours, forgotten ones);
    after several keyframes with forgetting every covariance must equal the full k-NN estimate."""
    from mapfuse.registration import compiled as ck

    scans = cut_scans(environment, loop_path(12, 8.0), 30.0, 8000, seed=2)
    # GICP: the methods other than FGICP register against a PreparedCloud of the map (FGICP: the test below)
    # a short range: far voxels are forgotten each keyframe
    odo = Odometry3D(Odometry3DConfig(max_range=12.0, method="gicp"))
    for s in scans:
        odo.add(s)
    target = odo._target
    assert len(odo.keyframes) >= 4 and odo._map_covs.recomputed < len(target)  # some were reused
    full = ck.covariances(2, target.points, odo.cfg.k_neighbors, target.tree)
    np.testing.assert_allclose(target.covariances, full, atol=1e-12)


def test_hashed_map_normals_kept_across_keyframes_equal_a_full_estimate(environment):
    """FGICP's voxel-hashed map with refreshed normals recomputes only those a keyframe can change (a new
    point nearer than the k-th neighbour, a forgotten one within it); after keyframes with forgetting they
    must equal a full estimate over the final map."""
    from mapfuse.mapping.point_hash import PointHash

    scans = cut_scans(environment, loop_path(12, 8.0), 30.0, 8000, seed=2)
    odo = Odometry3D(Odometry3DConfig(max_range=12.0, refresh_map_normals=True))
    for s in scans:
        odo.add(s)
    assert len(odo.keyframes) >= 4 and 0 < odo._map_normals.recomputed < len(odo.map)  # some were reused
    full, _ = PointHash(odo.map.points, odo.voxel).normals(np.arange(len(odo.map)), odo.cfg.k_neighbors)
    kept = odo._map_normals.normals
    # a normal's sign is free (FGICP reads n n^T; an isolated point has none: zeros)
    np.testing.assert_allclose(kept[:, :, None] * kept[:, None, :], full[:, :, None] * full[:, None, :], atol=1e-9)
    assert (np.linalg.norm(full, axis=1) > 0.5).mean() > 0.9


def test_point_hash_nearest_and_knn_match_a_kd_tree_within_one_cell(lidar_pair):
    """The voxel hash's searches on a real scan: the nearest neighbour within one cell and the k nearest
    (when the k-th lies within one cell) are exactly the k-d tree's."""
    from scipy.spatial import cKDTree

    from mapfuse.mapping.point_hash import PointHash

    pts = lidar_pair[0].points[::4]
    cell = 0.5
    h = PointHash(pts, cell, num_threads=2)
    tree = cKDTree(pts)
    rng = np.random.default_rng(0)
    # more queries and points than one thread takes (registration.pool.MIN_POINTS_PER_THREAD): both threads search
    q = pts[rng.choice(len(pts), 6000, replace=False)] + rng.normal(0, 0.2, (6000, 3))
    idx, d2 = h.nearest(q, cell)
    d, i = tree.query(q, distance_upper_bound=cell)
    found = np.isfinite(d)
    np.testing.assert_array_equal(idx >= 0, found)
    np.testing.assert_allclose(d2[found], d[found] ** 2, rtol=1e-12)
    _, kth = h.normals(np.arange(len(pts)), 10)
    dk, _ = tree.query(pts, 10)
    within = dk[:, -1] < cell
    assert within.mean() > 0.5
    np.testing.assert_allclose(kth[within], dk[within, -1] ** 2, rtol=1e-12)
