"""Fleet test cases built from real data: the urban airborne LiDAR tile (lidar_urban_las_pdal/4_6_crop.las)
cut into 4 LAS tiles as the reference survey, and metric drone maps cut from it with random rigid motions
and drifting trajectories (as tests/jobs/test_georef.py builds its cases)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.trajectory import Trajectory
from mapfuse.io import read_cloud, write_cloud, write_trajectory
from mapfuse.io.transforms import write_transform
from mapfuse.synthetic.simulate import drifting, look_rotation, monocular_map, random_similarity

URBAN = "lidar_urban_las_pdal/4_6_crop.las"


def cut_tiles(data_dir: Path, folder: Path, nx: int = 2, ny: int = 2) -> list[Path]:
    """The real tile cut into nx x ny LAS tiles that keep its header (CRS, scales, offsets)."""
    import laspy

    las = laspy.read(str(data_dir / URBAN))
    x, y = np.asarray(las.x), np.asarray(las.y)
    ex = np.linspace(x.min(), x.max(), nx + 1)
    ey = np.linspace(y.min(), y.max(), ny + 1)
    ix = np.clip(np.searchsorted(ex, x, side="right") - 1, 0, nx - 1)
    iy = np.clip(np.searchsorted(ey, y, side="right") - 1, 0, ny - 1)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for i in range(nx):
        for j in range(ny):
            part = laspy.LasData(las.header)
            part.points = las.points[(ix == i) & (iy == j)].copy()
            part.update_header()
            p = folder / f"tile_{i}_{j}.las"
            part.write(str(p))
            out.append(p)
    return out


def drone_job(reference, seed: int, folder: Path, with_init: bool, points: int = 3000) -> dict:
    """A drone flight 60 ft above a random spot of the tile: its metric map in its own frame, its drifting
    trajectory, the ground truth, and (optionally) a rough fix a few degrees and feet off."""
    rng = np.random.default_rng(seed)
    c0 = reference.points.mean(axis=0)
    c = c0 + np.r_[rng.uniform(-40, 40, 2), 0]
    n = 60
    path = np.column_stack([np.linspace(-30, 30, n) + c[0], 15 * np.sin(np.linspace(0, 3, n)) + c[1],
                            np.full(n, c0[2] + 60)])
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = look_rotation(np.array([0, 0, -1.0]), np.array([0, 1.0, 0]))
    poses[:, :3, 3] = path
    gt = Trajectory(np.arange(n) * 0.5, poses)
    near = reference.select(np.linalg.norm(reference.points[:, :2] - c[:2], axis=1) < 60)
    T_slam_world = tf.invert(random_similarity(rng, np.pi, 0, (1, 1)) @ tf.translation_matrix(-(c + [0, 0, 60])))
    moving = monocular_map(near, T_slam_world, points, 0.05, 0.0, rng)
    est = drifting(gt, 0.02, rng).transformed(T_slam_world)
    folder.mkdir(parents=True, exist_ok=True)
    write_cloud(folder / "map.ply", moving)
    write_trajectory(folder / "traj.tum", est)
    write_trajectory(folder / "gt.tum", gt)
    job = {"name": folder.name, "moving": f"{folder.name}/map.ply", "trajectory": f"{folder.name}/traj.tum",
           "ground_truth": f"{folder.name}/gt.tum"}
    if with_init:
        # a few degrees about the flight's centre and a few feet off, in the survey frame
        off = tf.make_transform(tf.so3_exp(rng.normal(size=3) * 0.03), rng.normal(size=3) * 2.0)
        rough = tf.translation_matrix(c) @ off @ tf.translation_matrix(-c) @ tf.invert(T_slam_world)
        write_transform(folder / "init.txt", rough)
        job["init"] = f"{folder.name}/init.txt"
    return job


def read_urban(data_dir: Path):
    return read_cloud(data_dir / URBAN)


def bunny_vertices(path: Path) -> np.ndarray:
    """The vertices of a Stanford range-scan PLY (ASCII). read_cloud parses its 204,800-row range_grid too,
    about 8 s per scan on this machine; the fusion tests need the points only."""
    with open(path) as fh:
        n, skip = None, 0
        for line in fh:
            skip += 1
            if line.startswith("element vertex"):
                n = int(line.split()[2])
            if line.strip() == "end_header":
                break
    return np.loadtxt(path, skiprows=skip, max_rows=n, usecols=(0, 1, 2))


def local_cluster():
    """A local Dask cluster of 2 worker processes with a small memory limit each (no external service)."""
    from mapfuse.distributed.cluster import ClusterConfig, dask_client

    return dask_client(ClusterConfig(workers=2, memory_limit="1.5GiB"))
