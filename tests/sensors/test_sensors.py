"""Sensor front-ends on real data: SGBM on Middlebury Aloe, chessboard calibration, EuRoC and KITTI stereo,
RGB-D back-projection, colourisation, rigs."""

import glob

import cv2
import numpy as np
import pytest

from mapfuse.core import transforms as tf
from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import FileFormatError, InputError
from mapfuse.io import read_trajectory
from mapfuse.registration import register
from mapfuse.sensors import (
    SGBMConfig,
    calibrate_stereo_chessboard,
    colorize,
    depth_to_cloud,
    merge_rig_clouds,
    propagate_trajectory,
    read_calibration,
    rectify_pair,
    sgbm_disparity,
    sharpness,
    stereo_to_cloud,
    write_calibration,
)
from mapfuse.sensors.calibration import read_euroc_camera


def _aloe_scores(disp, gt):
    valid = gt > 0
    ok = np.isfinite(disp) & valid
    err = np.abs(disp - gt)
    bad = np.where(ok, err > 2.0, True)[valid].mean()  # no estimate counts as a bad pixel
    return float(bad), float(err[ok].mean())


def test_sgbm_on_aloe_beats_opencv_defaults(data_dir):
    d = data_dir / "opencv_samples_stereo_calib/middlebury_aloe"
    L, R = cv2.imread(str(d / "aloeL.jpg")), cv2.imread(str(d / "aloeR.jpg"))
    gt = cv2.imread(str(d / "aloeGT.png"), cv2.IMREAD_UNCHANGED).astype(float)
    ours_bad, ours_epe = _aloe_scores(sgbm_disparity(L, R, SGBMConfig(num_disparities=224)), gt)
    # OpenCV's defaults with only the disparity range opened to cover Aloe's 0..211 px
    raw = cv2.StereoSGBM_create(minDisparity=0, numDisparities=224).compute(
        cv2.cvtColor(L, cv2.COLOR_BGR2GRAY), cv2.cvtColor(R, cv2.COLOR_BGR2GRAY)).astype(np.float32) / 16.0
    raw[raw < 0] = np.nan
    cv_bad, cv_epe = _aloe_scores(raw, gt)
    # measured: ours 0.300 bad (> 2 px or missing) / 1.12 px EPE; OpenCV defaults 0.409 / 7.69 px
    assert ours_bad < 0.32 and ours_epe < 1.3
    assert ours_bad < cv_bad - 0.05 and ours_epe < cv_epe / 3


def test_chessboard_stereo_calibration(tmp_path, data_dir):
    d = data_dir / "opencv_samples_stereo_calib/chessboard_stereo_calib"
    lefts = sorted(glob.glob(str(d / "left*.jpg")))
    rights = [p.replace("left", "right") for p in lefts]
    c = calibrate_stereo_chessboard(lefts, rights, (9, 6), square=0.025)
    assert c.rms_px < 0.5
    # measured per pair: 0.17 .. 1.22 px (one pair is visibly worse than the rest)
    assert len(c.per_pair_rms_px) == 13 and max(c.per_pair_rms_px) < 1.5 and np.median(c.per_pair_rms_px) < 0.5
    assert c.baseline == pytest.approx(0.0836, abs=0.003)  # 3.34 squares of 25 mm (data README)
    write_calibration(tmp_path / "stereo.yaml", c)
    back = read_calibration(tmp_path / "stereo.yaml")
    assert np.allclose(back.T_right_left, c.T_right_left) and np.allclose(back.left.K, c.left.K)


