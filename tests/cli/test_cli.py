"""The `mapfuse` command: register output, errors as one line with non-zero exits, nothing half-written."""

import json
import subprocess
import sys

import numpy as np
import pytest

from mapfuse.cli.main import main
from mapfuse.core import transforms as tf
from mapfuse.io import read_cloud


def test_register_cli_json(tmp_path, data_dir, capsys):
    d = data_dir / "lidar_pair_koide_gicp/small_gicp"
    T_gt = np.loadtxt(d / "T_target_source.txt")
    init = tf.translation_matrix([0.3, -0.2, 0.0]) @ T_gt @ tf.make_transform(tf.so3_exp([0, 0, np.radians(3)]))
    np.savetxt(tmp_path / "init.txt", init)
    out = tmp_path / "r.json"
    rc = main(["register", str(d / "source.ply"), str(d / "target.ply"), "--method", "gicp", "--init",
               str(tmp_path / "init.txt"), "--voxel", "0.25", "--max-distance", "1.0", "-o", str(out),
               "--output-cloud", str(tmp_path / "moved.ply")])
    assert rc == 0
    r = json.loads(out.read_text())
    for k in ("T_target_source", "scale", "rotation", "translation", "fitness", "inlier_rmse", "iterations",
              "converged", "time_s", "covariance"):
        assert k in r
    err = tf.transform_errors(np.array(r["T_target_source"]), T_gt)
    assert err["rotation_error_deg"] < 0.6 and err["translation_error"] < 0.03
    moved = read_cloud(tmp_path / "moved.ply")
    src = read_cloud(d / "source.ply")
    assert np.allclose(moved.points, tf.apply(np.array(r["T_target_source"]), src.points))
    assert "T_target_source" in capsys.readouterr().out


def test_register_cli_global_with_scale(tmp_path, data_dir):
    d = data_dir / "stanford_bunny_scans/data"
    src = read_cloud(d / "bun045.ply")
    P = tf.make_transform(tf.so3_exp([2.0, -1.0, 0.5]), [1.0, 2.0, 3.0], scale=4.0)
    from mapfuse.io import write_cloud

    write_cloud(tmp_path / "moved.ply", src.transformed(P))
    out = tmp_path / "g.json"
    rc = main(["register", str(tmp_path / "moved.ply"), str(d / "bun000.ply"), "--global", "--scale", "-o", str(out)])
    assert rc == 0
    r = json.loads(out.read_text())
    assert r["scale"] == pytest.approx(0.25, rel=0.01)
    assert r["trustworthy"] and r["global"]["consensus"] >= 6


@pytest.mark.parametrize("args, code, text", [
    (["register", "missing.ply", "missing2.ply"], 2, "no such file"),
    (["register", "a.abc", "b.ply"], 2, "unknown point cloud format"),
])
def test_cli_errors_are_one_line(tmp_path, args, code, text, capsys):
    rc = main(args + ["-o", str(tmp_path / "x.json")])
    assert rc == code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and text in err[0]
    assert not (tmp_path / "x.json").exists()


def test_register_non_overlapping_refuses(tmp_path, data_dir, capsys):
    d = data_dir / "stanford_bunny_scans/data"
    np.savetxt(tmp_path / "far.txt", tf.translation_matrix([3.0, 0, 0]))
    rc = main(["register", str(d / "bun045.ply"), str(d / "bun000.ply"), "--init", str(tmp_path / "far.txt"),
               "--voxel", "0.002", "--max-distance", "0.01", "-o", str(tmp_path / "x.json")])
    assert rc == 3
    assert "correspondences" in capsys.readouterr().err
    assert not (tmp_path / "x.json").exists()


def test_register_low_overlap_pair_with_viewpoints(tmp_path, data_dir):
    """top2 -> bun000 (8 % overlap), no guess: solved once the scanners' positions are given (without them
    every method in the benchmark fails on this pair)."""
    from conftest import bunny_gt

    d = data_dir / "stanford_bunny_scans/data"
    out = tmp_path / "r.json"
    rc = main(["register", str(d / "top2.ply"), str(d / "bun000.ply"), "--global",
               "--source-viewpoint", "0", "0", "1", "--target-viewpoint", "0", "0", "1", "-o", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    e = tf.transform_errors(np.array(res["T_target_source"]), bunny_gt(data_dir, "top2.ply", "bun000.ply"))
    assert e["rotation_error_deg"] < 1.0 and e["translation_error"] < 0.002 and e["scale_error"] < 0.01
    assert res["free_space_violation"] < 0.03


def test_register_degenerate_plane_refuses(tmp_path, data_dir, capsys):
    c = read_cloud(data_dir / "lidar_urban_las_pdal/4_6_crop.las")
    pts = c.points - c.points.mean(axis=0)
    pts[:, 2] = 0
    np.savetxt(tmp_path / "plane.xyz", pts)
    np.savetxt(tmp_path / "plane2.xyz", pts + [0.5, 0.2, 0])
    rc = main(["register", str(tmp_path / "plane2.xyz"), str(tmp_path / "plane.xyz"), "--method", "p2plane",
               "--voxel", "1", "--max-distance", "3", "-o", str(tmp_path / "x.json")])
    assert rc == 3
    assert "unconstrained" in capsys.readouterr().err
    assert not (tmp_path / "x.json").exists()


def test_console_script_help():
    r = subprocess.run([sys.executable, "-m", "mapfuse.cli.main", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "georef" in r.stdout and "register" in r.stdout


def test_demo_command(demo_output):
    # synthetic by design: the embedded demo needs no data (run once per session: tests/eval/test_reports.py
    # renders the same report.html in a browser)
    out, printed = demo_output
    m = json.loads((out / "metrics.json").read_text())
    assert m["trajectory"]["improvement"] >= 4
    assert "Uncorrected" in printed
