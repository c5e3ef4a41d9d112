"""`mapfuse map` inputs and map outputs beyond plain clouds: colours through voxelisation into map.ply,
the level-of-detail viewer of a 3D map (--lod), and stereo pairs through the stereo front end."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mapfuse import transforms as tf

SLAMBOOK_K = ["518", "519", "325.5", "253.5"]


def _run(argv):
    from mapfuse.cli.main import main

    return main(argv)


@pytest.fixture(scope="module")
def rgbd_map(data_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("rgbd") / "out"
    rc = _run(["map", str(data_dir / "rgbd_5frames_slambook2"), "-o", str(out), "--intrinsics", *SLAMBOOK_K,
               "--depth-scale", "1000", "--lod", "--no-progress"])
    assert rc == 0
    return out


def test_rgbd_map_keeps_the_frames_colours(rgbd_map, data_dir):
    """Every map voxel carries the mean colour of the pixels in it: near a point of frame 1 (placed by the
    written trajectory) the map's colour is that pixel's colour (RGB order, not OpenCV's BGR)."""
    import cv2
    from scipy.spatial import cKDTree

    from mapfuse.io import read_cloud, read_trajectory
    from mapfuse.sensors.depth import depth_to_cloud

    m = read_cloud(rgbd_map / "map.ply")
    assert m.colors is not None and len(m) > 5000
    d = data_dir / "rgbd_5frames_slambook2"
    K = np.array([[518.0, 0, 325.5], [0, 519.0, 253.5], [0, 0, 1]])
    bgr = cv2.imread(str(d / "color/1.png"))
    frame = depth_to_cloud(cv2.imread(str(d / "depth/1.pgm"), cv2.IMREAD_UNCHANGED), K, 1000.0, bgr[:, :, ::-1],
                           min_depth=0.3, max_depth=4.0, stride=4)
    pose0 = read_trajectory(rgbd_map / "trajectory.tum").poses[0]
    voxel = json.loads((rgbd_map / "metrics.json").read_text())["voxel_size"]
    dist, idx = cKDTree(m.points).query(tf.apply(pose0, frame.points))
    near = dist < 0.5 * voxel
    assert near.mean() > 0.5
    diff = np.abs(m.colors[idx[near]] - frame.colors[near])
    assert np.median(diff) < 0.05  # measured 0.016 (84 % of the points near): a voxel mixes neighbouring pixels of 5 frames
    swapped = np.abs(m.colors[idx[near]][:, ::-1] - frame.colors[near])
    assert np.median(swapped) > np.median(diff)


def test_lod_writes_the_octree_of_the_3d_map(rgbd_map):
    from mapfuse.io import read_cloud

    lod = rgbd_map / "viewer" / "lod"
    meta = json.loads((lod / "metadata.json").read_text())
    assert meta["points"] == len(read_cloud(rgbd_map / "map.ply"))
    assert any(a["name"] == "rgb" for a in meta["attributes"])
    assert (lod / "octree.bin").stat().st_size > 0 and (rgbd_map / "viewer" / "index.html").is_file()
    cfg = json.loads((rgbd_map / "viewer" / "config.json").read_text())
    assert len(cfg["trajectories"][0]["positions"]) == 5