def test_euroc_stereo_cloud(data_dir):
    d = data_dir / "euroc_V1_01_micro/mav0"
    calib = read_calibration(d / "cam0/sensor.yaml")
    assert calib.baseline == pytest.approx(0.11008, abs=1e-4)
    f = sorted(glob.glob(str(d / "cam0/data/*.png")))[0]
    L, R = cv2.imread(f, cv2.IMREAD_GRAYSCALE), cv2.imread(f.replace("cam0", "cam1"), cv2.IMREAD_GRAYSCALE)
    l_r, r_r, Q, P1 = rectify_pair(L, R, calib)
    assert 1.0 / abs(Q[3, 2]) == pytest.approx(0.11008, abs=1e-4)  # the rectified baseline
    cloud, disp = stereo_to_cloud(L, R, calib, min_depth=0.5, max_depth=10.0)
    assert len(cloud) > 100000
    z = cloud.points[:, 2]
    assert z.min() >= 0.5 and z.max() <= 10.0
    assert 1.0 < np.median(z) < 5.0  # the Vicon room seen from the MAV
    half, _ = stereo_to_cloud(L, R, calib, min_depth=0.5, max_depth=10.0, scale=0.5)
    assert len(half) < len(cloud) / 2 and abs(np.median(half.points[:, 2]) - np.median(z)) < 0.3
    lo, hi = -0.2, 0.2
    stripe, _ = stereo_to_cloud(L, R, calib, min_depth=0.5, max_depth=10.0, stripe=(lo, hi))
    assert stripe.points[:, 1].min() >= lo and stripe.points[:, 1].max() <= hi


def test_kitti_stereo_cloud_agrees_with_the_known_step(data_dir):
    d = data_dir / "kitti_odometry_06_frames_pyslam"
    calib = read_calibration(d / "KITTI04-12.yaml")
    assert calib.rectified and calib.baseline == pytest.approx(0.53715, abs=1e-4)
    L = cv2.imread(str(d / "kitti06-12.png"), cv2.IMREAD_GRAYSCALE)
    R = cv2.imread(str(d / "kitti06-12-R.png"), cv2.IMREAD_GRAYSCALE)
    nxt = cv2.imread(str(d / "kitti06-13.png"), cv2.IMREAD_GRAYSCALE).astype(float)
    cloud, _ = stereo_to_cloud(L, R, calib, min_depth=3.0, max_depth=30.0)
    gt = read_trajectory(d / "06.txt", "kitti")
    T_13_12 = tf.invert(gt.poses[13]) @ gt.poses[12]

    def photometric(T):
        p = tf.apply(T, cloud.points)
        uv = p @ calib.left.K.T
        u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
        ok = (p[:, 2] > 0) & (u >= 0) & (u < nxt.shape[1] - 0.5) & (v >= 0) & (v < nxt.shape[0] - 0.5)
        seen = nxt[np.round(v[ok]).astype(int), np.round(u[ok]).astype(int)]
        return float(np.median(np.abs(seen - cloud.colors[ok, 0] * 255.0)))

    # measured: 4 grey levels with the true step, 7 with it 20 cm off, 10 with no motion
    assert photometric(T_13_12) < 0.7 * photometric(tf.translation_matrix([0, 0, 0.2]) @ T_13_12)
    assert photometric(T_13_12) < 0.5 * photometric(np.eye(4))


@pytest.fixture(scope="module")
def rgbd(data_dir):
    d = data_dir / "rgbd_5frames_slambook2"
    K = np.array([[518.0, 0, 325.5], [0, 519.0, 253.5], [0, 0, 1]])
    poses = np.loadtxt(d / "pose.txt")
    T_wc = [tf.make_transform(tf.quat_to_matrix(p[3:7], "xyzw"), p[:3]) for p in poses]
    frames = []
    for i in range(1, 6):
        depth = cv2.imread(str(d / f"depth/{i}.pgm"), cv2.IMREAD_UNCHANGED)
        color = cv2.cvtColor(cv2.imread(str(d / f"color/{i}.png")), cv2.COLOR_BGR2RGB)
        frames.append((depth, color))
    return K, T_wc, frames


