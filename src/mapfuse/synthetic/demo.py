"""The embedded default scenario: a street block, a ground robot that maps it geo-referenced, and a drone
whose monocular-SLAM map and trajectory live in their own frame with unknown scale. Deterministic by seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.cloud import PointCloud
from mapfuse.core.trajectory import Trajectory
from mapfuse.synthetic.simulate import drifting, look_rotation, monocular_map, scan_along

# a projected (UTM-like) origin: the reference map lives at large coordinates, as real ones do
GEO_ORIGIN = np.array([512_000.0, 5_403_000.0, 120.0])


def _sample_rect(rng, origin, u, v, density, normal, color):
    area = np.linalg.norm(u) * np.linalg.norm(v)
    n = max(int(area * density), 4)
    a, b = rng.random((2, n))
    pts = origin + a[:, None] * u + b[:, None] * v
    return pts, np.tile(normal, (n, 1)), np.tile(color, (n, 1))


def _box(rng, lo, hi, density, color, top=True):
    """Walls (and roof) of an axis-aligned box with outward normals."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    dx, dy, dz = hi - lo
    faces = [
        (lo, [dx, 0, 0], [0, 0, dz], [0, -1, 0]),
        ([lo[0], hi[1], lo[2]], [dx, 0, 0], [0, 0, dz], [0, 1, 0]),
        (lo, [0, dy, 0], [0, 0, dz], [-1, 0, 0]),
        ([hi[0], lo[1], lo[2]], [0, dy, 0], [0, 0, dz], [1, 0, 0]),
    ]
    if top:
        faces.append(([lo[0], lo[1], hi[2]], [dx, 0, 0], [0, dy, 0], [0, 0, 1]))
    out = [_sample_rect(rng, np.asarray(o, float), np.asarray(u, float), np.asarray(v, float), density,
                        np.asarray(n, float), color) for o, u, v, n in faces]
    return [np.vstack(x) for x in zip(*out)]


def _cylinder(rng, base, radius, height, density, color):
    n = int(2 * np.pi * radius * height * density)
    th = rng.uniform(0, 2 * np.pi, n)
    h = rng.uniform(0, height, n)
    nrm = np.column_stack([np.cos(th), np.sin(th), np.zeros(n)])
    pts = np.asarray(base, float) + np.column_stack([radius * nrm[:, :2], h])
    return pts, nrm, np.tile(color, (n, 1))


def street_block(rng: np.random.Generator, density: float = 25.0) -> PointCloud:
    """A 60 m x 40 m block: ground with kerbs, buildings of varied height, columns, parked boxes, clutter."""
    parts = []
    g = _sample_rect(rng, np.array([-5.0, -5.0, 0.0]), np.array([70.0, 0, 0]), np.array([0, 50.0, 0]),
                     density / 5, np.array([0, 0, 1.0]), np.array([0.45, 0.45, 0.45]))
    parts.append(g)
    x = 0.0
    while x < 58:  # buildings on the south side of the street (y < 14)
        w = rng.uniform(6, 12)
        h = rng.uniform(4, 16)
        d = rng.uniform(6, 11)
        col = rng.uniform(0.3, 0.9, 3)
        parts.append(_box(rng, [x, 14 - d, 0], [x + w, 14, h], density, col))
        x += w + rng.uniform(1.0, 4.0)
    x = 2.0
    while x < 56:  # and on the north side (y > 26)
        w = rng.uniform(8, 14)
        h = rng.uniform(5, 12)
        col = rng.uniform(0.3, 0.9, 3)
        parts.append(_box(rng, [x, 26, 0], [x + w, 26 + rng.uniform(6, 10), h], density, col))
        x += w + rng.uniform(2.0, 5.0)
    for cx in np.arange(4, 58, 7.5):  # columns / lamp posts on both kerbs
        parts.append(_cylinder(rng, [cx + rng.uniform(-1, 1), 15.2, 0], 0.25, rng.uniform(3, 6), density,
                               np.array([0.2, 0.2, 0.25])))
        parts.append(_cylinder(rng, [cx + rng.uniform(-1, 1), 24.8, 0], 0.25, rng.uniform(3, 6), density,
                               np.array([0.2, 0.2, 0.25])))
    for _ in range(9):  # parked vehicles and crates
        cx = rng.uniform(3, 57)
        cy = rng.choice([16.5, 23.5])
        L, W, H = rng.uniform(1.0, 4.5), rng.uniform(1.0, 2.0), rng.uniform(0.8, 1.8)
        parts.append(_box(rng, [cx, cy - W / 2, 0], [cx + L, cy + W / 2, H], density, rng.uniform(0.2, 1.0, 3)))
    for _ in range(40):  # small clutter
        cx, cy = rng.uniform(0, 60), rng.uniform(14.5, 25.5)
        s = rng.uniform(0.2, 0.6)
        parts.append(_box(rng, [cx, cy, 0], [cx + s, cy + s, s], density, rng.uniform(0.2, 1.0, 3)))
    pts, nrm, col = (np.vstack(x) for x in zip(*parts))
    return PointCloud(pts, normals=nrm, colors=np.clip(col, 0, 1))


