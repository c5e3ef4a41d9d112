"""Geo-referencing a moving robot's map and trajectory: the demo, a case built from real scans, the CLI."""

import json

import numpy as np
import pytest

from mapfuse.cli.main import main
from mapfuse.core import transforms as tf
from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import AssociationError, InputError, RegistrationError
from mapfuse.core.trajectory import Trajectory
from mapfuse.geometry.neighbors import estimate_normals
from mapfuse.io import read_cloud, read_trajectory, write_cloud, write_trajectory
from mapfuse.jobs.georef import georeference
from mapfuse.synthetic.demo import make_scenario
from mapfuse.synthetic.simulate import drifting, look_rotation, monocular_map, random_similarity, scan_along


@pytest.fixture(scope="module")
def demo():
    return make_scenario(7)


def test_demo_improves_at_least_fourfold(demo):
    r = georeference(demo.reference_map, demo.moving_map, demo.moving_trajectory, demo.ground_truth,
                     init=demo.init_guess)
    t = r.metrics["trajectory"]
    assert t["improvement"] >= 4.0
    # the correction reaches the drift floor: what remains is the drone's own drift
    assert t["corrected"]["rmse_m"] < 1.3 * demo.drift_floor_rmse_m
    assert t["corrected"]["matched_poses"] == len(demo.moving_trajectory)
    assert 0 < t["corrected"]["horizontal_phase_poses"] < t["corrected"]["matched_poses"]
    err = tf.transform_errors(r.T_reference_moving, demo.T_geo_slam)
    assert err["rotation_error_deg"] < 0.5 and err["scale_error"] < 0.01


@pytest.fixture(scope="module")
def real_case(data_dir):
    """Environment: the two real LiDAR sweeps fused with their reference T. A ground robot sees it side-on
    along a path, a drone from 12 m above; the drone's map gets a random similarity and its trajectory drifts."""
    rng = np.random.default_rng(21)
    d = data_dir / "lidar_pair_koide_gicp/small_gicp"
    T = np.loadtxt(d / "T_target_source.txt")
    pts = np.vstack([read_cloud(d / "target.ply").points, tf.apply(T, read_cloud(d / "source.ply").points)])
    env = PointCloud(pts, normals=estimate_normals(pts, k=15, viewpoint=np.zeros(3)))
    xs = np.linspace(-12, 12, 13)
    ground_poses = np.tile(np.eye(4), (2 * len(xs), 1, 1))
    for i, x in enumerate(np.concatenate([xs, xs])):
        ground_poses[i, :3, :3] = look_rotation(np.array([0.2, 1.0 if i < len(xs) else -1.0, 0.0]))
        ground_poses[i, :3, 3] = [x, 0.0, 0.0]
    reference = scan_along(env, ground_poses, 30.0, (110.0, 60.0), 0.25, 0.02, rng)
    n = 150
    path = np.column_stack([np.linspace(-15, 15, n), 4.0 * np.sin(np.linspace(0, np.pi, n)), np.full(n, 12.0)])
    drone_poses = np.tile(np.eye(4), (n, 1, 1))
    for i, p in enumerate(path):
        drone_poses[i, :3, :3] = look_rotation(np.array([0.3, 0.2, -1.0]))
        drone_poses[i, :3, 3] = p
    gt = Trajectory(np.arange(n) * 0.2, drone_poses)
    seen = scan_along(env, drone_poses[::5], 40.0, (100.0, 80.0), 0.3, 0.0, rng)
    T_slam_world = tf.invert(random_similarity(rng, np.pi, 30.0, (0.1, 10.0)))
    moving = monocular_map(seen, T_slam_world, 5000, 0.05, 0.03, rng)
    est = drifting(gt, 0.01, rng)
    floor = float(np.sqrt(np.mean(np.sum((est.positions - gt.positions) ** 2, axis=1))))
    return reference, moving, est.transformed(T_slam_world), gt, tf.invert(T_slam_world), floor


def test_georef_on_real_scans(real_case):
    reference, moving, traj, gt, T_true, floor = real_case
    r = georeference(reference, moving, traj, gt)
    t = r.metrics["trajectory"]
    # no guess: "uncorrected" is the SLAM trajectory started on the ground truth's first pose, not its raw frame
    assert "first matched pose" in t["uncorrected_basis"] and r.uncorrected_basis == "first pose"
    assert np.allclose(r.trajectory_uncorrected.poses[0], gt.poses[0], atol=1e-6)
    assert t["corrected"]["rmse_m"] < 1.5 * floor + 0.05, (t["corrected"], floor)
    assert t["corrected"]["matched_poses"] == len(traj)
    assert t["improvement"] >= 4.0
    assert abs(r.scale / tf.sim3_decompose(T_true)[0] - 1) < 0.01