def test_rgbd_clouds_register_near_reference_poses(rgbd):
    K, T_wc, frames = rgbd
    clouds = [depth_to_cloud(dp, K, 1000.0, c, max_depth=7.0) for dp, c in frames]
    assert all(len(c) > 150000 for c in clouds) and clouds[0].colors is not None
    for a in range(1, 5):
        b = a - 1
        T_ref = tf.invert(T_wc[b]) @ T_wc[a]
        start = tf.make_transform(tf.so3_exp(np.radians(3.0) * np.array([0, 1.0, 0])), [0.05, 0, 0]) @ T_ref
        r = register(clouds[a], clouds[b], "gicp", init=start, voxel_size=0.03, max_correspondence_distance=0.15,
                     pyramid_levels=2)
        e = tf.transform_errors(r.T_target_source, T_ref)
        # the reference poses are the author's estimate, not mm-accurate (data README: median depth
        # residuals 5-13 cm with them); measured here: <= 1.6 deg / 8.8 cm
        assert e["rotation_error_deg"] < 2.0 and e["translation_error"] < 0.12, (a, e)


def test_colorize_from_another_frame(rgbd):
    """Frame 2's geometry coloured from frame 1's image agrees with frame 2's own colours."""
    K, T_wc, frames = rgbd
    depth2, color2 = frames[1]
    cloud2 = depth_to_cloud(depth2, K, 1000.0, color2, max_depth=7.0, stride=2)
    T_c1_c2 = tf.invert(T_wc[0]) @ T_wc[1]
    coloured, src = colorize(cloud2, [frames[0][1]], [K], [T_c1_c2])
    seen = src == 0
    assert seen.mean() > 0.5
    good = np.median(np.abs(coloured.colors[seen] - cloud2.colors[seen])) * 255
    wrong, _ = colorize(cloud2, [frames[0][1]], [K], [tf.translation_matrix([0.3, 0, 0]) @ T_c1_c2])
    bad = np.median(np.abs(wrong.colors[seen] - cloud2.colors[seen])) * 255
    assert good < 0.7 * bad, (good, bad)


def test_rig_merge_and_trajectory_propagation(data_dir):
    d = data_dir / "euroc_V1_01_micro"
    _, T_B0 = read_euroc_camera(d / "mav0/cam0/sensor.yaml")
    _, T_B1 = read_euroc_camera(d / "mav0/cam1/sensor.yaml")
    body = read_trajectory(d / "V101_gt_evo.txt")
    cam0 = propagate_trajectory(body, T_B0)
    cam1 = propagate_trajectory(cam0, tf.invert(T_B0) @ T_B1)
    assert np.allclose(cam1.poses, body.poses @ T_B1)
    assert np.allclose(np.linalg.norm(cam1.positions - cam0.positions, axis=1), 0.11008, atol=1e-4)
    from mapfuse.core.cloud import PointCloud

    pts = np.random.default_rng(0).normal(size=(10, 3))  # a point set seen by both cameras (synthetic)
    merged = merge_rig_clouds([PointCloud(tf.apply(tf.invert(T_B0), pts)), PointCloud(tf.apply(tf.invert(T_B1), pts))],
                              [T_B0, T_B1])
    assert np.allclose(merged.points[:10], merged.points[10:]) and set(merged.labels) == {0, 1}


def test_sensor_bad_inputs(tmp_path, data_dir):
    d = data_dir / "euroc_V1_01_micro/mav0"
    calib = read_calibration(d / "cam0/sensor.yaml")
    f = sorted(glob.glob(str(d / "cam0/data/*.png")))[0]
    L = cv2.imread(f, cv2.IMREAD_GRAYSCALE)
    with pytest.raises(InputError, match="size mismatch"):
        rectify_pair(L, L[:, :-10], calib)
    with pytest.raises(InputError, match="calibration is for"):
        rectify_pair(L[:400], L[:400], calib)
    bad = calib.__class__(calib.left, calib.right, np.eye(4))  # no baseline: not rectifiable
    with pytest.raises(InputError, match="rectifiable"):
        rectify_pair(L, L, bad)
    with pytest.raises(InputError, match="no valid"):
        depth_to_cloud(np.zeros((10, 10), np.uint16), np.eye(3))
    with pytest.raises(FileFormatError, match="no such"):
        read_calibration(tmp_path / "none.yaml")
    (tmp_path / "x.yaml").write_text("foo: 1\n")
    with pytest.raises(FileFormatError, match="not a EuRoC"):
        read_calibration(tmp_path / "x.yaml")


