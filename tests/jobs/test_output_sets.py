"""Output sets and geo outputs on the real LiDAR tiles of lidar_urban_las_pdal: georef reads the CRS of the
reference LAS (mvk-thin: metres; 4_6_crop: US survey feet), reports metres without --units-per-metre, writes
LAS maps carrying that CRS and grid and a WGS 84 trajectory inside the tile; a killed run leaves the earlier
complete set or the new one, never a mix; output paths are checked before the work starts.

The moving robot is built from the tile itself (a crop seen in a rotated, metric local frame) with a
synthetic straight-ish flight over it: the data has no second survey of these tiles."""

import json
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mapfuse.cli.main import main
from mapfuse.core import transforms as tf
from mapfuse.core.trajectory import Trajectory
from mapfuse.io import read_cloud, write_cloud, write_trajectory
from mapfuse.io.outputs import MANIFEST, verify_manifest
from mapfuse.io.transforms import write_transform

REPO = Path(__file__).resolve().parents[2]
PERTURBATION_M = np.array([0.5, -0.3, 0.2])  # the initial guess is this far off, in metres (moving frame)
FAST = "global_config:\n  max_points: 1500\n  scale_hypotheses: 3\n  verify_candidates: 2\n"


def _make_case(folder: Path, tile: Path, units_per_metre: float, crop: float) -> list[str]:
    ref = read_cloud(tile)
    c = ref.points.mean(axis=0)
    T = tf.make_transform(tf.so3_exp(np.array([0, 0, 0.35])), c, scale=units_per_metre)  # metres -> tile units
    near = ref.select(np.linalg.norm(ref.points[:, :2] - c[:2], axis=1) < np.ptp(ref.points[:, 0]) * crop)
    moving = near.transformed(tf.invert(T))
    n = 60
    s = np.linspace(-1, 1, n)
    ext = np.ptp(moving.points[:, 0]) * 0.3
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, 3] = np.column_stack([s * ext, 0.3 * ext * np.sin(2 * s), np.full(n, 30.0)])
    traj = Trajectory(np.arange(n) * 0.5, poses)
    folder.mkdir(parents=True, exist_ok=True)
    write_cloud(folder / "moving.ply", moving)
    write_trajectory(folder / "traj.tum", traj)
    write_trajectory(folder / "gt.tum", traj.transformed(T))
    write_transform(folder / "init.txt", T @ tf.make_transform(tf.so3_exp(np.array([0, 0, 0.01])), PERTURBATION_M))
    (folder / "fast.yaml").write_text(FAST)
    return ["georef", "--reference", str(tile), "--moving", str(folder / "moving.ply"), "--trajectory",
            str(folder / "traj.tum"), "--ground-truth", str(folder / "gt.tum"), "--init", str(folder / "init.txt"),
            "--config", str(folder / "fast.yaml")]


@pytest.fixture(scope="module")
def runs(tmp_path_factory, data_dir):
    """tile name -> (argv without -o, output folder of one complete run)."""
    base = tmp_path_factory.mktemp("georef_crs")
    out = {}
    for name, upm, crop in (("mvk-thin", 1.0, 2.0), ("4_6_crop", 1200 / 3937, 0.35)):
        argv = _make_case(base / name, data_dir / f"lidar_urban_las_pdal/{name}.las", 1 / upm, crop)
        assert main(argv + ["-o", str(base / name / "res")]) == 0
        out[name] = (argv, base / name / "res")
    return out


@pytest.mark.parametrize("name,unit", [("mvk-thin", "metre"), ("4_6_crop", "US survey foot")])
def test_georef_carries_the_reference_crs(runs, data_dir, name, unit):
    import laspy
    import pyproj

    argv, res = runs[name]
    tile = data_dir / f"lidar_urban_las_pdal/{name}.las"
    ref_header = laspy.open(str(tile)).header
    ref_crs = ref_header.parse_crs()
    m = json.loads((res / "metrics.json").read_text())
    assert m["crs"]["unit"] == unit and m["crs"]["name"] == ref_crs.name
    assert m["units_per_metre"] == pytest.approx(1.0 if unit == "metre" else 3937 / 1200, rel=1e-9)
    unc, cor = m["trajectory"]["uncorrected"], m["trajectory"]["corrected"]
    assert cor["rmse_m"] < unc["rmse_m"] / 5
    if name == "4_6_crop":  # a 0.62 m guess error must read 0.62 m, not 2.04 (feet)
        assert unc["rmse_m"] == pytest.approx(0.62, abs=0.06)
    for las_name in ("moving_georeferenced.las", "fused_map.las"):
        las = laspy.read(str(res / las_name))
        assert las.header.parse_crs().equals(ref_crs)
        assert np.allclose(las.header.scales, ref_header.scales) and np.allclose(las.header.offsets, ref_header.offsets)
    fused = read_cloud(res / "fused_map.las")
    assert len(fused) == len(read_cloud(tile)) + len(read_cloud(Path(argv[4])))
    # the trajectory in WGS 84 lies inside the tile's WGS 84 bounds
    pts = read_cloud(tile).points
    to_wgs = pyproj.Transformer.from_crs(ref_crs, "EPSG:4326", always_xy=True)
    corners = np.array([[x, y] for x in (pts[:, 0].min(), pts[:, 0].max()) for y in (pts[:, 1].min(), pts[:, 1].max())])
    lon, lat = to_wgs.transform(corners[:, 0], corners[:, 1])
    coords = np.array(json.loads((res / "trajectory_georeferenced.geojson").read_text())
                      ["features"][0]["geometry"]["coordinates"])
    assert len(coords) == 60
    assert np.all((coords[:, 0] > min(lon)) & (coords[:, 0] < max(lon)) & (coords[:, 1] > min(lat))
                  & (coords[:, 1] < max(lat)))
    table = np.loadtxt(res / "trajectory_georeferenced_wgs84.csv", delimiter=",", skiprows=1)
    assert np.allclose(table[:, 1:3], coords[:, [1, 0]], atol=1e-8)
    page = (res / "report.html").read_text()
    assert page.index("Trusted") < page.index("<h2>") and "corrected RMSE" in page.split("<h2>")[0]
    assert not re.search(r"\d\.\d{8,}", page)  # rounded (on main: 0.08336824853369917)
    assert f"{m['trajectory']['corrected']['rmse_m']:.4g} m" in page and ref_crs.name in page


