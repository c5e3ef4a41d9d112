"""The compiled k-d tree and voxel centroids registration prepares its clouds with (real LiDAR pair):
the same neighbours as scipy's exact tree, the same voxels as the small_gicp-based downsampling."""

from __future__ import annotations

import numpy as np
import pytest
import small_gicp
from scipy.spatial import cKDTree

from mapfuse.core.errors import InputError
from mapfuse.geometry.voxel import voxel_downsample as small_gicp_voxels
from mapfuse.registration.downsample import voxel_downsample
from mapfuse.registration.kdtree import KdTree


@pytest.fixture(scope="module")
def clouds(lidar_pair):
    src, tgt, _ = lidar_pair
    return voxel_downsample(src.points, 0.25), voxel_downsample(tgt.points, 0.25)


@pytest.mark.parametrize("anchor", ["mean", "lattice"])
def test_voxel_centroids_match_small_gicp(lidar_pair, anchor):
    src, _, _ = lidar_pair
    ours, ref = voxel_downsample(src.points, 0.25, anchor), small_gicp_voxels(src.points, 0.25, anchor=anchor)
    assert len(ours) == len(ref) > 1000
    d, _ = cKDTree(ref).query(ours)  # same centroids, another order
    assert d.max() < 1e-9


def test_voxel_too_small_for_the_extent_is_refused(lidar_pair):
    with pytest.raises(InputError, match="too small"):
        voxel_downsample(lidar_pair[0].points, 1e-5)


@pytest.mark.parametrize("threads", [1, 2])
def test_nearest_and_knn_are_exact(clouds, threads):
    src, tgt = clouds
    tree, ref = KdTree(tgt, threads), cKDTree(tgt)
    idx, d2 = tree.nearest(src)
    d_ref, i_ref = ref.query(src)
    assert np.array_equal(idx, i_ref)
    np.testing.assert_allclose(d2, d_ref ** 2, rtol=1e-12, atol=1e-12)
    # bounded: beyond the distance nothing (-1, inf), within it the same match
    bi, bd2 = tree.nearest(src, max_distance=1.0)
    near = d_ref <= 1.0
    assert np.array_equal(bi[near], i_ref[near]) and np.all(bi[~near] == -1) and np.all(np.isinf(bd2[~near]))
    ki, kd2 = tree.knn(tgt[::7], 20)
    k_ref, _ = ref.query(tgt[::7], 20)
    np.testing.assert_allclose(kd2, k_ref ** 2, rtol=1e-12, atol=1e-12)  # ties may swap indices, not distances
    assert np.all(ki[:, 0] == np.arange(len(tgt))[::7])


def test_duplicates_and_bad_input():
    pts = np.repeat(np.array([[0.0, 0, 0], [1, 0, 0], [0, 2, 0]]), 40, axis=0)  # synthetic: many equal points
    idx, d2 = KdTree(pts, 1).knn(np.array([[0.9, 0, 0]]), 45)
    assert np.all(pts[idx[0, :40], 0] == 1.0) and np.allclose(d2[0, :40], 0.01)
    with pytest.raises(InputError, match="at least 200"):
        KdTree(pts[:100], 1).knn(pts[:1], 200)
    with pytest.raises(InputError, match="N x 3"):
        KdTree(np.zeros((0, 3)))


def test_knn_covariances_equal_an_exact_neighbour_search(clouds):
    """The covariance kernel bounds each k-NN query by the previous one's neighbours: the neighbourhoods
    (and so the covariances) must stay those of an exact search."""
    from mapfuse.geometry.compiled import covariance_kernel
    from mapfuse.registration import compiled as ck

    pts = np.ascontiguousarray(clouds[1] - clouds[1].mean(axis=0))
    for k, threads in ((20, 1), (10, 2)):
        _, nbrs = cKDTree(pts).query(pts, k)
        ref = covariance_kernel(pts, np.ascontiguousarray(nbrs, dtype=np.int64))
        np.testing.assert_allclose(ck.covariances(threads, pts, k, KdTree(pts, threads)), ref, rtol=1e-9, atol=1e-15)


def test_lattice_voxels_are_the_worlds_in_any_crop_or_frame(lidar_pair):
    # anchor="lattice": the grid is anchored at the origin (small_gicp's / Open3D's floor(p / voxel)): a crop keeps the voxels
    # it shares with the whole scan, and projected coordinates (a lattice multiple away) keep them too
    src, _, _ = lidar_pair
    pts = src.points
    whole = voxel_downsample(pts, 0.25, "lattice")
    raw_small_gicp = np.asarray(small_gicp.voxelgrid_sampling(pts, 0.25, 1).points())[:, :3]
    assert len(whole) == len(raw_small_gicp)
    assert cKDTree(raw_small_gicp).query(whole)[0].max() < 1e-9
    cell = np.floor(pts / 0.25)
    crop = pts[(cell[:, 0] >= 4) & (cell[:, 0] < 40)]  # whole voxels of x in [1, 10) m, off-centre
    cut = voxel_downsample(crop, 0.25, "lattice")
    inside = whole[(whole[:, 0] >= 1.0) & (whole[:, 0] < 10.0)]
    assert len(cut) == len(inside) > 100
    assert cKDTree(inside).query(cut)[0].max() < 1e-9
    far = np.array([500_000.0, 4_000_000.0, 100.0])  # UTM-like, a multiple of the voxel
    moved = voxel_downsample(pts + far, 0.25, "lattice") - far
    assert len(moved) == len(whole)
    assert cKDTree(whole).query(moved)[0].max() < 1e-6
    assert cKDTree(small_gicp_voxels(pts + far, 0.25, anchor="lattice") - far).query(moved)[0].max() < 1e-6