def test_cli_calibrate_then_stereo(tmp_path, data_dir, capsys):
    from mapfuse.cli.main import main
    from mapfuse.io import read_cloud

    d = data_dir / "opencv_samples_stereo_calib/chessboard_stereo_calib"
    rc = main(["calibrate", "--left", str(d / "left*.jpg"), "--right", str(d / "right*.jpg"), "--square", "0.025",
               "-o", str(tmp_path / "calib.yaml")])
    assert rc == 0 and "stereo RMS 0.4" in capsys.readouterr().out
    rc = main(["stereo", str(d / "left01.jpg"), str(d / "right01.jpg"), "--calib", str(tmp_path / "calib.yaml"),
               "--min-depth", "0.2", "--max-depth", "2.0", "-o", str(tmp_path / "board.ply"),
               "--disparity-out", str(tmp_path / "disp.png")])
    assert rc == 0
    cloud = read_cloud(tmp_path / "board.ply")
    assert len(cloud) > 1000 and cloud.points[:, 2].max() <= 2.0
    assert (tmp_path / "disp.png").stat().st_size > 0
    e = data_dir / "euroc_V1_01_micro/mav0"
    rc = main(["stereo", str(e / "cam0/data/*.png"), str(e / "cam1/data/*.png"), "--calib",
               str(e / "cam0/sensor.yaml"), "-o", str(tmp_path / "x.ply")])
    assert rc == 2 and "--poses" in capsys.readouterr().err and not (tmp_path / "x.ply").exists()


def test_reads_opencv_filestorage_calibration(tmp_path, data_dir):
    """The layout OpenCV's stereo_calib sample writes (M1 D1 M2 D2 R T as !!opencv-matrix)."""
    d = data_dir / "opencv_samples_stereo_calib/chessboard_stereo_calib"
    lefts = sorted(glob.glob(str(d / "left*.jpg")))
    c = calibrate_stereo_chessboard(lefts, [p.replace("left", "right") for p in lefts], (9, 6), 0.025)
    fs = cv2.FileStorage(str(tmp_path / "cv.yml"), cv2.FILE_STORAGE_WRITE)
    for name, value in (("M1", c.left.K), ("D1", c.left.dist), ("M2", c.right.K), ("D2", c.right.dist),
                        ("R", c.T_right_left[:3, :3]), ("T", c.T_right_left[:3, 3].reshape(3, 1))):
        fs.write(name, np.asarray(value, float))
    fs.release()
    back = read_calibration(tmp_path / "cv.yml")
    assert np.allclose(back.left.K, c.left.K) and back.baseline == pytest.approx(c.baseline)


def test_cli_stereo_sequence_into_one_map(tmp_path, data_dir):
    """Three EuRoC pairs with their Vicon cam0 poses fuse into one map whose frames agree."""
    import shutil

    from mapfuse.cli.main import main
    from mapfuse.core.trajectory import Trajectory
    from mapfuse.eval import interpolate_poses
    from mapfuse.geometry.neighbors import NeighborIndex
    from mapfuse.io import read_cloud, write_trajectory

    d = data_dir / "euroc_V1_01_micro"
    _, T_B0 = read_euroc_camera(d / "mav0/cam0/sensor.yaml")
    files = sorted(glob.glob(str(d / "mav0/cam0/data/*.png")))[::10][:3]
    for side in ("cam0", "cam1"):
        (tmp_path / side).mkdir()
        for f in files:
            shutil.copy(f.replace("cam0", side), tmp_path / side)
    stamps = np.array([int(p.split("/")[-1][:-4]) for p in files]) * 1e-9
    body = read_trajectory(d / "V101_gt_evo.txt")
    poses, inside = interpolate_poses(body, stamps)
    assert inside.all()
    write_trajectory(tmp_path / "cam0.tum", Trajectory(stamps, poses @ T_B0))
    rc = main(["stereo", str(tmp_path / "cam0/*.png"), str(tmp_path / "cam1/*.png"), "--calib",
               str(d / "mav0/cam0/sensor.yaml"), "--calib-right", str(d / "mav0/cam1/sensor.yaml"),
               "--poses", str(tmp_path / "cam0.tum"), "--min-depth", "0.5", "--max-depth", "5",
               "-o", str(tmp_path / "map.ply")])
    assert rc == 0
    fused = read_cloud(tmp_path / "map.ply")
    single, _ = stereo_to_cloud(cv2.imread(files[0], 0), cv2.imread(files[0].replace("cam0", "cam1"), 0),
                                read_calibration(d / "mav0/cam0/sensor.yaml"), min_depth=0.5, max_depth=5)
    first = single.transformed(poses[0] @ T_B0)
    rest = fused.points[len(first):]
    _, d2 = NeighborIndex(first.points).nearest(rest)
    assert np.median(np.sqrt(d2)) < 0.02  # the later frames land on the first one's surfaces


