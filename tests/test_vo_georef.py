"""Images -> VO -> georef. The drone's camera images are SYNTHETIC (the embedded street rendered by
mapfuse.render; no real drone video with a matching geo-referenced map exists in ../shared/data):
`mapfuse demo --from-images` end to end, then `mapfuse georef --moving-images` on the images it saved."""

from __future__ import annotations

import json

import pytest

from mapfuse.cli.main import main
from mapfuse.errors import InputError


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo_images")
    rc = main(["demo", "--from-images", "--frames", "40", "--save-inputs", "-o", str(out)])
    assert rc == 0
    return out


def test_demo_from_images_improves_the_trajectory(demo_run):
    m = json.loads((demo_run / "metrics.json").read_text())
    t = m["trajectory"]
    assert t["corrected"]["matched_poses"] == 40
    assert t["corrected"]["rmse_m"] < 0.3  # measured 0.15 m (40 frames) against 1.7 m at the rough guess
    assert t["improvement"] > 4
    vo = json.loads((demo_run / "vo/metrics.json").read_text())
    assert vo["posed_frames"] == 40 and vo["map_points"] > 500
    assert len(list((demo_run / "inputs/images").glob("*.png"))) == 40
    from mapfuse.io.outputs import verify_manifest

    names = {f["name"] for f in verify_manifest(demo_run)["files"]}  # VO folder and inputs in the one set
    assert {"vo/trajectory.tum", "vo/map.ply", "inputs/calib.yaml"} <= names


def test_georef_from_moving_images(demo_run, tmp_path, capsys):
    inp = demo_run / "inputs"
    out = tmp_path / "g"
    rc = main(["georef", "--reference", str(inp / "reference_map.ply"), "--moving-images", str(inp / "images"),
               "--calib", str(inp / "calib.yaml"), "--ground-truth", str(inp / "drone_ground_truth.tum"),
               "--init", str(inp / "init_guess.txt"), "-o", str(out)])
    assert rc == 0
    assert "improvement (RMSE)" in capsys.readouterr().out
    m = json.loads((out / "metrics.json").read_text())
    assert m["trajectory"]["corrected"]["rmse_m"] < 0.3
    assert (out / "vo/trajectory.tum").is_file() and (out / "vo/map.ply").is_file()


def test_georef_moving_images_needs_a_calibration(demo_run, tmp_path, capsys):
    inp = demo_run / "inputs"
    rc = main(["georef", "--reference", str(inp / "reference_map.ply"), "--moving-images", str(inp / "images"),
               "-o", str(tmp_path / "g")])
    assert rc == InputError.exit_code and "--moving-images needs --calib" in capsys.readouterr().err
    rc = main(["georef", "--reference", str(inp / "reference_map.ply"), "-o", str(tmp_path / "g")])
    assert rc == InputError.exit_code and "--moving and --trajectory, or --moving-images" in capsys.readouterr().err
    assert not (tmp_path / "g").exists()
