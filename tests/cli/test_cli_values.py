"""Every bad command line of issue 13 is refused before any work: exit 64 (usage), one stderr line that names
the flag, nothing written. Plus the CLI conventions: --version, --quiet, documented exit codes, help with
defaults and examples, internal errors as one line."""

import pytest

from mapfuse.cli.main import main

BUNNY = "stanford_bunny_scans/reconstruction/bun_zipper_res3.ply"
TRAJ = "evo_trajectories/freiburg1_xyz-rgbdslam_drift_short.txt"
KITTI_CALIB = "kitti_odometry_06_frames_pyslam/KITTI04-12.yaml"
ACES = "laser2d_radish_freiburg_slam_eval/aces.clf.bz2"
G2O = "laser2d_radish_freiburg_slam_eval/g2o/parking-garage.g2o"
MONO = "kitti_mono_2x51/KITTI_sequence_1"
LEFT, RIGHT = "kitti_odometry_06_frames_pyslam/kitti06-12.png", "kitti_odometry_06_frames_pyslam/kitti06-12-R.png"

CASES = [
    (["register", BUNNY, BUNNY, "--voxel", "nan"], "--voxel"),  # on main: ran, fitness 0.575 instead of 0.940
    (["register", BUNNY, BUNNY, "--max-distance", "1e300"], "--max-distance"),  # on main: OverflowError
    (["register", BUNNY, BUNNY, "--max-iterations", "0"], "--max-iterations"),
    (["register", BUNNY, BUNNY, "--source-viewpoint", "0", "inf", "0"], "--source-viewpoint"),
    (["eval", TRAJ, TRAJ, "--rpe-delta", "nan"], "--rpe-delta"),
    (["eval", TRAJ, TRAJ, "--rpe-delta", "0"], "--rpe-delta"),  # on main: silently ignored
    (["eval", TRAJ, TRAJ, "--max-dt", "-1"], "--max-dt"),
    (["stereo", LEFT, RIGHT, "--calib", KITTI_CALIB, "-o", "{tmp}/c.ply", "--max-depth", "nan"], "--max-depth"),
    (["stereo", LEFT, RIGHT, "--calib", KITTI_CALIB, "-o", "{tmp}/c.ply", "--block-size", "0"], "--block-size"),
    (["stereo", LEFT, RIGHT, "--calib", KITTI_CALIB, "-o", "{tmp}/c.ply", "--uniqueness", "-5"], "--uniqueness"),
    (["calibrate", "--left", "x*", "--right", "y*", "--square", "0", "-o", "{tmp}/c.yaml"], "--square"),
    (["calibrate", "--left", "x*", "--right", "y*", "--pattern", "0", "0", "-o", "{tmp}/c.yaml"], "--pattern"),
    (["demo", "--seed", "-1"], "--seed"),
    (["georef", "--reference", BUNNY, "--moving", BUNNY, "--trajectory", TRAJ, "--units-per-metre", "nan",
      "-o", "{tmp}/out"], "--units-per-metre"),  # on main: 11 outputs with NaN metrics, then a failure
    (["register", BUNNY, BUNNY, "--pyramid", "1_0"], "--pyramid"),
    # issue 26: 0 / -1 were falsy or unchecked and ran on everything
    (["map", ACES, "-o", "{tmp}/out", "--max-scans", "0"], "--max-scans"),
    (["localize", "--map", BUNNY, ACES, "--max-scans", "0", "-o", "{tmp}/out"], "--max-scans"),
    (["localize", "--map", BUNNY, ACES, "--initial", "0", "0", "0", "--search-radius", "-1", "-o", "{tmp}/out"],
     "--search-radius"),
    (["vo", MONO + "/image_l", "--calib", MONO + "/calib.txt", "--max-frames", "-1", "-o", "{tmp}/out"],
     "--max-frames"),
    (["vo", MONO + "/image_l", "--calib", MONO + "/calib.txt", "--fps", "0", "-o", "{tmp}/out"], "--fps"),
    (["posegraph", G2O, "-o", "{tmp}/o.g2o", "--max-iterations", "-1"], "--max-iterations"),
    (["posegraph", G2O, "-o", "{tmp}/o.g2o", "--robust", "cauchy", "--robust-scale", "-1"], "--robust-scale"),
]


