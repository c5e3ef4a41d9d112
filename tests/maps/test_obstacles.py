"""Obstacle level maps (UAV obstacle-map thesis ch. 3.3) on real stereo: EuRoC V1_01 (indoor MAV) and
the KITTI 06 pair (outdoor car). Poses are the datasets' ground truth; where a case needs a pose the
data does not have (a tile corner, a far jump, a correction) the real keyframe is moved, and says so."""

from __future__ import annotations

import glob
import json

import cv2
import numpy as np
import pytest
import yaml

from mapfuse.core import transforms as tf
from mapfuse.core.errors import InputError
from mapfuse.maps import ObstacleConfig, ObstacleMap, is_free, occupied, window_occupancy
from mapfuse.maps.hulls import HullStats, cluster_hulls, flatten, map_rotation
from mapfuse.sensors import read_calibration
from mapfuse.sensors.calibration import read_euroc_camera

EUROC_CFG = dict(stripe=(-0.5, 0.5), min_depth=0.5, max_depth=6.0)
KITTI_CFG = dict(up="-y", min_depth=3.0, max_depth=25.0, stripe=(-1.5, 1.2), voxel_size=0.1, resolution=10.0)


@pytest.fixture(scope="module")
def euroc(data_dir):
    """Three keyframes (every 10th frame) with their Vicon cam0 poses."""
    from mapfuse.eval import interpolate_poses
    from mapfuse.io import read_trajectory

    d = data_dir / "euroc_V1_01_micro"
    calib = read_calibration(d / "mav0/cam0/sensor.yaml", d / "mav0/cam1/sensor.yaml")
    _, T_B0 = read_euroc_camera(d / "mav0/cam0/sensor.yaml")
    files = sorted(glob.glob(str(d / "mav0/cam0/data/*.png")))[::10][:3]
    stamps = np.array([int(p.split("/")[-1][:-4]) for p in files]) * 1e-9
    body, inside = interpolate_poses(read_trajectory(d / "V101_gt_evo.txt"), stamps)
    assert inside.all()
    pairs = [(cv2.imread(f, 0), cv2.imread(f.replace("cam0", "cam1"), 0)) for f in files]
    omap = ObstacleMap(ObstacleConfig(**EUROC_CFG), keep_points=True)
    for (L, R), T, t in zip(pairs, body @ T_B0, stamps):
        assert omap.add_stereo_keyframe(L, R, calib, T, t).status == "mapped"
    return {"map": omap, "calib": calib, "pairs": pairs, "poses": body @ T_B0, "stamps": stamps, "files": files}


@pytest.fixture(scope="module")
def kitti(data_dir):
    from mapfuse.io import read_trajectory

    d = data_dir / "kitti_odometry_06_frames_pyslam"
    calib = read_calibration(d / "KITTI04-12.yaml")
    T = read_trajectory(d / "06.txt", "kitti").poses[12]
    L, R = cv2.imread(str(d / "kitti06-12.png"), 0), cv2.imread(str(d / "kitti06-12-R.png"), 0)
    omap = ObstacleMap(ObstacleConfig(**KITTI_CFG), keep_points=True)
    assert omap.add_stereo_keyframe(L, R, calib, T).status == "mapped"
    return {"map": omap, "pose": T}


def _on_level(omap: ObstacleMap, points_world: np.ndarray, level: int) -> np.ndarray:
    """The same map-plane positions at the middle altitude of ``level``, back in world coordinates."""
    p = omap.to_map(points_world)
    lo, hi = omap.levels.level_range(level)
    p[:, 2] = 0.5 * (lo + hi)
    return p @ omap.R_map_world


def _assert_clusters_inside_their_polygons(omap: ObstacleMap) -> int:
    checked = 0
    for kf in omap.keyframes.values():
        pw = tf.apply(kf.T_world_kf, kf.clustered.points)
        by_cluster = {p.cluster: p for p in kf.polygons}
        for c in np.unique(kf.clustered.labels):
            poly = by_cluster[int(c)]
            pts = pw[kf.clustered.labels == c]
            alt = omap.to_map(pts)[:, 2]
            assert poly.z_min <= alt.min() and alt.max() <= poly.z_max
            for k in range(poly.levels[0], poly.levels[1] + 1):
                inside = occupied(omap, _on_level(omap, pts, k))
                assert inside.all(), f"cluster {c} of keyframe {kf.id}: {np.sum(~inside)} points outside on level {k}"
                checked += len(pts)
    return checked


