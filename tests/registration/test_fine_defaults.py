"""Fine registration's derived defaults and final statistics on the real LiDAR pair: FGICP's neighbourhood
is small_gicp's (on the same voxels it lands on small_gicp's GICP pose), and the statistics reported
without a last search agree with a fresh search at the returned pose."""

from __future__ import annotations

import numpy as np
import pytest
import small_gicp

from mapfuse.core import transforms as tf
from mapfuse.registration import FineConfig, PreparedCloud, register
from mapfuse.registration.factors import FactorSettings, make_factor
from mapfuse.registration.fine import gicp_covariance_for, neighbours_for, stop_tolerances

VOXEL, MAX_DIST = 0.25, 1.0


@pytest.fixture(scope="module")
def pair(lidar_pair):
    src, tgt, T_gt = lidar_pair
    init = tf.make_transform(tf.so3_exp(np.radians(5.0) * np.array([0.6, 0.8, 0.0])),
                             [3 * VOXEL, -2 * VOXEL, 2 * VOXEL]) @ T_gt
    return src.points, tgt.points, init


def test_neighbourhood_follows_the_method_unless_set():
    assert neighbours_for(FineConfig(method="fgicp")) == 10
    assert neighbours_for(FineConfig(method="gicp")) == 10  # plane covariances: small_gicp's neighbourhood
    assert neighbours_for(FineConfig(method="gicp", gicp_covariance="normalised")) == 20
    # with a scale GICP keeps the normalised covariances (planes let a flat tile's scale drift) and k = 20
    assert gicp_covariance_for(FineConfig(method="gicp", with_scale=True)) == "normalised"
    assert neighbours_for(FineConfig(method="gicp", with_scale=True)) == 20
    assert gicp_covariance_for(FineConfig(method="gicp", with_scale=True, gicp_covariance="plane")) == "plane"
    assert neighbours_for(FineConfig(method="plane2plane")) == 20
    assert neighbours_for(FineConfig(method="fgicp", k_neighbors=20)) == 20


@pytest.mark.parametrize("method", ["gicp", "fgicp"])
def test_on_small_gicps_voxels_gives_small_gicps_gicp_pose(pair, method):
    src, tgt, init = pair
    ref = small_gicp.align(tgt, src, init, registration_type="GICP", downsampling_resolution=VOXEL,
                           max_correspondence_distance=MAX_DIST, num_threads=2)
    sd = np.asarray(small_gicp.voxelgrid_sampling(src, VOXEL, 2).points())[:, :3]
    td = np.asarray(small_gicp.voxelgrid_sampling(tgt, VOXEL, 2).points())[:, :3]
    res = register(sd, td, method, init=init, voxel_size=0.0, max_correspondence_distance=MAX_DIST)
    e = tf.transform_errors(res.T_target_source, ref.T_target_source)
    assert res.converged
    assert e["rotation_error_deg"] < 0.01 and e["translation_error"] < 1e-3
    # with k = 20 (the old default) the same voxels give another pose: the neighbourhood is what differed
    other = register(sd, td, method, init=init, voxel_size=0.0, max_correspondence_distance=MAX_DIST, k_neighbors=20)
    assert tf.transform_errors(other.T_target_source, ref.T_target_source)["rotation_error_deg"] > 0.1


@pytest.mark.parametrize("method", ["gicp", "fgicp"])
def test_statistics_without_a_last_search_match_a_fresh_search(pair, method):
    src, tgt, init = pair
    res = register(src, tgt, method, init=init, voxel_size=VOXEL, max_correspondence_distance=MAX_DIST)
    assert res.converged
    k = neighbours_for(FineConfig(method=method))
    ps = PreparedCloud.prepare(src, VOXEL, k_neighbors=k)
    pt = PreparedCloud.prepare(tgt, VOXEL, k_neighbors=k)
    factor = make_factor(method, ps, pt, FactorSettings(max_distance=MAX_DIST))
    T_c = tf.translation_matrix(-pt.offset) @ res.T_target_source @ tf.translation_matrix(ps.offset)
    H, chi2, rows = factor.information(T_c)  # a fresh search at the returned pose
    m = int(factor.valid.sum())
    assert abs(res.num_correspondences - m) <= 0.002 * m
    # the last search was one step (below tolerance) before the returned pose
    assert res.inlier_rmse == pytest.approx(float(np.sqrt(factor.d2[factor.valid].mean())), rel=5e-3)
    cov = np.linalg.inv(H) * chi2 / (rows - 6)
    np.testing.assert_allclose(np.sqrt(np.diag(res.covariance[:3, :3])), np.sqrt(np.diag(cov[:3, :3])), rtol=0.01)


