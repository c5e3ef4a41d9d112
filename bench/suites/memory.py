"""Peak memory per million points (or poses) of each reader and command, each in its own process.

    PYTHONPATH=src python bench/suites/memory.py [--points 1000000] [--json bench/memory.json]

Inputs are written once from real data (the LiDAR scan of lidar_pair_koide_gicp tiled with offsets to the
requested size; the KITTI 00 ground truth resampled to 1,000,000 poses for eval --spline). Peak = the child
process's peak resident set size (VmHWM; ru_maxrss would carry the parent's over fork/exec) minus that of a
process that only imports mapfuse.

Commands whose input is not a cloud are normalised by what they consume instead (per image pair, per 1,000
laser scans, per 51 frames, per 30 keyframes): ``unit`` in each row says which. georef's reference is the
demo's 35k-point street map repeated with 1 cm jitter to the requested size (a size test: its accuracy is
measured in bench/suites/registration.py); stereo, vo, map and obstacles read the real images and logs of ../shared/data.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
DATA = REPO.parent / "shared" / "data"


def _peak_mb(code: str) -> tuple[float, float]:
    """(max RSS in MB, seconds) of a fresh interpreter running ``code``."""
    t0 = time.perf_counter()
    report = ("\nsys.stdout.flush()\nhwm = [ln for ln in open('/proc/self/status') if ln.startswith('VmHWM')][0]"
              "\nprint('VMHWM', hwm.split()[1])")
    code = code.replace("sys.exit(main(", "rc = (main(") + report
    proc = subprocess.run([sys.executable, "-c", "import sys\n" + code],
                          capture_output=True, text=True, env={"PYTHONPATH": str(REPO / "src"), "PATH": "/usr/bin"})
    if proc.returncode:
        raise RuntimeError(proc.stderr[-2000:])
    return int(proc.stdout.split("VMHWM")[-1].split()[0]) / 1024.0, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--json")
    ap.add_argument("--only", help="run only the cases whose name contains this text")
    ap.add_argument("--work", help="folder for the generated inputs (reused when they exist)")
    args = ap.parse_args()
    sys.path.insert(0, str(REPO / "src"))
    from mapfuse.core.cloud import PointCloud
    from mapfuse.core.trajectory import Trajectory
    from mapfuse.io import read_cloud, read_trajectory, write_cloud, write_trajectory

    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="mapfuse-mem-"))
    work.mkdir(parents=True, exist_ok=True)
    scan = read_cloud(DATA / "lidar_pair_koide_gicp/fast_gicp/251370668.pcd")
    reps = int(np.ceil(args.points / len(scan)))
    pts = np.vstack([scan.points + [200.0 * i, 0, 0] for i in range(reps)])[:args.points]
    cloud = PointCloud(pts, intensity=np.tile(scan.intensity, reps)[:args.points])
    files = {}
    for name, kw in (("c.ply", {}), ("c.pcd", {}), ("cc.pcd", {"pcd_mode": "binary_compressed"}), ("c.las", {}),
                     ("c.laz", {}), ("c.npy", {}), ("c.bin", {}), ("c.xyz", {})):
        if not (work / name).exists():
            write_cloud(work / name, cloud, **kw)
        files[name] = work / name
    gt = read_trajectory(DATA / "evo_trajectories/KITTI_00_gt.txt")
    t = np.linspace(0, len(gt) - 1, 1_000_000)
    pos = np.column_stack([np.interp(t, np.arange(len(gt)), gt.positions[:, k]) for k in range(3)])
    poses = np.tile(np.eye(4), (len(t), 1, 1))
    poses[:, :3, 3] = pos
    if not (work / "est.tum").exists():
        write_trajectory(work / "gt.tum", Trajectory(t * 0.1, poses))
        est = poses.copy()
        est[:, :3, 3] += 0.05
        write_trajectory(work / "est.tum", Trajectory(t * 0.1 + 0.001, est))
    (work / "voxel.yaml").write_text("filters:\n  - voxel: {size: 0.2}\n")

    # a reader is measured above `import mapfuse.io`, a command above `import mapfuse.cli.main` (which alone
    # imports far more: pydantic, the config tree); what a command imports lazily counts as its own
    bases = {"read": _peak_mb("import mapfuse.io")[0], "cli": _peak_mb("import mapfuse.io, mapfuse.cli.main")[0]}
    million = (args.points / 1e6, "million points")
    cases = {f"read {n}": (f"from mapfuse.io import read_cloud; read_cloud({str(p)!r})", million)
             for n, p in files.items()}

    def cli(argv: list[str]) -> str:
        return f"from mapfuse.cli.main import main; sys.exit(main({['-q', *argv]!r}))"

    out = work / "out"
    cases["filter voxel 0.2"] = (cli(["filter", str(files["c.ply"]), str(work / "f.ply"), "--config",
                                      str(work / "voxel.yaml")]), million)
    cases["register fine (voxel 0.5)"] = (cli(["register", str(files["c.ply"]), str(files["c.pcd"]), "--voxel",
                                               "0.5"]), million)
    cases["eval --spline (1e6 poses)"] = (cli(["eval", str(work / "gt.tum"), str(work / "est.tum"), "--spline"]),
                                          (1.0, "million poses"))
    cases["lod potree (from .npy)"] = (cli(["lod", str(files["c.npy"]), "-o", str(out / "lod"), "--overwrite"]),
                                       million)
    tiles = work / "tiles"
    if not tiles.exists():
        tiles.mkdir()
        (tiles / "c.las").symlink_to(files["c.las"])
    cases["index (one LAS tile)"] = (cli(["index", str(tiles), "-o", str(out / "index.json")]), million)
    georef_in = _georef_inputs(work, args.points)
    cases["georef (demo, reference repeated)"] = (cli([
        "georef", "--reference", str(georef_in["reference"]), "--moving", str(georef_in["moving"]),
        "--trajectory", str(georef_in["trajectory"]), "--ground-truth", str(georef_in["ground_truth"]),
        "--init", str(georef_in["init"]), "-o", str(out / "georef"), "--overwrite"]), million)
    kitti = DATA / "kitti_odometry_06_frames_pyslam"
    cases["stereo (KITTI 1241x376 pair)"] = (cli([
        "stereo", str(kitti / "kitti06-12.png"), str(kitti / "kitti06-12-R.png"), "--calib",
        str(kitti / "KITTI04-12.yaml"), "-o", str(out / "stereo.ply")]), (1.0, "image pair"))
    seq = DATA / "kitti_mono_2x51/KITTI_sequence_2"
    cases["vo (KITTI mono, 51 frames)"] = (cli(["vo", str(seq / "image_l"), "--calib", str(seq / "calib.txt"), "-o",
                                                str(out / "vo")]), (1.0, "51 frames"))
    cases["map (aces, 1000 scans)"] = (cli([
        "map", str(DATA / "laser2d_radish_freiburg_slam_eval/aces.clf.bz2"), "--max-scans", "1000",
        "--no-progress", "-o", str(out / "map"), "--overwrite"]), (1.0, "1000 scans"))
    euroc = DATA / "euroc_V1_01_micro/mav0"
    cases["obstacles (EuRoC, 30 keyframes)"] = (cli([
        "obstacles", "--left", str(euroc / "cam0/data/*.png"), "--right", str(euroc / "cam1/data/*.png"),
        "--calib", str(euroc / "cam0/sensor.yaml"), "--calib-right", str(euroc / "cam1/sensor.yaml"),
        "--poses", str(_euroc_poses(work)), "--stripe", "-0.5", "0.5", "--max-depth", "6", "-o",
        str(out / "obstacles"), "--overwrite"]), (1.0, "30 keyframes"))
    rows = {}
    for name, (code, (units, unit)) in cases.items():
        if args.only and args.only not in name:
            continue
        mb, s = _peak_mb(code)
        base = bases["read" if name.startswith("read ") else "cli"]
        rows[name] = {"peak_mb": round(mb, 1), "above_import_mb": round(mb - base, 1),
                      "per_unit_mb": round((mb - base) / units, 1), "unit": unit, "time_s": round(s, 2)}
        print(f"{name:36s} peak {mb:8.1f} MB  above import {mb - base:8.1f} MB  per {unit} "
              f"{(mb - base) / units:8.1f} MB  {s:6.2f} s", flush=True)
    load = Path("/proc/loadavg").read_text().split()[:3]
    print(f"import baselines {bases['read']:.1f} MB (mapfuse.io), {bases['cli']:.1f} MB (mapfuse.cli.main); "
          f"{args.points} points; load average {' '.join(load)}")
    if args.json:
        Path(args.json).write_text(json.dumps({"points": args.points, "baseline_mb": bases, "load": load,
                                               "rows": rows}, indent=2))


def _georef_inputs(work: Path, n_points: int) -> dict[str, Path]:
    """The demo scenario's inputs, its 35k-point reference repeated (1 cm jitter) to ``n_points``."""
    from mapfuse.core.cloud import PointCloud
    from mapfuse.io import write_cloud, write_trajectory
    from mapfuse.synthetic.demo import make_scenario

    d = work / "georef_in"
    paths = {"reference": d / "reference.ply", "moving": d / "drone_map.ply", "trajectory": d / "drone.tum",
             "ground_truth": d / "gt.tum", "init": d / "init.txt"}
    if all(p.exists() for p in paths.values()):
        return paths
    d.mkdir(parents=True, exist_ok=True)
    sc = make_scenario(7)
    ref = sc.reference_map.points
    big = np.resize(ref, (n_points, 3)) + np.random.default_rng(0).normal(scale=0.01, size=(n_points, 3))
    write_cloud(paths["reference"], PointCloud(big))
    write_cloud(paths["moving"], sc.moving_map)
    write_trajectory(paths["trajectory"], sc.moving_trajectory)
    write_trajectory(paths["ground_truth"], sc.ground_truth)
    np.savetxt(paths["init"], sc.init_guess)
    return paths


def _euroc_poses(work: Path) -> Path:
    """TUM poses T_world_cam0 of the 30 EuRoC micro frames (Vicon body poses x the camera extrinsic)."""
    from mapfuse.core.trajectory import Trajectory
    from mapfuse.eval import interpolate_poses
    from mapfuse.io import read_trajectory, write_trajectory
    from mapfuse.sensors.calibration import read_euroc_camera

    path = work / "euroc_cam0.tum"
    if path.exists():
        return path
    euroc = DATA / "euroc_V1_01_micro"
    _, T_B0 = read_euroc_camera(euroc / "mav0/cam0/sensor.yaml")
    stamps = np.array(sorted(int(p.stem) for p in (euroc / "mav0/cam0/data").glob("*.png"))) * 1e-9
    body, _ = interpolate_poses(read_trajectory(euroc / "V101_gt_evo.txt"), stamps)
    write_trajectory(path, Trajectory(stamps, body @ T_B0))
    return path


if __name__ == "__main__":
    main()