def test_euroc_level_maps_cover_every_clustered_point(euroc):
    omap = euroc["map"]
    m = omap.metrics()
    assert m["keyframes"]["mapped"] == 3 and m["polygons"] >= 10 and m["levels"]["count"] >= 2
    assert _assert_clusters_inside_their_polygons(omap) > 3000
    # the MAV flies where it is: its own position must be free on its level
    for kf in omap.keyframes.values():
        assert is_free(omap, *kf.position)
    print(f"EuRoC: {m['polygons']} polygons on {m['levels']['count']} levels (d = 0.5 m)")


def test_kitti_level_maps_and_number_of_levels(kitti):
    omap = kitti["map"]
    m = omap.metrics()
    assert m["polygons"] >= 10
    assert _assert_clusters_inside_their_polygons(omap) > 500
    assert is_free(omap, *kitti["pose"][:3, 3])  # the camera on the car
    # the stripe spans 2.7 m of altitude: d = 0.5 m gives 6 levels, d = 1 m the thesis's 3-4
    assert 5 <= m["levels"]["count"] <= 7
    coarse = ObstacleMap(ObstacleConfig(**{**KITTI_CFG, "level_spacing": 1.0}))
    coarse.add_hulls(omap.keyframes[0].hulls, kitti["pose"])
    assert 3 <= len(coarse.level_numbers()) <= 4
    print(f"KITTI 06 frame 12: {m['levels']['count']} levels at d = 0.5 m, {len(coarse.level_numbers())} at d = 1 m")


def _hull_at(omap_cfg: dict, hull, T_world_kf, target_xy):
    """A pose that puts the hull's flattened bounding-box centre at ``target_xy`` (map plane): the real
    obstacle moved, the case the data has no pose for."""
    omap = ObstacleMap(ObstacleConfig(**omap_cfg))
    poly = flatten(tf.apply(T_world_kf, hull.vertices), omap.R_map_world, 0.0)
    centre = 0.5 * (poly.outline.min(axis=0) + poly.outline.max(axis=0))
    shift = omap.R_map_world.T @ np.array([*(np.asarray(target_xy) - centre), 0.0])
    return omap, tf.translation_matrix(shift) @ T_world_kf


def test_polygon_on_a_tile_corner_is_drawn_in_all_four_tiles(kitti):
    kf = kitti["map"].keyframes[0]
    hull = max(kf.hulls, key=lambda h: h.points)
    cfg = {**KITTI_CFG, "tile_size": 200}
    D, R = 200, KITTI_CFG["resolution"]
    omap, T = _hull_at(cfg, hull, kf.T_world_kf, (D / (2 * R), D / (2 * R)))  # the corner of tiles 0 and 1
    assert omap.add_hulls([hull], T).polygons == 1
    poly = omap.keyframes[0].polygons[0]
    for k in range(poly.levels[0], poly.levels[1] + 1):
        keys = {key for lv, key in poly.tiles if lv == k}
        assert keys == {(0, 0), (1, 0), (0, 1), (1, 1)}
        for key in keys:
            assert omap.levels.levels[k][key].any()
    pts = tf.apply(T, hull.vertices)
    assert occupied(omap, pts).all()
    # a planner's window across the corner: pixel for pixel what the tiles say at those pixel centres
    (x0, y0), (x1, y1) = poly.outline.min(axis=0) - 1.0, poly.outline.max(axis=0) + 1.0
    alt = 0.5 * sum(omap.levels.level_range(poly.levels[0]))
    w = window_occupancy(omap, x0, y0, x1, y1, alt)
    rows, cols = np.indices(w.occupancy.shape)
    centres = np.column_stack([w.origin[0] + (cols.ravel() + 0.5) * w.resolution,
                               w.origin[1] + (rows.ravel() + 0.5) * w.resolution, np.full(rows.size, alt)])
    assert np.array_equal(occupied(omap, centres @ omap.R_map_world).reshape(w.occupancy.shape), w.occupancy)
    assert w.occupancy.any() and not w.occupancy.all()


