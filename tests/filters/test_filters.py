"""Filters on real data: LAS building and urban tile, RGB-D depth, EuRoC stationary stereo frames."""

import glob

import cv2
import numpy as np
import pytest

from mapfuse.cli.main import main
from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import InputError
from mapfuse.filters import (
    decimate_depth,
    depth_range,
    euclidean_clusters,
    keep_closest,
    pass_through,
    plane_fitting,
    radius_outlier_removal,
    region_growing,
    spatial_edge_preserving,
    statistical_outlier_removal,
    temporal_union,
    voxel_grid,
)
from mapfuse.filters.pipeline import FilterPipeline
from mapfuse.geometry.neighbors import NeighborIndex, estimate_normals, local_covariances, mean_spacing
from mapfuse.io import read_cloud, write_cloud


@pytest.fixture(scope="module")
def building(data_dir):
    c = read_cloud(data_dir / "lidar_urban_las_pdal/sample_c.las")
    return c.select(c.labels == 6)  # the classified building: roofs and walls


@pytest.fixture(scope="module")
def tile(data_dir):
    return read_cloud(data_dir / "lidar_urban_las_pdal/4_6_crop.las")


def test_voxel_grid_means_and_large_coordinates(tile):
    v = voxel_grid(tile, 2.0)
    assert 0 < len(v) < len(tile)
    assert v.points[:, 0].min() > 1e5  # projected coordinates survive
    # brute-force check of one voxel: the output point is the mean of the inputs in it
    lo = tile.points.min(axis=0) - 1.0
    ijk = np.floor((tile.points - lo) / 2.0).astype(int)
    key = ijk[0]
    members = np.all(ijk == key, axis=1)
    out_ijk = np.floor((v.points - lo) / 2.0).astype(int)
    match = np.all(out_ijk == key, axis=1)
    assert match.sum() == 1
    assert np.allclose(v.points[match][0], tile.points[members].mean(axis=0), atol=1e-6)
    assert np.allclose(v.colors[match][0], tile.colors[members].mean(axis=0))
    with pytest.raises(InputError, match="positive"):
        voxel_grid(tile, 0.0)


def test_pass_through_and_keep_closest(tile):
    z = tile.points[:, 2]
    mid = float(np.median(z))
    low = pass_through(tile, "z", None, mid)
    assert low.points[:, 2].max() <= mid and 0.3 < len(low) / len(tile) < 0.7
    centre = tile.points.mean(axis=0)
    near = keep_closest(tile, 100, origin=centre)
    d_all = np.linalg.norm(tile.points - centre, axis=1)
    assert len(near) == 100 and np.linalg.norm(near.points - centre, axis=1).max() <= np.sort(d_all)[99] + 1e-9
    with pytest.raises(InputError, match="axis"):
        pass_through(tile, "w")


def test_outlier_filters_remove_injected_outliers(building):
    # real building points plus 300 synthetic outliers scattered in the bounding box
    rng = np.random.default_rng(0)
    lo, hi = building.points.min(axis=0), building.points.max(axis=0)
    noise = rng.uniform(lo - 5, hi + 5, size=(300, 3))
    noise[:, 2] = hi[2] + rng.uniform(5, 30, 300)  # floating above the roofs: unambiguous outliers
    cloud = PointCloud(np.vstack([building.points, noise]))
    is_noise = np.r_[np.zeros(len(building), bool), np.ones(300, bool)]
    res = mean_spacing(building.points)
    for filtered in (radius_outlier_removal(cloud, min_neighbors=2), statistical_outlier_removal(cloud, k=8)):
        _, d2 = NeighborIndex(noise).nearest(filtered.points)
        kept_noise = int((d2 < 1e-12).sum())
        assert kept_noise < 15  # > 95 % of the outliers gone
        assert len(filtered) > 0.9 * len(building)  # the building stays
    assert res > 0
    del is_noise