def test_derived_stop_follows_the_method_unless_set():
    assert stop_tolerances(FineConfig(method="gicp"), 0.25) == pytest.approx((1e-3, 2.5e-3))
    assert stop_tolerances(FineConfig(method="p2p"), 0.25) == pytest.approx((1e-4, 2.5e-4))
    # a similarity keeps the tight stop whatever the method (its scale creeps after the pose has settled)
    assert stop_tolerances(FineConfig(method="gicp", with_scale=True), 0.25) == pytest.approx((1e-4, 2.5e-4))
    cfg = FineConfig(method="gicp", rotation_tolerance_rad=1e-5, translation_tolerance=1e-4)
    assert stop_tolerances(cfg, 0.25) == (1e-5, 1e-4)


@pytest.mark.parametrize("method", ["gicp", "plane2plane"])
def test_derived_stop_lands_where_a_tight_stop_does(pair, lidar_pair, method):
    # the looser derived stop saves a linearisation; the pose it returns must stay where a 100x tighter
    # stop ends, far inside the LiDAR pair's two references' 0.23 deg / 19 mm disagreement
    src, tgt, init = pair
    loose = register(src, tgt, method, init=init, voxel_size=VOXEL, max_correspondence_distance=MAX_DIST)
    tight = register(src, tgt, method, init=init, voxel_size=VOXEL, max_correspondence_distance=MAX_DIST,
                     rotation_tolerance_rad=1e-5, translation_tolerance=1e-4 * VOXEL)
    assert loose.converged and tight.converged
    assert loose.iterations < tight.iterations
    gap = tf.transform_errors(loose.T_target_source, tight.T_target_source)
    assert gap["rotation_error_deg"] < 0.03 and gap["translation_error"] < 0.01 * VOXEL, gap
    e_loose = tf.transform_errors(loose.T_target_source, lidar_pair[2])
    e_tight = tf.transform_errors(tight.T_target_source, lidar_pair[2])
    assert e_loose["rotation_error_deg"] < e_tight["rotation_error_deg"] + 0.02


def test_on_the_world_lattice_gicp_is_as_accurate_as_small_gicp_over_grid_phases(pair, lidar_pair):
    # one pose on one grid phase is a noisy accuracy measure (0.13-0.58 deg over phases for small_gicp here);
    # both clouds shifted by the same seeded vectors in [0, voxel)^3: with voxel_anchor "lattice" mapfuse's
    # voxels are small_gicp's, and rigid GICP's plane covariances (k = 10) must match its errors
    src, tgt, init = pair
    T_gt = lidar_pair[2]
    rng = np.random.default_rng(0)
    ours, theirs = [], []
    for _ in range(4):
        d = rng.uniform(0.0, VOXEL, 3)
        S = tf.translation_matrix(d)
        s_init, s_gt = S @ init @ tf.invert(S), S @ T_gt @ tf.invert(S)
        r = register(src + d, tgt + d, "gicp", init=s_init, voxel_size=VOXEL, max_correspondence_distance=MAX_DIST,
                     voxel_anchor="lattice")
        ref = small_gicp.align(tgt + d, src + d, s_init, registration_type="GICP", downsampling_resolution=VOXEL,
                               max_correspondence_distance=MAX_DIST, num_threads=2)
        ours.append(tf.transform_errors(r.T_target_source, s_gt)["rotation_error_deg"])
        theirs.append(tf.transform_errors(ref.T_target_source, s_gt)["rotation_error_deg"])
    assert np.mean(ours) < np.mean(theirs) + 0.02, (ours, theirs)
    assert np.median(ours) < np.median(theirs) + 0.02, (ours, theirs)