def test_moving_past_the_edge_of_tile_zero_creates_its_neighbour(euroc):
    kf = euroc["map"].keyframes[0]
    reach = max(np.abs(p.outline).max() for p in kf.polygons)
    D = int(2 * 20.0 * (reach + 0.5)) + 1  # the smallest tile (0, 0) that holds this keyframe's view
    omap = ObstacleMap(ObstacleConfig(**EUROC_CFG, tile_size=D, resolution=20.0))
    omap.add_hulls(kf.hulls, kf.T_world_kf)
    assert omap.levels.explored == {(0, 0)}
    # the same view one tile further along x: the MAV crosses the edge of tile (0, 0)
    step = D / 20.0
    omap.add_hulls(kf.hulls, tf.translation_matrix([step, 0, 0]) @ kf.T_world_kf)
    assert omap.levels.explored == {(0, 0), (1, 0)}
    assert all(tiles.keys() == {(0, 0), (1, 0)} for tiles in omap.levels.levels.values())
    assert is_free(omap, *(kf.position + [step, 0, 0]))


def test_pose_correction_moves_polygons_and_leaves_no_trace(kitti):
    kf0 = kitti["map"].keyframes[0]
    omap = ObstacleMap(ObstacleConfig(**KITTI_CFG))
    omap.add_hulls(kf0.hulls, kf0.T_world_kf)
    old_pts = np.vstack([tf.apply(kf0.T_world_kf, h.vertices) for h in kf0.hulls])
    assert occupied(omap, old_pts).mean() > 0.99
    corrected = tf.translation_matrix([3.0, 0, 0]) @ kf0.T_world_kf  # a loop closure moves the keyframe 3 m
    omap.update_pose(0, corrected)
    fresh = ObstacleMap(ObstacleConfig(**KITTI_CFG))
    fresh.add_hulls(kf0.hulls, corrected)
    assert omap.level_numbers() == fresh.level_numbers()
    for k in fresh.level_numbers():  # identical to a map that never saw the old pose
        assert omap.levels.levels[k].keys() == fresh.levels.levels[k].keys()
        for key, t in fresh.levels.levels[k].items():
            assert np.array_equal(omap.levels.levels[k][key], t)
    assert occupied(omap, old_pts + [3.0, 0, 0]).mean() > 0.99
    assert occupied(omap, old_pts).mean() < occupied(omap, old_pts + [3.0, 0, 0]).mean()


def test_loop_closure_rebuilds_from_local_keyframes_only(euroc):
    kf = euroc["map"].keyframes[0]
    omap = ObstacleMap(ObstacleConfig(**EUROC_CFG))
    far = tf.translation_matrix([60.0, 0, 0]) @ kf.T_world_kf  # the same view revisited 60 m away
    omap.add_hulls(kf.hulls, kf.T_world_kf)
    omap.add_hulls(kf.hulls, far)
    pts = np.vstack([tf.apply(kf.T_world_kf, h.vertices) for h in kf.hulls])
    assert occupied(omap, pts).all() and occupied(omap, pts + [60.0, 0, 0]).all()
    shifted = tf.translation_matrix([0, 1.0, 0]) @ far
    broken = shifted.copy()
    broken[2, 3] = np.inf
    with pytest.raises(InputError):  # one bad corrected pose: refused before anything changes
        omap.rebuild_local({1: shifted, 0: broken}, radius=10.0)
    assert occupied(omap, pts).all() and np.array_equal(omap.keyframes[1].T_world_kf, far)
    kept = omap.rebuild_local({1: shifted}, radius=10.0)  # around the newest keyframe
    assert kept == [1]
    assert not occupied(omap, pts).any()  # the old part of the map is gone
    assert occupied(omap, pts + [60.0, 1.0, 0]).all()
    omap.rebuild_all()
    assert occupied(omap, pts).all()


def test_queries_answer_from_the_tiles(euroc):
    omap = euroc["map"]
    kf = omap.keyframes[0]
    obstacle = tf.apply(kf.T_world_kf, kf.clustered.points[:50])
    assert not any(is_free(omap, *p) for p in obstacle)
    far = kf.position + [100.0, 0, 0]
    assert not is_free(omap, *far) and is_free(omap, *far, unknown_is_free=True)
    k = int(omap.levels.level_of(kf.position[2]))
    g = omap.grid
    x0, y0 = g.lower_left((0, 0))
    w = window_occupancy(omap, x0 + 0.01, y0 + 0.01, x0 + g.size / g.resolution - 0.01,
                         y0 + g.size / g.resolution - 0.01, kf.position[2])
    assert w.level == k and w.occupancy.shape == (g.size, g.size)
    assert np.array_equal(w.occupancy, omap.levels.levels[k][(0, 0)] > 0) and 0 < w.occupied_fraction < 0.5
    with pytest.raises(InputError):
        window_occupancy(omap, 1, 1, 0, 2, 0.5)