@dataclass
class DemoScenario:
    reference_map: PointCloud  # geo-referenced (projected coordinates)
    moving_map: PointCloud  # drone, SLAM frame
    moving_trajectory: Trajectory  # drone, SLAM frame, drifting
    ground_truth: Trajectory  # drone, geo frame
    ground_robot_trajectory: Trajectory  # geo frame
    T_geo_slam: np.ndarray  # the true similarity (for tests)
    init_guess: np.ndarray  # a rough fix: off by metres, degrees and percent of scale
    drift_floor_rmse_m: float  # error that remains even with the true similarity


def _path_poses(positions: np.ndarray, forward_fn) -> np.ndarray:
    poses = np.tile(np.eye(4), (len(positions), 1, 1))
    for i, p in enumerate(positions):
        poses[i, :3, :3] = look_rotation(forward_fn(i))
        poses[i, :3, 3] = p
    return poses


def make_scenario(seed: int = 7) -> DemoScenario:
    rng = np.random.default_rng(seed)
    env = street_block(rng)
    # ground robot: drives the street, camera looking to its right (south), 1.2 m up
    gx = np.arange(1.0, 59.0, 1.0)
    g_pos = np.column_stack([gx, np.full_like(gx, 19.0), np.full_like(gx, 1.2)])
    g_poses = _path_poses(g_pos, lambda i: np.array([0.25, -1.0, 0.05]))
    ground_map = scan_along(env, g_poses, 28.0, (100.0, 75.0), 0.25, 0.02, rng)
    # drone: takes off, climbs to 7 m, flies the block looking forward-down-right, lands
    up = np.linspace(0.2, 7.0, 30)
    cruise_x = np.linspace(4.0, 54.0, 200)
    down = np.linspace(7.0, 0.2, 30)
    d_pos = np.vstack([
        np.column_stack([np.full(30, 4.0), np.full(30, 21.0), up]),
        np.column_stack([cruise_x, 21.0 + 1.5 * np.sin(cruise_x / 9.0), np.full(200, 7.0)]),
        np.column_stack([np.full(30, 54.0), np.full(30, 21.0 + 1.5 * np.sin(54.0 / 9.0)), down]),
    ])
    d_poses = _path_poses(d_pos, lambda i: np.array([0.6, -0.7, -0.6]))
    stamps = np.arange(len(d_pos)) * 0.1
    gt_local = Trajectory(stamps, d_poses)
    drone_seen = scan_along(env, d_poses[::3], 30.0, (90.0, 70.0), 0.35, 0.0, rng)
    # the SLAM frame: origin at the first drone pose, its own orientation, unknown scale
    slam_scale = float(np.exp(rng.uniform(np.log(0.2), np.log(0.5))))
    T_world_slam = tf.make_transform(d_poses[0, :3, :3], d_poses[0, :3, 3], scale=1.0 / slam_scale)
    T_slam_world = tf.invert(T_world_slam)
    moving_map = monocular_map(drone_seen, T_slam_world, 6000, 0.04, 0.03, rng)
    est_local = drifting(gt_local, 0.006, rng)
    moving_traj = est_local.transformed(T_slam_world)
    # geo-reference everything the ground robot knows
    G = tf.translation_matrix(GEO_ORIGIN)
    reference_map = ground_map.transformed(G)
    ground_truth = gt_local.transformed(G)
    T_geo_slam = G @ T_world_slam
    drift_floor = float(np.sqrt(np.mean(np.sum((est_local.positions - gt_local.positions) ** 2, axis=1))))
    # a rough fix: 1.5 m, 6 degrees of heading, 8 % of scale off
    yaw = tf.make_transform(tf.euler_zyx_to_matrix(0, 0, np.radians(6.0)))
    c = ground_truth.positions.mean(axis=0)
    off = tf.translation_matrix(c + np.array([1.2, -0.9, 0.0])) @ yaw @ tf.make_transform(scale=1.08) @ \
        tf.translation_matrix(-c)
    init = off @ T_geo_slam
    return DemoScenario(reference_map, moving_map, moving_traj, ground_truth,
                        Trajectory(np.arange(len(g_pos)) * 1.0, g_poses).transformed(G), T_geo_slam, init, drift_floor)