def test_units_per_metre_reports_metres(demo):
    feet = 3.28084
    F = tf.make_transform(scale=feet)
    r = georeference(demo.reference_map.transformed(F), demo.moving_map, demo.moving_trajectory,
                     demo.ground_truth.transformed(F), init=F @ demo.init_guess,
                     config=__import__("mapfuse.jobs.georef", fromlist=["GeorefConfig"]).GeorefConfig(units_per_metre=feet))
    assert r.metrics["trajectory"]["corrected"]["rmse_m"] < 1.3 * demo.drift_floor_rmse_m


def test_bad_inputs(demo, data_dir):
    flat = demo.reference_map.points.copy()
    flat[:, 2] = flat[:, 2].mean()
    with pytest.raises(InputError, match="single plane"):
        georeference(demo.reference_map, PointCloud(flat), demo.moving_trajectory)
    late = Trajectory(demo.ground_truth.timestamps + 1000.0, demo.ground_truth.poses)
    with pytest.raises(AssociationError, match="no time overlap"):
        georeference(demo.reference_map, demo.moving_map, demo.moving_trajectory, late)
    far = demo.moving_trajectory.transformed(tf.translation_matrix([1e4, 0, 0]))
    with pytest.raises(InputError, match="not in the same frame"):
        georeference(demo.reference_map, demo.moving_map, far)
    bunny = read_cloud(data_dir / "stanford_bunny_scans/data/bun000.ply")
    with pytest.raises(RegistrationError, match="unreliable"):
        centre = bunny.points.mean(axis=0)
        fake = Trajectory(np.arange(3.0), np.tile(tf.translation_matrix(centre), (3, 1, 1)))
        georeference(demo.reference_map, bunny, fake)


def test_cli_georef_end_to_end(tmp_path, demo, capsys):
    inp = tmp_path / "in"
    write_cloud(inp / "ref.ply", demo.reference_map)
    write_cloud(inp / "drone.ply", demo.moving_map)
    write_trajectory(inp / "drone.tum", demo.moving_trajectory)
    write_trajectory(inp / "gt.tum", demo.ground_truth)
    np.savetxt(inp / "init.txt", demo.init_guess)
    out = tmp_path / "out"
    rc = main(["georef", "--reference", str(inp / "ref.ply"), "--moving", str(inp / "drone.ply"),
               "--trajectory", str(inp / "drone.tum"), "--ground-truth", str(inp / "gt.tum"),
               "--init", str(inp / "init.txt"), "-o", str(out)])
    assert rc == 0
    names = {p.name for p in out.iterdir()}
    for f in ("trajectory_georeferenced.tum", "trajectory_georeferenced.kitti", "moving_georeferenced.ply",
              "fused_map.ply", "metrics.json", "report.html", "config.json", "top_view_before.png",
              "top_view_after.png", "trajectories.png"):
        assert f in names
    m = json.loads((out / "metrics.json").read_text())
    for k in ("T_reference_moving", "scale", "registration", "time_per_stage_s", "trajectory"):
        assert k in m
    for k in ("mae_m", "rmse_m", "mae_horizontal_m", "rmse_horizontal_m"):
        assert m["trajectory"]["corrected"][k] < m["trajectory"]["uncorrected"][k]
    assert m["trajectory"]["improvement"] >= 4
    geo = read_trajectory(out / "trajectory_georeferenced.tum")
    assert np.allclose(geo.positions, demo.moving_trajectory.transformed(np.array(m["T_reference_moving"])).positions)
    fused = read_cloud(out / "fused_map.ply")
    assert set(np.unique(fused.labels)) == {0, 1}
    assert len(fused) == len(demo.reference_map) + len(demo.moving_map)
    assert "Uncorrected" in capsys.readouterr().out


def test_cli_georef_unreliable_writes_nothing(tmp_path, demo, data_dir, capsys):
    inp = tmp_path / "in"
    write_cloud(inp / "ref.ply", demo.reference_map)
    bunny = read_cloud(data_dir / "stanford_bunny_scans/data/bun000.ply")
    centre = bunny.points.mean(axis=0)
    write_trajectory(inp / "t.tum", Trajectory(np.arange(3.0), np.tile(tf.translation_matrix(centre), (3, 1, 1))))
    out = tmp_path / "out"
    rc = main(["georef", "--reference", str(inp / "ref.ply"), "--moving",
               str(data_dir / "stanford_bunny_scans/data/bun000.ply"), "--trajectory", str(inp / "t.tum"),
               "-o", str(out)])
    assert rc == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("mapfuse georef: error: registration unreliable")
    assert not out.exists() or not any(out.iterdir())