def test_output_set_manifest_and_modes(runs):
    _, res = runs["mvk-thin"]
    manifest = verify_manifest(res)
    assert manifest["command"] and {f["name"] for f in manifest["files"]} >= {"metrics.json", "report.html"}
    mode = 0o666 & ~_umask()
    for p in res.iterdir():
        assert p.stat().st_mode & 0o777 == mode, p.name
    assert not [p for p in res.parent.iterdir() if ".mapfuse-" in p.name]


def _umask() -> int:
    m = os.umask(0o022)
    os.umask(m)
    return m


def test_output_paths_checked_before_work(runs, tmp_path, capsys):
    argv, res = runs["mvk-thin"]
    (tmp_path / "file").write_text("x")
    before = (res / MANIFEST).read_text()
    cases = [(["-o", str(tmp_path / "file")], "is a file"),
             (["-o", str(res)], "--overwrite"),
             (["-o", str(Path(argv[4]).parent)], "holds the input"),
             (["-o", str(tmp_path), "--overwrite"], "not a mapfuse output set")]  # never replaced
    for extra, message in cases:
        assert main(argv + extra) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err  # no status line: refused before reading anything
    assert (res / MANIFEST).read_text() == before


def test_killed_georef_leaves_a_complete_set_and_no_temporary_folder(runs):
    """SIGKILL at random moments (some timed from the start, some after the temporary folder appears, i.e.
    while files are written or swapped): the folder holds the earlier complete set or the new one."""
    argv, res = runs["mvk-thin"]
    rng = random.Random(13)
    cmd = [sys.executable, "-m", "mapfuse.cli.main"] + argv + ["-o", str(res), "--overwrite"]
    env = dict(os.environ, PYTHONPATH=str(REPO / "src"))
    created = {json.loads((res / MANIFEST).read_text())["created_utc"]}
    for trial in range(4):
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        if trial < 2:
            time.sleep(rng.uniform(0.5, 4.0))
        else:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and proc.poll() is None and \
                    not any(".mapfuse-tmp-" in p.name for p in res.parent.iterdir()):
                time.sleep(0.005)
            time.sleep(rng.uniform(0.0, 0.4))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        manifest = verify_manifest(res)  # raises on a mix or a partial set
        created.add(manifest["created_utc"])
    assert main(argv + ["-o", str(res), "--overwrite"]) == 0
    verify_manifest(res)
    assert not [p for p in res.parent.iterdir() if ".mapfuse-" in p.name]


def test_single_file_outputs_refuse_inputs_and_get_0644(tmp_path, data_dir, capsys):
    src = tmp_path / "s.ply"
    write_cloud(src, read_cloud(data_dir / "stanford_bunny_scans/reconstruction/bun_zipper_res3.ply"))
    (tmp_path / "f.yaml").write_text("filters:\n  - voxel: {size: 0.005}\n")
    assert main(["filter", str(src), str(src), "--config", str(tmp_path / "f.yaml")]) == 2
    assert "is also an input" in capsys.readouterr().err
    rc = main(["register", str(src), str(src), "--output-cloud", str(src)])
    assert rc == 2 and "is also an input" in capsys.readouterr().err
    assert main(["filter", str(src), str(tmp_path / "o.ply"), "--config", str(tmp_path / "f.yaml")]) == 0
    assert (tmp_path / "o.ply").stat().st_mode & 0o777 == 0o666 & ~_umask()


