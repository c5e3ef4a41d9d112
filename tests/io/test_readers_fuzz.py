"""Property tests (Hypothesis) over every reader: random truncations, byte flips, deletions and header edits
of the real files in ../shared/data (or of small files written from them where the data has no file of that
format) raise nothing but mapfuse's typed errors, within a deadline, allocating a bounded multiple of the
file size. The LAZ and E57 runs are in a subprocess under an address-space limit: a native decoder abort
would otherwise end the whole test session instead of failing one test."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from bag_writer import write_bag
from fuzzing import run_property

from mapfuse.io import read_cloud, read_trajectory, read_transform, write_cloud
from mapfuse.io.safe_yaml import load_yaml_file
from mapfuse.sensors.calibration import read_calibration

EXAMPLES = 20


def _header_len(path: Path, marker: bytes) -> int:
    raw = path.read_bytes()[:1 << 16]
    return raw.index(marker) + raw[raw.index(marker):].index(b"\n") + 1


@pytest.fixture(scope="session")
def seeds(tmp_path_factory, data_dir):
    """name -> (reader, file, header length, text header?)."""
    d = tmp_path_factory.mktemp("fuzz_seeds")
    lidar = read_cloud(data_dir / "lidar_pair_koide_gicp/fast_gicp/251370668.pcd")
    small = lidar.select(np.arange(0, len(lidar), 60))  # ~1,150 real points for the derived formats
    for name, kw in (("a.pcd", {"binary": False}), ("c.pcd", {"pcd_mode": "binary_compressed"}), ("c.npy", {}),
                     ("c.bin", {}), ("c.xyz", {})):
        write_cloud(d / name, small, **kw)
    write_cloud(d / "m.laz", read_cloud(data_dir / "lidar_urban_las_pdal/mvk-thin.las"))
    write_cloud(d / "c.e57", small)
    traj_short = read_trajectory(data_dir / "evo_trajectories/freiburg1_xyz-rgbdslam_drift_short.txt")
    write_bag(d / "r.bag", "ros1", [(100.0, small)], traj_short)
    for comp in ("bz2", "lz4"):  # compressed chunks: the bounded decoders see the mutations
        write_bag(d / f"r_{comp}.bag", "ros1", [(100.0, small)], traj_short, comp)
    for kind, comp in (("mcap", "storage"), ("sqlite3", None)):  # ROS 2 folders: their one storage file mutates
        write_bag(d / f"r2_{kind}", kind, [(100.0, small)], traj_short, comp)
    traj = data_dir / "evo_trajectories"
    (d / "k.kitti").write_text("".join((traj / "KITTI_00_gt.txt").read_text().splitlines(True)[:100]))
    (d / "e.csv").write_text("".join((traj / "V102_groundtruth.csv").read_text().splitlines(True)[:200]))
    ply_bin = data_dir / "lidar_pair_koide_gicp/small_gicp/source.ply"
    ply_asc = data_dir / "stanford_bunny_scans/reconstruction/bun_zipper_res4.ply"
    pcd_bin = data_dir / "lidar_pair_koide_gicp/fast_gicp/251370668.pcd"
    return {
        "ply_binary": (read_cloud, ply_bin, _header_len(ply_bin, b"end_header"), True),
        "ply_ascii": (read_cloud, ply_asc, _header_len(ply_asc, b"end_header"), True),
        "pcd_binary": (read_cloud, pcd_bin, _header_len(pcd_bin, b"DATA"), True),
        "pcd_ascii": (read_cloud, d / "a.pcd", _header_len(d / "a.pcd", b"DATA"), True),
        "pcd_binary_compressed": (read_cloud, d / "c.pcd", _header_len(d / "c.pcd", b"DATA") + 8, True),
        "npy": (read_cloud, d / "c.npy", 128, False),
        "las": (read_cloud, data_dir / "lidar_urban_las_pdal/mvk-thin.las", 400, False),
        "kitti_bin": (read_cloud, d / "c.bin", 0, False),
        "xyz": (read_cloud, d / "c.xyz", 0, False),
        "tum": (read_trajectory, traj / "freiburg1_xyz-rgbdslam_drift_short.txt", 0, False),
        "kitti_poses": (read_trajectory, d / "k.kitti", 0, False),
        "euroc_csv": (read_trajectory, d / "e.csv", 0, False),
        "transform": (read_transform, data_dir / "lidar_pair_koide_gicp/small_gicp/T_target_source.txt", 0, False),
        "yaml": (load_yaml_file, data_dir / "kitti_odometry_06_frames_pyslam/KITTI04-12.yaml", 0, False),
        "calibration": (read_calibration, data_dir / "kitti_odometry_06_frames_pyslam/KITTI04-12.yaml", 0, False),
        "laz": (read_cloud, d / "m.laz", 400, False),
        "e57": (read_cloud, d / "c.e57", 0, False),
        "ros1_bag": (read_cloud, d / "r.bag", 0, False),
        "ros1_bag_poses": (read_trajectory, d / "r.bag", 0, False),
        "ros1_bag_bz2": (read_cloud, d / "r_bz2.bag", 0, False),
        "ros1_bag_lz4": (read_trajectory, d / "r_lz4.bag", 0, False),
        "ros2_mcap": _ros2_seed(read_cloud, d / "r2_mcap"),
        "ros2_sqlite3": _ros2_seed(read_trajectory, d / "r2_sqlite3"),
    }


def _ros2_seed(reader, folder: Path):
    """A ROS 2 bag is a folder (metadata.yaml + one storage file): the storage file is mutated and read back
    inside a copy of the folder."""
    (storage,) = [p for p in folder.iterdir() if p.name != "metadata.yaml"]
    meta = (folder / "metadata.yaml").read_bytes()

    def read_folder(mutated: Path):
        bag = mutated.parent / "bag2"
        bag.mkdir(exist_ok=True)
        (bag / "metadata.yaml").write_bytes(meta)
        shutil.copyfile(mutated, bag / storage.name)
        return reader(bag)

    reader(folder)  # the unmutated bag reads
    return read_folder, storage, 0, False


@pytest.mark.parametrize("name", ["ply_binary", "ply_ascii", "pcd_binary", "pcd_ascii", "pcd_binary_compressed",
                                  "npy", "las", "kitti_bin", "xyz", "tum", "kitti_poses", "euroc_csv", "transform",
                                  "yaml", "calibration", "ros1_bag", "ros1_bag_poses",
                                  "ros1_bag_bz2", "ros1_bag_lz4", "ros2_mcap", "ros2_sqlite3"])
def test_reader_survives_mutations(seeds, tmp_path, name):
    reader, seed, header_len, text_header = seeds[name]
    assert reader(seed) is not None  # the unmutated file reads
    run_property(reader, seed, tmp_path, header_len, text_header, EXAMPLES)


@pytest.mark.parametrize("name", ["laz", "e57"])
def test_native_reader_survives_mutations_in_a_memory_capped_process(seeds, tmp_path, name):
    """LASzip (Rust) and libE57Format (C++) decode in native code: run them where an abort fails one test."""
    _, seed, header_len, _ = seeds[name]
    here = Path(__file__).parent
    code = ("import resource; resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))\n"
            "from pathlib import Path; from fuzzing import run_property; from mapfuse.io import read_cloud\n"
            f"run_property(read_cloud, Path({str(seed)!r}), Path({str(tmp_path)!r}), {header_len}, False, {EXAMPLES})")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(here.parent / "src"), str(here)]))
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env)
    assert run.returncode == 0, (run.stdout + run.stderr)[-3000:]