def test_depth_filters_on_rgbd(data_dir):
    depth = cv2.imread(str(data_dir / "rgbd_5frames_slambook2/depth/1.pgm"), cv2.IMREAD_UNCHANGED).astype(float)
    assert depth.max() > 1000  # millimetres
    r = depth_range(depth, 500, 4000)
    assert r[(r > 0)].min() >= 500 and r.max() <= 4000
    dec = decimate_depth(depth, 3, 3)
    assert dec.shape == (160, 213)  # (480 - 3) // 3 + 1, (640 - 3) // 3 + 1
    # the thesis tuned delta = 20 mm for a D455; Kinect v1 depth steps by tens of mm at 3-4 m, so 50 mm,
    # and two iterations as RealSense's spatial filter defaults to
    smooth = spatial_edge_preserving(depth, alpha=0.5, delta=50.0, iterations=2)
    valid = depth > 0

    def rough(img):  # mean |second difference| along rows where all three pixels are valid and smooth
        a, b, c = img[:, :-2], img[:, 1:-1], img[:, 2:]
        ok = valid[:, :-2] & valid[:, 1:-1] & valid[:, 2:] & (np.abs(depth[:, 2:] - depth[:, :-2]) < 20)
        return np.abs(a - 2 * b + c)[ok].mean()

    assert rough(smooth) < 0.7 * rough(depth)  # noise on surfaces goes down (measured 6.28 -> 3.96)
    # edges: pixels next to a > 100 mm jump keep their depth (no smearing across the discontinuity)
    jump = np.zeros_like(valid)
    jump[:, 1:] = np.abs(np.diff(depth, axis=1)) > 100
    jump &= valid
    assert np.median(np.abs(smooth - depth)[jump]) < 15
    assert np.all(smooth[~valid] == 0)
    with pytest.raises(InputError, match="no valid"):
        spatial_edge_preserving(np.zeros((4, 4)))
    with pytest.raises(InputError, match="smaller"):
        decimate_depth(np.full((2, 2), 1000.0), 3, 3)


def test_temporal_filter_reduces_noise_on_stationary_frames(data_dir):
    from mapfuse.sensors import disparity_to_cloud, read_calibration, rectify_pair, sgbm_disparity

    d = data_dir / "euroc_V1_01_micro/mav0"
    calib = read_calibration(d / "cam0/sensor.yaml")
    files = sorted(glob.glob(str(d / "cam0/data/*.png")))
    disps = []
    Q = None
    for f in files:
        l_r, r_r, Q, _ = rectify_pair(cv2.imread(f, 0), cv2.imread(f.replace("cam0", "cam1"), 0), calib)
        disps.append(sgbm_disparity(l_r, r_r))
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            reference = disparity_to_cloud(np.nanmedian(np.array(disps), axis=0), Q, min_depth=0.5, max_depth=6)
    # the MAV is stationary: the median over all 30 frames is the noise-free surface to compare with
    normals = estimate_normals(reference.points, k=12)
    index = NeighborIndex(reference.points)

    def residual(cloud):
        i, _ = index.nearest(cloud.points)
        return float(np.median(np.abs(np.einsum("ij,ij->i", cloud.points - reference.points[i], normals[i]))))

    frames = [disparity_to_cloud(x, Q, min_depth=0.5, max_depth=6) for x in disps[:10]]
    merged = None
    for f in frames:
        merged = temporal_union(f, merged, np.eye(4), match_distance=0.02, new_weight=0.2)
    # measured: 2.13 mm for one frame, 1.72 mm after ten
    assert residual(merged) < 0.9 * residual(frames[0])


def test_temporal_union_motion_compensation(building):
    """A prior cloud seen before a 2 m move: compensated by T_delta it merges, uncompensated it does not."""
    from mapfuse.core import transforms as tf

    prior = building.select(np.arange(0, len(building), 2))
    T_delta = tf.translation_matrix([2.0, 0.0, 0.0])
    new = building.transformed(T_delta)
    good = temporal_union(new, prior, T_delta, match_distance=0.3)
    bad = temporal_union(new, prior, None, match_distance=0.3)
    assert len(good) < len(bad)  # matched priors absorb new points; unmatched priors are dropped
    with pytest.raises(InputError, match="new_weight"):
        temporal_union(new, prior, T_delta, new_weight=2.0)


def test_plane_fitting_on_building(building):
    res = plane_fitting(building, k=12, delta=0.1, angle_deg=10.0, min_points=50, depth_axis=None)
    big = res.counts >= 1000
    assert big.sum() >= 2  # the main roof planes
    assert np.all(res.mean_projection_error[big] < 0.05)
    on = res.cloud.labels >= 0
    assert on.mean() > 0.5

    def spread(points):  # local point-to-plane spread: smallest PCA eigenvalue of 12-NN patches
        return float(np.median(np.sqrt(np.maximum(np.linalg.eigvalsh(local_covariances(points, 12))[:, 0], 0))))

    assert spread(res.cloud.points[on]) < 0.3 * spread(building.points[on])
    # seeded by prior labels (as the temporal filter passes them): the planes keep those ids
    prior = np.where(on, res.cloud.labels + 100, -1)
    again = plane_fitting(building, k=12, delta=0.1, angle_deg=10.0, min_points=50, depth_axis=None,
                          prior_labels=prior)
    assert set(again.plane_ids[again.counts >= 1000]) == set(res.plane_ids[big] + 100)  # 100, 101, ..., not 0, 1
    both = (again.cloud.labels >= 0) & on
    same = again.cloud.labels[both] == prior[both]
    assert same.mean() > 0.95  # each point keeps the id of the prior plane it was on
    assert np.array_equal(np.unique(again.cloud.labels[again.cloud.labels >= 0]), np.unique(again.plane_ids))