def paper_table(metrics: dict) -> str:
    """The aerial/ground paper's Table 1 layout: MAE/RMSE uncorrected vs corrected (horizontal phase)."""
    t = metrics["trajectory"]
    u, c = t["uncorrected"], t["corrected"]
    rows = [
        "Metric              Uncorrected   Corrected",
        f"MAE  [m]            {u['mae_m']:11.3f} {c['mae_m']:11.3f}",
        f"RMSE [m]            {u['rmse_m']:11.3f} {c['rmse_m']:11.3f}",
        f"MAE  horiz. [m]     {u['mae_horizontal_m']:11.3f} {c['mae_horizontal_m']:11.3f}",
        f"RMSE horiz. [m]     {u['rmse_horizontal_m']:11.3f} {c['rmse_horizontal_m']:11.3f}",
        f"improvement (RMSE)  {t['improvement']:.1f}x   ({c['matched_poses']} poses matched)",
    ]
    if "first" in str(t.get("uncorrected_basis", "")):
        rows.append("(no initial guess: 'Uncorrected' is the trajectory put on the ground truth's first pose)")
    return "\n".join(rows)


@dataclass
class ImageScenario:
    """The demo street rendered for a drone's camera (synthetic images): the geo-referenced reference map
    (the ground robot's scans plus an airborne LiDAR strip), the drone's frames and intrinsics, and its true
    trajectory in the geo frame."""

    reference_map: PointCloud
    frames: list  # (timestamp, grey image)
    K: np.ndarray
    ground_truth: Trajectory  # camera poses, geo frame
    image_size: tuple[int, int]
    right_frames: list | None = None  # (timestamp, grey image) of a rectified right camera, when asked for
    baseline_m: float | None = None  # that camera's offset along the left camera's x axis


def street_boxes(rng: np.random.Generator):
    """Boxes of a street block like :func:`street_block`'s (ground slab, buildings on both sides, parked
    vehicles), as (lo, hi, brightness) for the renderer and the point sampler alike."""
    boxes = [((-5.0, -5.0, -0.5), (70.0, 45.0, 0.0), 0.8)]
    x = 0.0
    while x < 58:
        w, h, d = rng.uniform(6, 12), rng.uniform(4, 16), rng.uniform(6, 11)
        boxes.append(((x, 14 - d, 0.0), (x + w, 14.0, h), rng.uniform(0.6, 1.0)))
        x += w + rng.uniform(1.0, 4.0)
    x = 2.0
    while x < 56:
        w, h = rng.uniform(8, 14), rng.uniform(5, 12)
        boxes.append(((x, 26.0, 0.0), (x + w, 26 + rng.uniform(6, 10), h), rng.uniform(0.6, 1.0)))
        x += w + rng.uniform(2.0, 5.0)
    for _ in range(9):
        cx, cy = rng.uniform(3, 57), rng.choice([16.5, 23.5])
        L, W, H = rng.uniform(1.0, 4.5), rng.uniform(1.0, 2.0), rng.uniform(0.8, 1.8)
        boxes.append(((cx, cy - W / 2, 0.0), (cx + L, cy + W / 2, H), rng.uniform(0.5, 1.0)))
    return boxes