def test_bad_input_is_counted_or_refused(euroc):
    for bad in (dict(resolution=0), dict(resolution=-2.0), dict(tile_size=0), dict(tile_size=-10),
                dict(level_spacing=0), dict(up="z")):
        with pytest.raises(InputError):
            ObstacleConfig.from_dict(bad)
    with pytest.raises(InputError, match="unknown key"):
        ObstacleConfig.from_dict({"resolutoin": 10})
    kf = euroc["map"].keyframes[0]
    omap = ObstacleMap(ObstacleConfig(**EUROC_CFG))
    nan_pose = kf.T_world_kf.copy()
    nan_pose[0, 3] = np.nan
    assert omap.add_hulls(kf.hulls, nan_pose).status == "skipped"
    assert omap.add_keyframe(kf.clustered.points, nan_pose).status == "skipped"
    assert omap.add_keyframe(kf.clustered.points, kf.T_world_kf).status == "mapped"
    jump = tf.translation_matrix([1e6, 0, 0]) @ kf.T_world_kf  # 40 000 tiles away
    assert omap.add_hulls(kf.hulls, jump).status == "skipped"
    assert omap.add_keyframe(kf.clustered.points[:5], kf.T_world_kf).status == "skipped"  # empty after filtering
    black = np.zeros_like(euroc["pairs"][0][0])
    assert omap.add_stereo_keyframe(black, black, euroc["calib"], kf.T_world_kf).status == "skipped"
    assert omap.metrics()["keyframes"]["skipped"] == {"invalid_pose": 2, "pose_far_outside_tiles": 1,
                                                      "empty_after_filtering": 2}
    # one stray point 100 km out, or 1 km up, in a real hull (a bad cloud): the polygon is refused, counted
    from mapfuse.maps.hulls import LocalHull

    h = kf.hulls[0]
    wide = LocalHull(np.vstack([h.vertices, tf.apply(tf.invert(kf.T_world_kf), [[1e5, 0, 1.0]])]), h.points + 1)
    tall = LocalHull(np.vstack([h.vertices, tf.apply(tf.invert(kf.T_world_kf), [[1.0, 2.0, 1e3]])]), h.points + 1)
    assert omap.add_hulls([wide, tall], kf.T_world_kf).polygons == 0
    assert omap.metrics()["polygons_skipped"] == {"too_many_tiles": 1, "too_many_levels": 1}
    with pytest.raises(InputError):
        omap.update_pose(0, nan_pose)
    with pytest.raises(InputError):
        omap.remove_keyframe(99)


def test_degenerate_clusters_are_counted_not_raised():
    """Synthetic (no real cluster is this small or this flat): 3 points, a flat square, a line, a solid."""
    rng = np.random.default_rng(0)
    three = rng.normal(size=(3, 3))
    flat = np.column_stack([rng.uniform(0, 1, 50), rng.uniform(0, 1, 50), np.zeros(50)])
    line = np.column_stack([np.linspace(0, 1, 20), np.zeros(20), np.linspace(0, 1, 20)]) + [3, 0, 0]
    solid = rng.uniform(0, 1, (40, 3)) + [6, 0, 0]
    pts = np.vstack([three, flat, line, solid])
    labels = np.repeat([0, 1, 2, 3], [3, 50, 20, 40])
    stats = HullStats()
    hulls = cluster_hulls(pts, labels, stats)
    assert (stats.too_few_points, stats.flat_fallbacks, stats.hulls) == (1, 2, 3)
    R = map_rotation("+z")
    polys = [flatten(h.vertices, R, 0.05) for h in hulls]
    assert all(p is not None and len(p.outline) >= 3 for p in polys)  # the vertical line stays an obstacle
    omap = ObstacleMap(ObstacleConfig())
    omap.add_hulls(hulls, np.eye(4))
    assert occupied(omap, line).all() and occupied(omap, flat).all()