@pytest.mark.parametrize("argv,flag", CASES, ids=[f"{c[0][0]} {c[1]}" for c in CASES])
def test_bad_values_exit_64_with_one_line_naming_the_flag(argv, flag, data_dir, tmp_path, capsys):
    argv = [str(data_dir / a) if (data_dir / a).exists() and "/" in a else a.replace("{tmp}", str(tmp_path))
            for a in argv]
    assert main(argv) == 64
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and flag in err[0], err
    assert list(tmp_path.iterdir()) == []


def test_version_quiet_help_and_exit_codes(data_dir, tmp_path, capsys):
    from mapfuse import __version__

    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"mapfuse {__version__}"
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "exit codes: 0 ok, 1 internal error, 2 bad input" in out and "64 usage" in out and "--quiet" in out
    assert main(["register", "--help"]) == 0
    out = capsys.readouterr().out
    assert "examples:" in out and "(default: gicp)" in out
    assert main(["--frobnicate"]) == 64
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    src = str(data_dir / BUNNY)
    (tmp_path / "f.yaml").write_text("filters:\n  - voxel: {size: 0.004}\n")
    assert main(["-q", "filter", src, str(tmp_path / "o.ply"), "--config", str(tmp_path / "f.yaml")]) == 0
    cap = capsys.readouterr()
    assert cap.err == "" and "points written" in cap.out  # results stay on stdout, progress is silenced


def test_internal_errors_are_one_line_with_exit_1(monkeypatch, data_dir, tmp_path, capsys):
    import mapfuse.io

    def broken(*a, **k):
        raise ZeroDivisionError("simulated bug")

    monkeypatch.setattr(mapfuse.io, "read_cloud", broken)  # the command imports it when it runs
    (tmp_path / "f.yaml").write_text("filters:\n  - voxel: {size: 0.004}\n")
    rc = main(["filter", str(data_dir / BUNNY), str(tmp_path / "o.ply"), "--config", str(tmp_path / "f.yaml")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and "internal error: ZeroDivisionError" in err[0]


def test_help_shows_defaults_of_zero(capsys):
    """0 == False in Python: a membership test against (None, False) hid every default of 0 or 0.0."""
    import argparse

    from mapfuse.cli.common import CliParser

    p = CliParser(prog="x")
    p.add_argument("--radius", type=float, default=0.0, help="search radius")
    p.add_argument("--count", type=int, default=0, help="how many")
    p.add_argument("--flag", action="store_true", help="a switch")
    p.add_argument("--name", help="no default")
    p.add_argument("--hidden", default=argparse.SUPPRESS, help="suppressed")
    text = p.format_help()
    assert "search radius (default: 0.0)" in text and "how many (default: 0)" in text
    assert "a switch (default" not in text and "no default (default" not in text and "suppressed (default" not in text
    assert main(["localize", "--help"]) == 0
    assert "(default: 0.0)" in capsys.readouterr().out  # --search-radius


def test_values_checked_after_parsing_are_refused_before_any_work(data_dir, tmp_path, capsys):
    """`obstacles --resolution 1e9` wrote 0 tiles; `stereo --disparity-out d.xyz` failed after the cloud was
    written: both are one line, exit 2, nothing written."""
    left, right, calib = (str(data_dir / p) for p in (LEFT, RIGHT, KITTI_CALIB))
    assert main(["obstacles", "--left", left, "--right", right, "--calib", calib, "--resolution", "1e9",
                 "-o", str(tmp_path / "obst")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "resolution" in err[0] and "1000" in err[0], err
    assert main(["stereo", left, right, "--calib", calib, "-o", str(tmp_path / "c.ply"),
                 "--disparity-out", str(tmp_path / "d.xyz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--disparity-out" in err[0] and "d.xyz" in err[0], err
    assert list(tmp_path.iterdir()) == []