def make_image_scenario(seed: int = 7, n_frames: int = 60, size: tuple[int, int] = (480, 360),
                        stereo_baseline_m: float | None = None) -> ImageScenario:
    """The drone's frames of the demo street; with ``stereo_baseline_m`` also a rectified right camera's."""
    from mapfuse.synthetic.render import Box, Scene, render

    rng = np.random.default_rng(seed)
    boxes = street_boxes(rng)
    parts = [_box(rng, lo, hi, 25.0, np.full(3, b), top=True) for lo, hi, b in boxes[1:]]
    parts.append(_sample_rect(rng, np.array([-5.0, -5.0, 0.0]), np.array([70.0, 0, 0]), np.array([0, 50.0, 0]),
                              5.0, np.array([0, 0, 1.0]), np.full(3, 0.8)))
    pts, nrm, col = (np.vstack(x) for x in zip(*parts))
    env = PointCloud(pts, normals=nrm, colors=col)
    gx = np.arange(1.0, 59.0, 2.0)
    g_pos = np.column_stack([gx, np.full_like(gx, 19.0), np.full_like(gx, 1.2)])
    ground_map = scan_along(env, _path_poses(g_pos, lambda i: np.array([0.25, -1.0, 0.05])), 28.0, (100.0, 75.0),
                            0.25, 0.02, rng)
    # and an airborne LiDAR strip over the block (roofs and the street from above), as city surveys have
    a_x = np.arange(0.0, 61.0, 10.0)
    a_pos = np.column_stack([a_x, np.full_like(a_x, 20.0), np.full_like(a_x, 45.0)])
    aerial = scan_along(env, _path_poses(a_pos, lambda i: np.array([0.05, -0.3, -1.0])), 80.0, (90.0, 70.0),
                        0.3, 0.03, rng)
    ground_map = PointCloud.concatenate([ground_map, aerial])
    cruise_x = 4.0 + 0.5 * np.arange(n_frames)
    d_pos = np.column_stack([cruise_x, 21.0 + 1.5 * np.sin(cruise_x / 9.0), np.full(n_frames, 7.0)])
    d_poses = _path_poses(d_pos, lambda i: np.array([0.6, -0.7, -0.6]))
    scene = Scene([Box(lo, hi, False, b) for lo, hi, b in boxes], seed=seed)
    w, h = size
    f = 0.75 * w
    K = np.array([[f, 0, w / 2.0], [0, f, h / 2.0], [0, 0, 1.0]])
    stamps = np.arange(n_frames) * 0.1
    frames = [(float(t), render(scene, K, T, size)[0]) for t, T in zip(stamps, d_poses)]
    right = None
    if stereo_baseline_m is not None:
        T_left_right = tf.translation_matrix([stereo_baseline_m, 0.0, 0.0])
        right = [(float(t), render(scene, K, T @ T_left_right, size)[0]) for t, T in zip(stamps, d_poses)]
    G = tf.translation_matrix(GEO_ORIGIN)
    return ImageScenario(ground_map.transformed(G), frames, K, Trajectory(stamps, d_poses).transformed(G), size,
                         right, stereo_baseline_m)


def rough_fix(T_true: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """The demo's rough initial guess: 1.5 m, 6 degrees of heading and 8 % of scale off the truth."""
    yaw = tf.make_transform(tf.euler_zyx_to_matrix(0, 0, np.radians(6.0)))
    off = tf.translation_matrix(centre + np.array([1.2, -0.9, 0.0])) @ yaw @ tf.make_transform(scale=1.08) @ \
        tf.translation_matrix(-centre)
    return off @ T_true