def _euroc_stereo_args(tmp_path, data_dir, euroc, n=2):
    import shutil

    from mapfuse.core.trajectory import Trajectory
    from mapfuse.io import write_trajectory

    d = data_dir / "euroc_V1_01_micro/mav0"
    for side in ("cam0", "cam1"):
        (tmp_path / side).mkdir(exist_ok=True)
        for f in euroc["files"][:n]:
            shutil.copy(f.replace("cam0", side), tmp_path / side)
    write_trajectory(tmp_path / "cam0.tum", Trajectory(euroc["stamps"][:n], euroc["poses"][:n]))
    return ["obstacles", "--left", str(tmp_path / "cam0/*.png"), "--right", str(tmp_path / "cam1/*.png"),
            "--calib", str(d / "cam0/sensor.yaml"), "--calib-right", str(d / "cam1/sensor.yaml"),
            "--poses", str(tmp_path / "cam0.tum"), "--stripe", "-0.5", "0.5", "--max-depth", "6"]


def test_cli_stereo_writes_planner_outputs(tmp_path, data_dir, euroc, capsys):
    from mapfuse.cli.main import main

    out = tmp_path / "out"
    assert main(_euroc_stereo_args(tmp_path, data_dir, euroc) + ["-o", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["keyframes"]["mapped"] == 2 and metrics["levels"]["count"] >= 2
    assert yaml.safe_load((out / "config.yaml").read_text())["stripe"] == [-0.5, 0.5]
    # the library on the same two pairs gives the same map
    lib = ObstacleMap(ObstacleConfig(**EUROC_CFG))
    for (L, R), T in zip(euroc["pairs"][:2], euroc["poses"][:2]):
        lib.add_stereo_keyframe(L, R, euroc["calib"], T)
    assert metrics["polygons"] == len(lib.polygons())
    for k in lib.level_numbers():
        ldir = out / "levels" / f"level_{k:+d}"
        tile_yaml = yaml.safe_load((ldir / "tiles/tile_0_0.yaml").read_text())
        assert tile_yaml["resolution"] == pytest.approx(0.05) and tile_yaml["negate"] == 1
        assert tile_yaml["origin"][:2] == pytest.approx(list(lib.grid.lower_left((0, 0))))
        img = cv2.imread(str(ldir / tile_yaml["image"]) if "/" in tile_yaml["image"] else
                         str(ldir / "tiles" / tile_yaml["image"]), cv2.IMREAD_UNCHANGED)
        # map_server reads row 0 as the top (largest y): flipped back it is the library's tile
        assert np.array_equal(np.flipud(img) > 127, lib.levels.levels[k][(0, 0)] > 0)
        level = yaml.safe_load((ldir / "level.yaml").read_text())
        assert cv2.imread(str(ldir / level["image"]), 0).shape == (500, 500)
        assert cv2.imread(str(ldir / "contours.png"), 0).any()
        gj = json.loads((ldir / "obstacles.geojson").read_text())
        assert len(gj["features"]) == metrics["levels"]["per_level"][str(k)]["polygons"] == len(lib.polygons(k))
        for feat, poly in zip(gj["features"], lib.polygons(k)):  # the drawn outlines, closed rings
            ring = np.array(feat["geometry"]["coordinates"][0])
            assert feat["geometry"]["type"] == "Polygon" and np.allclose(ring[0], ring[-1])
            assert np.allclose(ring[:-1], poly.outline, atol=1e-9)
            assert feat["properties"]["z_min"] == pytest.approx(poly.z_min)
    html = (out / "report.html").read_text()
    assert html.count("<img") == metrics["levels"]["count"]
    assert "<td>Keyframes / mapped</td><td>2</td>" in html  # readable names, not only the JSON dump
    for k in lib.level_numbers():  # a figure per level for people, beside the planner's mask
        fig = cv2.imread(str(out / "levels" / f"level_{k:+d}" / "figure.png"), cv2.IMREAD_COLOR)
        assert fig is not None and fig.shape[0] > 300 and len(np.unique(fig.reshape(-1, 3), axis=0)) > 10
    assert "keyframes" in capsys.readouterr().out


def test_cli_stereo_takes_a_recorded_body_trajectory_by_timestamp(tmp_path, data_dir, euroc, capsys):
    """The Vicon file as recorded (200 Hz body poses, not one per image): matched to the images by their
    nanosecond names and moved to cam0 by the calibration's T_BS, it gives the map of the cam0 poses."""
    from mapfuse.cli.main import main

    args = _euroc_stereo_args(tmp_path, data_dir, euroc)
    args[args.index("--poses") + 1] = str(data_dir / "euroc_V1_01_micro/V101_gt_evo.txt")
    out = tmp_path / "out"
    assert main(args + ["-o", str(out)]) == 0
    assert "body poses" in capsys.readouterr().err
    metrics = json.loads((out / "metrics.json").read_text())
    lib = ObstacleMap(ObstacleConfig(**EUROC_CFG))
    for (L, R), T in zip(euroc["pairs"][:2], euroc["poses"][:2]):
        lib.add_stereo_keyframe(L, R, euroc["calib"], T)
    assert metrics["keyframes"]["mapped"] == 2 and metrics["polygons"] == len(lib.polygons())
    # given as camera poses, the same file draws another map (the 0.2 m body-camera offset and rotation)
    assert main(args + ["--poses-frame", "camera", "-o", str(tmp_path / "cam")]) == 0
    assert json.loads((tmp_path / "cam/metrics.json").read_text())["polygons"] != metrics["polygons"] or \
        json.loads((tmp_path / "cam/metrics.json").read_text())["levels"] != metrics["levels"]


def test_cli_stereo_poses_outside_the_images_time_are_refused(tmp_path, data_dir, euroc, capsys):
    from mapfuse.cli.main import main
    from mapfuse.core.trajectory import Trajectory
    from mapfuse.io import write_trajectory

    args = _euroc_stereo_args(tmp_path, data_dir, euroc)
    write_trajectory(tmp_path / "late.tum", Trajectory(euroc["stamps"] + 1000.0, euroc["poses"]))
    args[args.index("--poses") + 1] = str(tmp_path / "late.tum")
    assert main(args + ["-o", str(tmp_path / "out")]) != 0
    assert "time span" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_cli_ready_clouds_and_map_with_keyframes(tmp_path, euroc):
    from mapfuse.cli.main import main
    from mapfuse.core.cloud import PointCloud
    from mapfuse.core.trajectory import Trajectory
    from mapfuse.io import write_cloud, write_trajectory

    omap = ObstacleMap(ObstacleConfig(**EUROC_CFG))
    clouds = [omap.stereo_cloud(L, R, euroc["calib"]) for L, R in euroc["pairs"][:2]]
    for i, c in enumerate(clouds):
        write_cloud(tmp_path / f"kf{i}.ply", c)
        omap.add_keyframe(c, euroc["poses"][i])
    write_trajectory(tmp_path / "kf.tum", Trajectory(euroc["stamps"][:2], euroc["poses"][:2]))
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(yaml.safe_dump({"stripe": [-0.5, 0.5], "max_depth": 6.0}))
    assert main(["obstacles", "--clouds", str(tmp_path / "kf*.ply"), "--poses", str(tmp_path / "kf.tum"),
                 "--config", str(cfg), "-o", str(tmp_path / "a")]) == 0
    a = json.loads((tmp_path / "a/metrics.json").read_text())
    assert a["input"] == "clouds" and a["polygons"] == len(omap.polygons())
    # `mapfuse map` / `mapfuse vo` style: one fused world map plus keyframe poses
    world = PointCloud.concatenate([c.transformed(T) for c, T in zip(clouds, euroc["poses"][:2])])
    write_cloud(tmp_path / "map.ply", world)
    assert main(["obstacles", "--map", str(tmp_path / "map.ply"), "--keyframes", str(tmp_path / "kf.tum"),
                 "--crs", "EPSG:32632", "-o", str(tmp_path / "b")]) == 0
    b = json.loads((tmp_path / "b/metrics.json").read_text())
    gj = json.loads(next((tmp_path / "b").glob("levels/*/obstacles.geojson")).read_text())
    assert gj["crs"]["properties"]["name"] == "EPSG:32632"
    assert b["input"] == "map" and b["keyframes"]["mapped"] == 2 and b["polygons"] >= 5
    # loop closure from the command line: corrected poses, local rebuild
    moved = Trajectory(euroc["stamps"][:2], np.stack([tf.translation_matrix([0, 0, 0.5]) @ T for T in euroc["poses"][:2]]))
    write_trajectory(tmp_path / "kf_corrected.tum", moved)
    assert main(["obstacles", "--clouds", str(tmp_path / "kf*.ply"), "--poses", str(tmp_path / "kf.tum"),
                 "--config", str(cfg), "--corrected-poses", str(tmp_path / "kf_corrected.tum"),
                 "-o", str(tmp_path / "c")]) == 0
    c = json.loads((tmp_path / "c/metrics.json").read_text())
    assert c["rebuild"] == {"mode": "local", "keyframes_re_added": 2, "radius": 10.0}
    za, zc = _polygon_altitudes(tmp_path / "a"), _polygon_altitudes(tmp_path / "c")
    assert za.keys() == zc.keys() and len(za) == a["polygons"]
    assert all(zc[key] == pytest.approx(za[key] + 0.5) for key in za)  # every obstacle rose with its keyframe


def _polygon_altitudes(out) -> dict:
    z = {}
    for f in out.glob("levels/*/obstacles.geojson"):
        for feat in json.loads(f.read_text())["features"]:
            pr = feat["properties"]
            z[(pr["keyframe"], pr["cluster"])] = pr["z_min"]
    return z


def test_cli_bad_input_exits_nonzero_and_writes_nothing(tmp_path, data_dir, euroc, capsys):
    from mapfuse.cli.main import main

    args = _euroc_stereo_args(tmp_path, data_dir, euroc, n=1)
    for extra in (["--resolution", "0"], ["--tile-size", "-5"], ["--level-spacing", "-1"]):
        assert main(args + extra + ["-o", str(tmp_path / "bad")]) == 2
        assert not (tmp_path / "bad").exists()
        err = capsys.readouterr().err
        assert err.startswith("mapfuse obstacles: error:") and err.count("\n") == 1
    i = args.index("--poses") + 1
    (tmp_path / "nan.tum").write_text("0 nan 0 0 0 0 0 1\n")
    for poses, message in (("nan.tum", "non-finite value in pose 0"),):
        assert main(args[:i] + [str(tmp_path / poses)] + args[i + 1:] + ["-o", str(tmp_path / "bad")]) == 2
        assert message in capsys.readouterr().err and not (tmp_path / "bad").exists()
    (tmp_path / "full").mkdir()
    (tmp_path / "full/x").write_text("keep")
    assert main(args + ["-o", str(tmp_path / "full")]) == 2
    assert (tmp_path / "full/x").read_text() == "keep"


def test_voxel_baseline_marks_the_keyframe_points(euroc):
    """The plain 3D grid bench/obstacles compares against: every input point's voxel is occupied."""
    from mapfuse.maps.voxels import VoxelOccupancy

    kf = euroc["map"].keyframes[0]
    pts = tf.apply(kf.T_world_kf, kf.clustered.points)
    grid = VoxelOccupancy(0.05)
    grid.update(pts)
    assert grid.occupied(pts).all() and not grid.occupied(pts + [0, 0, 50.0]).any()
    assert 0 < grid.voxels() <= len(pts) and grid.memory_bytes() == len(grid.chunks) * 32 ** 3
    with pytest.raises(InputError):
        VoxelOccupancy(0.0)


def test_outputs_are_whole_or_absent_and_huge_levels_stay_tiles(tmp_path, euroc, monkeypatch):
    from mapfuse.maps import export, report

    kf = euroc["map"].keyframes[0]
    omap = ObstacleMap(ObstacleConfig(**EUROC_CFG, max_stitched_pixels=1000))  # every level "too large"
    omap.add_hulls(kf.hulls, kf.T_world_kf)
    m = export.write_outputs(omap, tmp_path / "out", kf.position[None])
    k = omap.level_numbers()[0]
    ldir = tmp_path / "out/levels" / f"level_{k:+d}"
    assert m["outputs"][str(k)]["stitched"] is None and not (ldir / "level.png").exists()
    assert (ldir / "tiles/tile_0_0.png").exists() and "too large to draw" in (tmp_path / "out/report.html").read_text()

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(report, "write_report", broken)
    with pytest.raises(OSError):
        export.write_outputs(omap, tmp_path / "second", kf.position[None])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no partial folder, no temporary left
    with pytest.raises(OSError):
        export.write_outputs(omap, tmp_path / "out", kf.position[None], overwrite=True)
    assert (ldir / "tiles/tile_0_0.png").exists()  # a failed overwrite keeps the previous results
