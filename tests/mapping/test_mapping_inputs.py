"""`mapfuse map` inputs and map outputs beyond plain clouds: colours through voxelisation into map.ply,
the level-of-detail viewer of a 3D map (--lod), and stereo pairs through the stereo front end."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mapfuse.core import transforms as tf

SLAMBOOK_K = ["518", "519", "325.5", "253.5"]


def _run(argv):
    from mapfuse.cli.main import main

    return main(argv)


@pytest.fixture(scope="module")
def rgbd_map(data_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("rgbd") / "out"
    rc = _run(["map", str(data_dir / "rgbd_5frames_slambook2"), "-o", str(out), "--intrinsics", *SLAMBOOK_K,
               "--depth-scale", "1000", "--lod", "--no-progress"])
    assert rc == 0
    return out


def test_rgbd_map_keeps_the_frames_colours(rgbd_map, data_dir):
    """Every map voxel carries the mean colour of the pixels in it: near a point of frame 1 (placed by the
    written trajectory) the map's colour is that pixel's colour (RGB order, not OpenCV's BGR)."""
    import cv2
    from scipy.spatial import cKDTree

    from mapfuse.io import read_cloud, read_trajectory
    from mapfuse.sensors.depth import depth_to_cloud

    m = read_cloud(rgbd_map / "map.ply")
    assert m.colors is not None and len(m) > 5000
    d = data_dir / "rgbd_5frames_slambook2"
    K = np.array([[518.0, 0, 325.5], [0, 519.0, 253.5], [0, 0, 1]])
    bgr = cv2.imread(str(d / "color/1.png"))
    frame = depth_to_cloud(cv2.imread(str(d / "depth/1.pgm"), cv2.IMREAD_UNCHANGED), K, 1000.0, bgr[:, :, ::-1],
                           min_depth=0.3, max_depth=4.0, stride=4)
    pose0 = read_trajectory(rgbd_map / "trajectory.tum").poses[0]
    voxel = json.loads((rgbd_map / "metrics.json").read_text())["voxel_size"]
    dist, idx = cKDTree(m.points).query(tf.apply(pose0, frame.points))
    near = dist < 0.5 * voxel
    assert near.mean() > 0.5
    diff = np.abs(m.colors[idx[near]] - frame.colors[near])
    # measured 0.016 (84 % of the points near): a voxel mixes neighbouring pixels of 5 frames
    assert np.median(diff) < 0.05
    swapped = np.abs(m.colors[idx[near]][:, ::-1] - frame.colors[near])
    assert np.median(swapped) > np.median(diff)


def test_lod_writes_the_octree_of_the_3d_map(rgbd_map):
    from mapfuse.io import read_cloud

    lod = rgbd_map / "viewer" / "lod"
    meta = json.loads((lod / "metadata.json").read_text())
    assert meta["points"] == len(read_cloud(rgbd_map / "map.ply"))
    assert any(a["name"] == "rgb" for a in meta["attributes"])
    assert (lod / "octree.bin").stat().st_size > 0 and (rgbd_map / "viewer" / "index.html").is_file()
    cfg = json.loads((rgbd_map / "viewer" / "config.json").read_text())
    assert len(cfg["trajectories"][0]["positions"]) == 5


EUROC = "euroc_V1_01_micro"


def _euroc_cam0_truth(data_dir):
    """The reference (V101_gt_evo.txt: body in the Vicon frame) as cam0 poses: T_W_B @ T_B_cam0."""
    from mapfuse.core.trajectory import Trajectory
    from mapfuse.io import read_trajectory
    from mapfuse.sensors.calibration import read_euroc_camera

    gt = read_trajectory(data_dir / EUROC / "V101_gt_evo.txt")
    _, T_BS = read_euroc_camera(data_dir / EUROC / "mav0/cam0/sensor.yaml")
    return Trajectory(gt.timestamps, gt.poses @ T_BS)


def _errors_to_truth(traj, truth):
    """Each pose relative to the first against the reference's (nearest stamp): metres, degrees."""
    j = np.array([int(np.argmin(np.abs(truth.timestamps - t))) for t in traj.timestamps])
    ref = truth.poses[j]
    out = []
    for T_est, T_ref in zip(traj.poses, ref):
        E = tf.invert(tf.invert(ref[0]) @ T_ref) @ (tf.invert(traj.poses[0]) @ T_est)
        out.append((np.linalg.norm(E[:3, 3]), np.degrees(np.linalg.norm(tf.so3_log(E[:3, :3])))))
    return np.array(out)


def test_euroc_folder_stereo_pairs_map_without_drift(data_dir, tmp_path):
    """The stationary MAV (the reference moves <= 2 mm / 0.18 deg over these frames): the stereo odometry
    stays with it, and the map is coloured by the (grey) left images."""
    from mapfuse.io import read_cloud, read_trajectory

    out = tmp_path / "out"
    assert _run(["map", str(data_dir / EUROC / "mav0"), "-o", str(out), "--max-scans", "12", "--no-loops",
                 "--no-progress"]) == 0
    traj = read_trajectory(out / "trajectory.tum")
    assert len(traj) == 12 and abs(traj.timestamps[0] - 1403715273.2621431) < 1e-6  # data.csv stamps, in s
    err = _errors_to_truth(traj, _euroc_cam0_truth(data_dir))
    assert err[:, 0].max() < 0.01 and err[:, 1].max() < 0.3  # measured: 5.5 mm, 0.14 deg (30 pairs)
    m = read_cloud(out / "map.ply")
    assert m.colors is not None and np.allclose(m.colors[:, 0], m.colors[:, 2], atol=1e-6)  # grey stays grey
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["kind"] == "stereo pairs" and cfg["stereo3d"]["max_depth_baselines"] == 40.0


def test_posed_stereo_globs_use_the_poses_as_odometry_prior(data_dir, tmp_path):
    """--left / --right globs with a TUM file of cam0 poses at the reference's 200 Hz (paired by time)."""
    from mapfuse.io import read_trajectory
    from mapfuse.io.trajectories import write_trajectory

    poses = tmp_path / "cam0.tum"
    write_trajectory(poses, _euroc_cam0_truth(data_dir), "tum")
    d = data_dir / EUROC / "mav0"
    out = tmp_path / "out"
    assert _run(["map", "--left", str(d / "cam0/data/*.png"), "--right", str(d / "cam1/data/*.png"), "--calib",
                 str(d / "cam0/sensor.yaml"), "--odometry-prior", str(poses), "--max-scans", "6", "--no-loops",
                 "-o", str(out), "--no-progress"]) == 0
    traj = read_trajectory(out / "trajectory.tum")
    assert abs(traj.timestamps[1] - 1403715273.3121431) < 1e-6  # nanosecond names, as seconds
    err = _errors_to_truth(traj, _euroc_cam0_truth(data_dir))
    assert err[:, 0].max() < 0.01 and err[:, 1].max() < 0.3
    assert json.loads((out / "config.json").read_text())["odometry_prior"] == str(poses)


def test_kitti_stereo_frame_is_the_front_ends_cloud(data_dir, tmp_path):
    """The KITTI 06 stereo frame (rectified, KITTI04-12.yaml) given twice: the map is the `mapfuse stereo`
    cloud of the pair in the left camera frame, and the second pose is the first."""
    import cv2
    from scipy.spatial import cKDTree

    from mapfuse.io import read_cloud, read_trajectory
    from mapfuse.mapping.sources.config import Stereo3DConfig
    from mapfuse.sensors import read_calibration, stereo_to_cloud

    d = data_dir / "kitti_odometry_06_frames_pyslam"
    for side, name in (("left", "kitti06-12.png"), ("right", "kitti06-12-R.png")):
        (tmp_path / side).mkdir()
        for i in range(2):
            (tmp_path / side / f"{i:06d}.png").symlink_to(d / name)
    out = tmp_path / "out"
    assert _run(["map", "--left", str(tmp_path / "left"), "--right", str(tmp_path / "right"), "--calib",
                 str(d / "KITTI04-12.yaml"), "--no-loops", "-o", str(out), "--no-progress"]) == 0
    traj = read_trajectory(out / "trajectory.tum")
    voxel = json.loads((out / "metrics.json").read_text())["voxel_size"]
    # the scan (source voxel) against its own map (half that voxel): measured 2.4 mm, 0.006 deg at voxel 0.24 m
    assert np.linalg.norm(traj.poses[1][:3, 3]) < 0.02 * voxel
    assert np.degrees(np.linalg.norm(tf.so3_log(traj.poses[1][:3, :3]))) < 0.05
    calib = read_calibration(d / "KITTI04-12.yaml")
    cloud, _ = stereo_to_cloud(cv2.imread(str(d / "kitti06-12.png"), cv2.IMREAD_UNCHANGED),
                               cv2.imread(str(d / "kitti06-12-R.png"), cv2.IMREAD_UNCHANGED), calib,
                               max_depth=Stereo3DConfig().max_depth_baselines * calib.baseline)
    m = read_cloud(out / "map.ply")
    dist, _ = cKDTree(cloud.points).query(m.points)
    assert len(m) > 1000 and np.percentile(dist, 99) < voxel  # every voxel mean lies on the front end's points
    assert m.points[:, 2].min() > 0  # in front of the left camera (z forward)


@pytest.mark.parametrize("argv, message", [
    (["--left", "L", "--right", "R", "SCANS"], "not both"),
    (["--left", "{kitti}/kitti06-12.png", "--right", "{kitti}/kitti06-1*.png", "--calib", "{kitti}/KITTI04-12.yaml"],
     "the same count"),
    (["--left", "{kitti}/kitti06-12.png", "--right", "{kitti}/kitti06-12-R.png"], "--calib"),
    (["{euroc}", "--intrinsics", "1", "1", "1", "1"], "--intrinsics"),
])
def test_bad_stereo_input_is_one_line(argv, message, data_dir, tmp_path, capsys):
    kitti, euroc = data_dir / "kitti_odometry_06_frames_pyslam", data_dir / EUROC / "mav0"
    argv = [a.format(kitti=kitti, euroc=euroc) for a in argv]
    rc = _run(["map", *argv, "-o", str(tmp_path / "o"), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and message in err[-1] and not (tmp_path / "o").exists()


def test_coloured_ply_scans_keep_their_colours(data_dir, tmp_path):
    """Scans cut from the real coloured airborne LAS tile (sample_c.las: one building, RGB), written as
    coloured PLY in their sensor frames: map.ply carries the tile's colours where its points are."""
    from scipy.spatial import cKDTree

    from mapfuse.core.cloud import PointCloud
    from mapfuse.io import read_cloud, read_trajectory, write_cloud

    tile = read_cloud(data_dir / "lidar_urban_las_pdal/sample_c.las")
    centre = tile.points.mean(axis=0) + [0.0, 0.0, 10.0]
    folder = tmp_path / "scans"
    folder.mkdir()
    offsets = np.array([[0.0, 0, 0], [1.0, 0.5, 0], [2.0, 1.0, 0]])  # steps the local registration pulls in
    for i, off in enumerate(offsets):
        local = tile.points - (centre + off)  # the sensor frame: axes as the tile's, origin moved
        keep = np.linalg.norm(local, axis=1) < 45.0
        write_cloud(folder / f"{i}.ply", PointCloud(local[keep], colors=tile.colors[keep]))
    out = tmp_path / "out"
    assert _run(["map", str(folder), "-o", str(out), "--no-loops", "--no-progress"]) == 0
    traj = read_trajectory(out / "trajectory.tum")
    assert np.abs(traj.poses[:, :3, 3] - (offsets - offsets[0])).max() < 0.05
    m = read_cloud(out / "map.ply")
    assert m.colors is not None and m.colors.std(axis=0).min() > 0.01
    world = m.points + centre + offsets[0]  # the map frame is the first scan's
    dist, idx = cKDTree(tile.points).query(world)
    assert np.median(dist) < 0.5
    diff = np.median(np.abs(m.colors - tile.colors[idx]))
    # the tile's colours vary little (std 0.03-0.04): the colour of another point of it is a real contrast
    shuffled = np.median(np.abs(m.colors - tile.colors[np.random.default_rng(0).permutation(idx)]))
    assert diff < 0.01 and diff < 0.3 * shuffled  # measured 0.0012 against 0.022


def test_prior_at_other_stamps_is_refused_with_one_line(data_dir, tmp_path, capsys):
    """A pose file whose stamps lie nowhere near the images' (here 0..10 s against EuRoC's 1.4e9 s)."""
    from mapfuse.core.trajectory import Trajectory
    from mapfuse.io.trajectories import write_trajectory

    poses = tmp_path / "prior.tum"
    write_trajectory(poses, Trajectory(np.arange(11.0), np.repeat(np.eye(4)[None], 11, axis=0)), "tum")
    rc = _run(["map", str(data_dir / EUROC / "mav0"), "--odometry-prior", str(poses), "-o", str(tmp_path / "o"),
               "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert rc == 2 and "no prior pose within 0.02 s of scan 0" in err


def test_stamp_gap_limit_is_a_config_key(lidar_pair, tmp_path):
    """The real scan twice with a 30x gap in times.txt: refused by default (20x), accepted at 50x."""
    from mapfuse.core.cloud import PointCloud
    from mapfuse.core.errors import InputError
    from mapfuse.io import write_cloud
    from mapfuse.mapping.sources.config import Scans3DConfig
    from mapfuse.mapping.sources.scans import scan_sequence

    pts = lidar_pair[0].points[::50]
    for i in range(5):
        write_cloud(tmp_path / f"{i}.npy", PointCloud(pts))
    (tmp_path / "times.txt").write_text("0.0\n0.1\n0.2\n3.2\n3.3\n")
    with pytest.raises(InputError, match="limit 20x"):
        scan_sequence(str(tmp_path))
    assert len(scan_sequence(str(tmp_path), cfg=Scans3DConfig(max_stamp_gap_factor=50.0))) == 5