def test_colorize_picks_the_camera_that_sees_a_point_best(rgbd):
    """Frame 3's geometry seen by the four other real frames: every choice colours it close to its own image;
    'frontal' gives each point the camera whose ray is nearest its axis; a blurred copy of a frame is left out;
    a mask keeps its pixels from colouring anything."""
    from mapfuse.sensors.colorize import ColorCamera, colorize_cameras

    K, T_wc, frames = rgbd
    depth3, color3 = frames[2]
    cloud = depth_to_cloud(depth3, K, 1000.0, color3, max_depth=7.0, stride=4)
    cams = [ColorCamera(frames[i][1], K, tf.invert(T_wc[i]) @ T_wc[2]) for i in (0, 1, 3, 4)]
    errors = {}
    for choose in ("first", "closest", "frontal"):
        out, src, rep = colorize_cameras(cloud, cams, choose)
        seen = src >= 0
        assert seen.mean() > 0.8 and rep["uncoloured"] == int((~seen).sum())
        errors[choose] = np.median(np.abs(out.colors[seen] - cloud.colors[seen])) * 255
    assert max(errors.values()) < 25, errors
    _, src, _ = colorize_cameras(cloud, cams, "frontal")
    pc = np.stack([tf.apply(c.T_cam_world, cloud.points) for c in cams])  # cameras x points x 3
    off_axis = 1 - pc[..., 2] / np.linalg.norm(pc, axis=2)
    sees = np.stack([colorize_cameras(cloud, [c], "first")[1] == 0 for c in cams])  # each camera on its own
    chosen = src >= 0
    assert np.array_equal(chosen, sees.any(axis=0))
    best_seen = np.where(sees, off_axis, np.inf).min(axis=0)
    assert np.allclose(off_axis[src[chosen], np.flatnonzero(chosen)], best_seen[chosen])
    assert len(np.unique(src[chosen])) > 1  # several cameras win somewhere
    # a blurred copy (Gaussian 9 px) of frame 1 is left out by its sharpness; a mask hides frame 2's lower half
    blurred = cv2.GaussianBlur(frames[0][1], (0, 0), 9)
    sharp = [ColorCamera(frames[0][1], K, cams[0].T_cam_world), ColorCamera(blurred, K, cams[0].T_cam_world)]
    limit = 0.5 * (sharpness(frames[0][1]) + sharpness(blurred))
    _, src_b, rep_b = colorize_cameras(cloud, sharp[::-1], "first", min_sharpness=limit)
    assert not rep_b["cameras"][0]["used"] and rep_b["cameras"][0]["coloured"] == 0 and (src_b == 1).any()
    mask = np.ones(frames[1][1].shape[:2], np.uint8)
    mask[240:] = 0
    masked = ColorCamera(frames[1][1], K, cams[1].T_cam_world, mask=mask)
    _, src_m, _ = colorize_cameras(cloud, [masked], "first")
    pc1 = tf.apply(cams[1].T_cam_world, cloud.points[src_m == 0])
    assert len(pc1) > 100 and np.all(pc1[:, 1] / pc1[:, 2] * K[1, 1] + K[1, 2] < 240 + 1)


