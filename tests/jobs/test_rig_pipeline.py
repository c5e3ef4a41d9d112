"""`mapfuse pipeline`: the panoramic-camera thesis's chain on the five real RGB-D frames of slambook2 (Kinect v1,
reference poses good to 5-13 cm: their README). One camera: the merger's extrinsic is the identity here, and
a second camera is the same frames under a known extrinsic (said in that test)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from mapfuse.core import transforms as tf
from mapfuse.core.errors import InputError
from mapfuse.io import read_cloud, read_trajectory

RIG = """cameras:
  - name: kinect
    depth: {d}/depth/*.pgm
    color: {d}/color/*.png
    K: [518.0, 519.0, 325.5, 253.5]
    depth_scale: 1000
{extra}poses: {d}/pose.txt
poses_format: xyzquat
"""


@pytest.fixture(scope="module")
def run(data_dir, tmp_path_factory):
    from mapfuse.cli.main import main

    root = tmp_path_factory.mktemp("rig")
    (root / "rig.yaml").write_text(RIG.format(d=data_dir / "rgbd_5frames_slambook2", extra=""))
    assert main(["pipeline", str(root / "rig.yaml"), "--preset", "thesis", "-o", str(root / "out")]) == 0
    return root


def test_thesis_chain_writes_filtered_frames_inside_its_box(run):
    m = json.loads((run / "out/metrics.json").read_text())
    cfg = json.loads((run / "out/config.json").read_text())["pipeline"]
    assert m["frames"] == 5 and cfg["voxel_m"] == 0.05 and cfg["max_points"] == 15000 and cfg["pass_through"]
    x_max = cfg["z_max_m"] * 640 / (2 * 518.0)  # Eq. 3.2 from the Kinect's field of view
    for f in m["per_frame"]:
        assert f["merged"] > f["voxel"] > f["radius_outliers"] >= f["closest"] >= f["p_filt"] > 0 and f["planes"] >= 1
        p = read_cloud(run / f"out/frames/{f['frame']:06d}.ply").points
        assert len(p) == f["p_filt"]
        assert np.abs(p[:, 0]).max() <= x_max + 1e-6 and p[:, 2].min() >= 0.5 - 1e-6 and p[:, 2].max() <= 6.0 + 1e-6
    assert all("temporal" in f for f in m["per_frame"][1:])


def test_frames_agree_in_the_world_frame(run):
    """Each frame's P_filt moved by its pose lies on the previous frame's (the chain keeps the rig frame)."""
    poses = read_trajectory(run / "out/poses.tum").poses
    world = [read_cloud(run / f"out/frames/{i:06d}.ply").transformed(poses[i]).points for i in range(5)]
    for i in range(1, 5):
        near = np.median(cKDTree(world[i - 1]).query(world[i])[0])
        raw = np.median(cKDTree(world[i - 1]).query(read_cloud(run / f"out/frames/{i:06d}.ply").points)[0])
        assert near < 0.15 and near < 0.5 * raw, (i, near, raw)
    assert len(read_cloud(run / "out/map.ply")) > 3000


def test_a_second_camera_is_merged_by_its_extrinsic(data_dir, tmp_path):
    """The same Kinect frames listed as a second camera 1 m to the side (T_rig_camera given): the merged cloud
    holds both copies, the second moved by exactly that extrinsic (made-up rig: no multi-camera RGB-D data)."""
    from mapfuse.jobs.pipeline import RigPipeline, camera_cloud, make_config, read_rig

    d = data_dir / "rgbd_5frames_slambook2"
    extra = (f"  - name: side\n    depth: {d}/depth/*.pgm\n    K: [518.0, 519.0, 325.5, 253.5]\n"
             "    T_rig_camera: [[1, 0, 0, 1.0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\n")
    (tmp_path / "rig.yaml").write_text(RIG.format(d=d, extra=extra))
    rig, _ = read_rig(tmp_path / "rig.yaml")
    cfg = make_config(None, {})
    a, b = camera_cloud(rig.cameras[0], 0, cfg), camera_cloud(rig.cameras[1], 0, cfg)
    assert np.allclose(b.points, a.points + [1.0, 0, 0])
    r = RigPipeline(rig, cfg).frame(0)
    assert r.stages["merged"] == 2 * len(a)
    with pytest.raises(InputError, match="unknown key"):
        make_config("thesis", {"voxel": 0.1})


def test_bad_rig_files_are_refused_before_work(data_dir, tmp_path, capsys):
    from mapfuse.cli.main import main

    d = data_dir / "rgbd_5frames_slambook2"
    cases = {"no depth image matches": RIG.format(d=d, extra="").replace("depth/*.pgm", "nothing/*.pgm"),
             "K must be": RIG.format(d=d, extra="").replace("[518.0, 519.0, 325.5, 253.5]", "[1, 2]"),
             "poses_format must be": RIG.format(d=d, extra="").replace("xyzquat", "csv")}
    for says, text in cases.items():
        (tmp_path / "rig.yaml").write_text(text)
        assert main(["pipeline", str(tmp_path / "rig.yaml"), "-o", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err
        assert says in err and err.count("\n") == 1 and not (tmp_path / "out").exists()