def test_stale_temporary_folders_of_dead_runs_are_removed(tmp_path):
    from mapfuse.io.outputs import OutputSet

    target = tmp_path / "out"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = tmp_path / f".out.mapfuse-tmp-{int(dead.stdout)}-abcd"
    stale.mkdir()
    (stale / "metrics.json").write_text("{}")
    with OutputSet(target) as folder:
        (folder / "a.txt").write_text("a")
    assert not stale.exists() and verify_manifest(target)["files"][0]["name"] == "a.txt"
    with pytest.raises(RuntimeError):
        with OutputSet(target, overwrite=True) as folder:
            (folder / "b.txt").write_text("b")
            raise RuntimeError("killed mid-way")
    assert {p.name for p in target.iterdir()} == {"a.txt", MANIFEST}
    assert [p.name for p in tmp_path.iterdir()] == ["out"]
    # single files (atomic_path): a killed writer's temporary file goes with the next write of that file
    from mapfuse.io.atomic import write_text

    left = tmp_path / f".r.json.pid{int(dead.stdout)}.x1y2.tmp.json"
    left.write_text("{")
    write_text(tmp_path / "r.json", "{}")
    assert not left.exists() and (tmp_path / "r.json").read_text() == "{}"


def test_crs_flag_for_formats_without_one(tmp_path, data_dir):
    """--crs gives a PLY reference its CRS and units; a --crs that contradicts a LAS's own CRS is refused."""
    from mapfuse.core.errors import InputError
    from mapfuse.jobs.geo_outputs import resolve_geo

    tile = data_dir / "lidar_urban_las_pdal/4_6_crop.las"
    write_cloud(tmp_path / "ref.ply", read_cloud(tile))
    assert resolve_geo(tmp_path / "ref.ply", None) is None
    geo = resolve_geo(tmp_path / "ref.ply", "EPSG:2903")  # NAD83(HARN) / New Mexico Central (ftUS)
    assert geo.units_per_metre == pytest.approx(3937 / 1200) and geo.describe()["epsg"] == 2903
    assert resolve_geo(tile, None).crs.equals(geo.crs)
    with pytest.raises(InputError, match="differs from the CRS"):
        resolve_geo(tile, "EPSG:32613")
    with pytest.raises(InputError, match="not projected"):
        resolve_geo(tmp_path / "ref.ply", "EPSG:4326")
    with pytest.raises(InputError, match="not a CRS"):
        resolve_geo(tmp_path / "ref.ply", "EPSG:nope")
    # a LAS written from a --crs CRS stores it as WKT (LAS 1.4) and reads back as the same CRS
    from mapfuse.io.las import LasGeoInfo, read_las_geo

    write_cloud(tmp_path / "wkt.las", read_cloud(tile), geo=LasGeoInfo(geo.crs, np.full(3, 0.01), np.zeros(3)))
    back = read_las_geo(tmp_path / "wkt.las")
    assert back.crs.equals(geo.crs) and [type(v).__name__ for v in back.crs_vlrs] == ["WktCoordinateSystemVlr"]
    assert np.allclose(read_cloud(tmp_path / "wkt.las").points, read_cloud(tile).points, atol=0.006)


def test_spline_distance_memory_is_bounded(data_dir):
    """On main eval --spline expanded (poses x window x 3): 1e6 poses asked for 9 GB. 100,000 poses resampled
    from the real KITTI 00 ground truth would need 0.96 GB that way; chunked, the peak stays near 0.2 GB."""
    import tracemalloc

    from mapfuse.eval import spline_distance
    from mapfuse.io import read_trajectory

    gt = read_trajectory(data_dir / "evo_trajectories/KITTI_00_gt.txt")
    t = np.linspace(0, len(gt) - 1, 100_000)
    poses = np.tile(np.eye(4), (len(t), 1, 1))
    poses[:, :3, 3] = np.column_stack([np.interp(t, np.arange(len(gt)), gt.positions[:, k]) for k in range(3)])
    ref = Trajectory(t * 0.1, poses)
    shifted = poses.copy()
    shifted[:, :3, 3] += 0.05
    est = Trajectory(t * 0.1 + 0.002, shifted)
    tracemalloc.start()
    try:
        d = spline_distance(ref, est)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 400e6, peak
    assert d["evaluated"] > 99_000 and d["distance"]["rmse_m"] == pytest.approx(np.sqrt(3) * 0.05, rel=0.2)


def test_eval_interrupted_mid_write_keeps_the_earlier_set(tmp_path, data_dir, monkeypatch, capsys):
    """On main a killed eval left metrics.json without its plots; here an interrupt while the figures are
    drawn leaves the earlier complete set and no temporary folder."""
    import mapfuse.eval.plots as plots

    d = data_dir / "evo_trajectories"
    argv = ["eval", str(d / "freiburg1_xyz-groundtruth.txt"), str(d / "freiburg1_xyz-rgbdslam_drift_short.txt"),
            "-o", str(tmp_path / "ev")]
    assert main(argv) == 0
    first = verify_manifest(tmp_path / "ev")

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(plots, "box_plot", interrupted)
    assert main(argv + ["--overwrite"]) == 130
    assert verify_manifest(tmp_path / "ev") == first
    assert [p.name for p in tmp_path.iterdir()] == ["ev"]
    capsys.readouterr()