def test_fisheye_projection_is_opencvs():
    """The Kannala-Brandt model (no fisheye images in ../shared/data: made-up coefficients and points)."""
    from mapfuse.sensors.colorize import ColorCamera, project

    rng = np.random.default_rng(1)
    pts = rng.uniform([-3, -3, 0.5], [3, 3, 5], (200, 3))
    K = np.array([[300.0, 0, 320], [0, 300, 240], [0, 0, 1]])
    D = np.array([0.05, -0.01, 0.002, -0.0005])
    cam = ColorCamera(np.zeros((480, 640, 3), np.uint8), K, np.eye(4), model="fisheye", distortion=D)
    theta = np.arctan2(np.linalg.norm(pts[:, :2], axis=1), pts[:, 2])
    r = theta * (1 + D[0] * theta ** 2 + D[1] * theta ** 4 + D[2] * theta ** 6 + D[3] * theta ** 8)
    phi = np.arctan2(pts[:, 1], pts[:, 0])
    expect = np.column_stack([K[0, 0] * r * np.cos(phi) + K[0, 2], K[1, 1] * r * np.sin(phi) + K[1, 2]])
    assert np.allclose(project(cam, pts), expect, atol=1e-6)
    with pytest.raises(InputError, match="4 distortion"):
        project(ColorCamera(cam.image, K, np.eye(4), "fisheye", np.zeros(5)), pts)


def test_cli_colorize_writes_the_coloured_cloud(rgbd, tmp_path, capsys):
    """`mapfuse colorize` on frame 3's geometry with the other four real frames (KITTI-style calib.txt for the
    Kinect intrinsics): the colours agree with frame 3's own image, and a wrong pose file is refused."""
    import json

    from mapfuse.cli.main import main
    from mapfuse.core.trajectory import Trajectory
    from mapfuse.io import read_cloud, write_cloud, write_trajectory

    K, T_wc, frames = rgbd
    cloud = depth_to_cloud(frames[2][0], K, 1000.0, frames[2][1], max_depth=7.0, stride=4).transformed(T_wc[2])
    truth = cloud.colors.copy()
    write_cloud(tmp_path / "geometry.ply", PointCloud(cloud.points))
    (tmp_path / "img").mkdir()
    for i in (0, 1, 3, 4):
        cv2.imwrite(str(tmp_path / f"img/{i}.png"), cv2.cvtColor(frames[i][1], cv2.COLOR_RGB2BGR))
    write_trajectory(tmp_path / "poses.tum", Trajectory(np.arange(4.0), np.stack([T_wc[i] for i in (0, 1, 3, 4)])))
    (tmp_path / "calib.txt").write_text("P0: 518.0 0 325.5 0 0 519.0 253.5 0 0 0 1 0\n")
    args = ["colorize", str(tmp_path / "geometry.ply"), "--images", str(tmp_path / "img/*.png"), "--calib",
            str(tmp_path / "calib.txt"), "--poses", str(tmp_path / "poses.tum"), "-o", str(tmp_path / "out.ply"),
            "--report", str(tmp_path / "report.json")]
    assert main(args) == 0
    assert "points coloured from 4 of 4 images" in capsys.readouterr().out
    out = read_cloud(tmp_path / "out.ply")
    seen = np.asarray(out.colors).sum(axis=1) > 0
    assert seen.mean() > 0.8
    assert np.median(np.abs(out.colors[seen] - truth[seen])) * 255 < 25
    assert len(json.loads((tmp_path / "report.json").read_text())["cameras"]) == 4
    write_trajectory(tmp_path / "three.tum", Trajectory(np.arange(3.0), np.stack(T_wc[:3])))
    assert main(args[:7] + [str(tmp_path / "three.tum")] + ["-o", str(tmp_path / "bad.ply")]) == 2
    assert "3 poses for 4 images" in capsys.readouterr().err and not (tmp_path / "bad.ply").exists()