def test_cli_georef_config_file(tmp_path, demo, capsys):
    """`mapfuse defaults georef` writes a file `--config` reads back; a bad key is named, nothing runs."""
    inp = tmp_path / "in"
    write_cloud(inp / "ref.ply", demo.reference_map)
    write_cloud(inp / "drone.ply", demo.moving_map)
    write_trajectory(inp / "drone.tum", demo.moving_trajectory)
    assert main(["defaults", "georef"]) == 0
    defaults = capsys.readouterr().out
    (tmp_path / "g.yaml").write_text(defaults.replace("fine_method: gicp", "fine_method: plane2plane"))
    args = ["georef", "--reference", str(inp / "ref.ply"), "--moving", str(inp / "drone.ply"),
            "--trajectory", str(inp / "drone.tum")]
    assert main(args + ["--config", str(tmp_path / "g.yaml"), "-o", str(tmp_path / "out")]) == 0
    used = json.loads((tmp_path / "out/config.json").read_text())["georef"]
    assert used["fine_method"] == "plane2plane"
    (tmp_path / "bad.yaml").write_text("fine_config: {voxel: 0.5}\n")
    assert main(args + ["--config", str(tmp_path / "bad.yaml"), "-o", str(tmp_path / "out2")]) == 2
    assert "unknown key 'voxel'" in capsys.readouterr().err
    assert not (tmp_path / "out2").exists()


def test_near_flat_airborne_tile_is_never_confidently_wrong(data_dir):
    """A drone map cut from a real airborne LiDAR tile (state-plane coordinates ~1.6e6, 62 units of relief):
    scale is poorly pinned down by near-flat terrain. georef must either get it right or refuse."""
    rng = np.random.default_rng(3)
    ref = read_cloud(data_dir / "lidar_urban_las_pdal/4_6_crop.las")
    c = ref.points.mean(axis=0)
    n = 120
    path = np.column_stack([np.linspace(-50, 50, n) + c[0], 20 * np.sin(np.linspace(0, 3, n)) + c[1],
                            np.full(n, c[2] + 60)])
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = look_rotation(np.array([0, 0, -1.0]), np.array([0, 1.0, 0]))
    poses[:, :3, 3] = path
    gt = Trajectory(np.arange(n) * 0.5, poses)
    near = ref.select(np.linalg.norm(ref.points[:, :2] - c[:2], axis=1) < 70)
    T_slam_world = tf.invert(random_similarity(rng, np.pi, 0, (0.2, 5)) @ tf.translation_matrix(-(c + [0, 0, 60])))
    moving = monocular_map(near, T_slam_world, 4000, 0.1, 0.03, rng)
    est = drifting(gt, 0.02, rng)
    try:
        r = georeference(ref, moving, est.transformed(T_slam_world), gt)
    except RegistrationError as exc:
        assert "unreliable" in str(exc) or "failed" in str(exc)
        return
    err = tf.transform_errors(r.T_reference_moving, tf.invert(T_slam_world))
    assert err["scale_error"] < 0.01 and err["rotation_error_deg"] < 1.0


@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5])
def test_demo_other_seeds(seed):
    """Synthetic by design (the embedded scenario): every seed must reach the drift floor."""
    sc = make_scenario(seed)
    r = georeference(sc.reference_map, sc.moving_map, sc.moving_trajectory, sc.ground_truth, init=sc.init_guess)
    assert r.metrics["trajectory"]["improvement"] >= 4.0
    assert r.metrics["trajectory"]["corrected"]["rmse_m"] < 1.3 * sc.drift_floor_rmse_m


def test_rigid_drone_map_without_fix_is_never_confidently_wrong(data_dir, tmp_path):
    """Real urban tile (4_6_crop.las, US survey feet), a metric drone map cut from it (tests/fleet_cases.py,
    seed 5), no initial guess: the answer must be right or refused, never trusted and wrong. The global
    stage lays this map upside down and 37 ft off (fitness 0.965 at its 10-ft threshold); the drone's
    positions then lie under the tile's surface, which refuses it."""
    from fleet_cases import drone_job, read_urban

    from mapfuse.jobs.georef import GeorefConfig

    ref = read_urban(data_dir)
    drone_job(ref, 5, tmp_path / "job", with_init=False)
    job = tmp_path / "job"
    try:
        res = georeference(ref, read_cloud(job / "map.ply"), read_trajectory(job / "traj.tum"),
                           read_trajectory(job / "gt.tum"), None, GeorefConfig(with_scale=False))
    except RegistrationError:
        return  # refused: acceptable
    assert res.metrics["trajectory"]["corrected"]["rmse_m"] < 2.0  # feet; with a rough fix it is 0.11