def test_ground_split_into_p_filt_and_p_prior(data_dir):
    """Fig. 3.13 of the panoramic-camera thesis: the ground plane leaves P_filt (SLAM's input) but stays in
    P_prior (the temporal filter's seed). Checked against the LAS file's own classes (2 ground, 6 building)."""
    from mapfuse.filters import ground_mask, split_ground

    c = read_cloud(data_dir / "lidar_urban_las_pdal/sample_c.las")
    scene = c.select(np.isin(c.labels, (2, 6)))
    classes = scene.labels.copy()
    res = plane_fitting(scene, k=12, delta=0.1, angle_deg=10.0, min_points=50, depth_axis=None)
    ground = ground_mask(res)
    assert ground.sum() > 500  # the bumpy ground (1,368 points over 1.5 m of height) is only partly one plane
    assert (classes[ground] == 2).mean() > 0.98  # what is split off is the classified ground ...
    assert (classes[~ground] == 6).mean() > 0.8  # ... and what stays is mostly the building
    p_filt, p_prior = split_ground(res)
    assert len(p_filt) == len(scene) - ground.sum()
    assert len(p_prior) == int((res.cloud.labels >= 0).sum()) and set(np.unique(p_prior.labels)) <= set(res.plane_ids)
    with pytest.raises(InputError, match="up"):
        ground_mask(res, up=(0, 0, 0))


def test_segmentation(tile, building):
    labels = euclidean_clusters(tile, tolerance=3.0, min_size=20)  # the tile's spacing is ~1 m
    assert labels.max() >= 10 and (labels >= 0).mean() > 0.4
    sizes = np.bincount(labels[labels >= 0])
    assert np.all(np.diff(sizes) <= 0)  # ordered by size
    merged = euclidean_clusters(tile, tolerance=5.0, min_size=20)
    assert merged.max() == 0 and (merged == 0).mean() > 0.95  # a wider tolerance joins the tile
    regions = region_growing(building, k=16, smoothness_deg=5.0, curvature=0.01)
    assert regions.max() >= 1
    with pytest.raises(InputError, match="positive"):
        euclidean_clusters(tile, 0.0)


def test_yaml_pipeline_and_cli(tmp_path, tile, capsys):
    cfg = tmp_path / "chain.yaml"
    cfg.write_text("filters:\n  - voxel: {size: 0.5}\n  - radius_outlier: {min_neighbors: 2}\n"
                   "  - statistical_outlier: {k: 8, std_ratio: 2.0}\n")
    write_cloud(tmp_path / "in.ply", tile)
    rc = main(["filter", str(tmp_path / "in.ply"), str(tmp_path / "out.ply"), "--config", str(cfg),
               "--report", str(tmp_path / "r.json")])
    assert rc == 0
    out = read_cloud(tmp_path / "out.ply")
    assert 0 < len(out) < len(tile)
    (tmp_path / "bad.yaml").write_text("filters:\n  - voxel: {sise: 0.5}\n")
    rc = main(["filter", str(tmp_path / "in.ply"), str(tmp_path / "o2.ply"), "--config", str(tmp_path / "bad.yaml")])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert rc == 2 and "unknown key 'sise'" in err and not (tmp_path / "o2.ply").exists()
    (tmp_path / "all.yaml").write_text("filters:\n  - voxel: {size: 0.5}\n  - pass_through: {axis: z, min: 1.0e6}\n")
    rc = main(["filter", str(tmp_path / "in.ply"), str(tmp_path / "o3.ply"), "--config", str(tmp_path / "all.yaml")])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert rc == 2 and "filters[1] (pass_through) removed all" in err and not (tmp_path / "o3.ply").exists()
    (tmp_path / "broken.yaml").write_text("filters: [voxel: {size: 0.5}\n")
    rc = main(["filter", str(tmp_path / "in.ply"), str(tmp_path / "o4.ply"), "--config", str(tmp_path / "broken.yaml")])
    assert rc == 2 and "invalid YAML" in capsys.readouterr().err
    with pytest.raises(InputError, match="unknown filter 'blur'"):
        FilterPipeline.from_dict({"filters": [{"blur": {}}]})
