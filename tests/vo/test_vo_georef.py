"""Images -> VO -> georef. The drone's camera images are SYNTHETIC (the embedded street rendered by
mapfuse.synthetic.render; no real drone video with a matching geo-referenced map exists in ../shared/data):
`mapfuse demo --from-images` end to end, then `mapfuse georef --moving-images` on the images it saved."""

from __future__ import annotations

import json

import pytest

from mapfuse.cli.main import main
from mapfuse.core.errors import InputError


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


def test_georef_from_moving_stereo_images(tmp_path, capsys):
    """`georef --moving-images L --right-images R`: stereo VO (metric) then the registration. SYNTHETIC:
    the demo street rendered for a rectified stereo drone camera (baseline 0.5 m); no real stereo sequence
    with a matching geo-referenced map is in ../shared/data (KITTI 06 has five frames, EuRoC micro stands
    still). The rough fix is the true pose of the first camera knocked off as the demo does."""
    import cv2
    import numpy as np

    from mapfuse.core import transforms as tf
    from mapfuse.io import read_trajectory, write_cloud, write_trajectory
    from mapfuse.io.transforms import write_transform
    from mapfuse.sensors.calibration import PinholeCamera, StereoCalibration, write_calibration
    from mapfuse.synthetic.demo import make_image_scenario, rough_fix

    sc = make_image_scenario(7, 30, (320, 240), stereo_baseline_m=0.5)
    inp = tmp_path / "in"
    for side, frames in (("left", sc.frames), ("right", sc.right_frames)):
        (inp / side).mkdir(parents=True)
        for i, (_, img) in enumerate(frames):
            cv2.imwrite(str(inp / side / f"{i:06d}.png"), img)
    cam = PinholeCamera(sc.K, np.zeros(5), sc.image_size)
    write_calibration(inp / "calib.yaml", StereoCalibration(cam, cam, tf.translation_matrix([-0.5, 0, 0]),
                                                           rectified=True))
    write_cloud(inp / "reference_map.ply", sc.reference_map)
    write_trajectory(inp / "gt.tum", sc.ground_truth)
    # stereo VO's frame is the first camera's, in metres: the truth is that camera's pose
    write_transform(inp / "init.txt", rough_fix(sc.ground_truth.poses[0], sc.ground_truth.positions.mean(axis=0)))
    out = tmp_path / "g"
    rc = main(["georef", "--reference", str(inp / "reference_map.ply"), "--moving-images", str(inp / "left"),
               "--right-images", str(inp / "right"), "--calib", str(inp / "calib.yaml"), "--ground-truth",
               str(inp / "gt.tum"), "--init", str(inp / "init.txt"), "-o", str(out)])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["trajectory"]["corrected"]["matched_poses"] == 30
    assert m["trajectory"]["corrected"]["rmse_m"] < 0.3
    assert abs(m["scale"] - 1.0) < 0.03  # stereo VO is metric: georef's similarity keeps the scale near 1
    vo = read_trajectory(out / "vo/trajectory.tum")
    step = np.linalg.norm(np.diff(vo.positions, axis=0), axis=1)
    assert abs(np.median(step) / 0.5 - 1) < 0.03  # the drone cruises 0.5 m per frame
