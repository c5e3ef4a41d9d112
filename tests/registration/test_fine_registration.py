"""Fine registration on real pairs from a perturbed start (5 deg, a few voxels)."""

import numpy as np
import pytest

from mapfuse.core import transforms as tf
from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import InputError, RegistrationError
from mapfuse.geometry.neighbors import estimate_normals
from mapfuse.registration import FineConfig, register

PERTURB = tf.make_transform(tf.so3_exp(np.radians(5.0) * np.array([0.6, 0.8, 0.0])), [0.0, 0.0, 0.0])

# What each method reaches on the bunny side pair (bun045 -> bun000, 2 mm voxels) from 5 deg + 6 mm off.
# The reference poses are Stanford's own registration; surface methods reach ~0.1 deg / 0.3 mm here,
# point-to-point stalls on the partial overlap (its known weakness), so it gets a looser bound.
BUNNY_LIMITS = {  # method: (rotation deg, translation m)
    "p2p": (2.5, 0.003),
    "p2plane": (0.3, 0.001),
    "plane2plane": (0.3, 0.001),
    "gicp": (0.3, 0.001),
    "fgicp": (0.3, 0.001),
}
# LiDAR pair: the reference T is itself a registration, ~1.5 cm / 0.2 deg uncertain (data README);
# small_gicp GICP lands 0.33 deg / 7 mm from it with the same settings.
LIDAR_LIMITS = {
    "p2p": (1.5, 0.08),
    "p2plane": (1.0, 0.06),
    "plane2plane": (1.0, 0.06),
    "gicp": (0.6, 0.03),
    "fgicp": (1.0, 0.03),
}


def _start(T_gt, shift):
    return tf.translation_matrix(shift) @ T_gt @ PERTURB


@pytest.mark.parametrize("method", list(BUNNY_LIMITS))
def test_bunny_methods_recover_ground_truth(bunny_pair, method):
    src, tgt, T_gt = bunny_pair
    init = _start(T_gt, [0.004, -0.003, 0.003])
    r = register(src, tgt, method, init=init, voxel_size=0.002, max_correspondence_distance=0.01,
                 max_iterations=100)
    err = tf.transform_errors(r.T_target_source, T_gt)
    start_err = tf.transform_errors(init, T_gt)
    rot, trans = BUNNY_LIMITS[method]
    assert err["rotation_error_deg"] < rot and err["translation_error"] < trans, err
    assert err["rotation_error_deg"] < start_err["rotation_error_deg"] / 2
    assert r.converged and r.fitness > 0.8 and not r.degenerate
    assert r.covariance.shape == (6, 6) and np.all(np.linalg.eigvalsh(r.covariance) > 0)


@pytest.mark.parametrize("method", list(LIDAR_LIMITS))
def test_lidar_methods_recover_reference(lidar_pair, method):
    src, tgt, T_gt = lidar_pair
    init = _start(T_gt, [0.5, -0.4, 0.2])
    r = register(src, tgt, method, init=init, voxel_size=0.25, max_correspondence_distance=1.0)
    err = tf.transform_errors(r.T_target_source, T_gt)
    rot, trans = LIDAR_LIMITS[method]
    assert err["rotation_error_deg"] < rot and err["translation_error"] < trans, err
    assert r.fitness > 0.85


@pytest.mark.parametrize("method", ["p2p", "p2plane", "plane2plane", "gicp"])
def test_with_scale_recovers_known_scale(bunny_pair, method):
    src, tgt, T_gt = bunny_pair
    s_true = 1.7
    scaled = PointCloud(src.points / s_true)  # the source is now 1/1.7 the size: T must scale by 1.7
    T_true = T_gt @ tf.make_transform(scale=s_true)
    init = _start(T_gt, [0.003, -0.002, 0.002]) @ tf.make_transform(scale=s_true * 1.05)
    r = register(scaled, tgt, method, init=init, with_scale=True, voxel_size=0.002,
                 max_correspondence_distance=0.012, max_iterations=150)
    # point-to-point with scale shrinks slightly on a partial overlap (unmatched rims pull inward)
    assert r.scale == pytest.approx(s_true, rel=0.03 if method == "p2p" else 0.01)
    err = tf.transform_errors(r.T_target_source, T_true)
    assert err["rotation_error_deg"] < (2.5 if method == "p2p" else 0.5)
    assert r.covariance.shape == (7, 7)


def test_numpy_and_pointcloud_inputs_agree(lidar_pair):
    src, tgt, T_gt = lidar_pair
    init = _start(T_gt, [0.3, 0.0, 0.0])
    a = register(src, tgt, "gicp", init=init, voxel_size=0.5, max_correspondence_distance=1.5)
    b = register(src.points, tgt.points, "gicp", init=init, voxel_size=0.5, max_correspondence_distance=1.5)
    assert np.allclose(a.T_target_source, b.T_target_source, atol=1e-9)


def test_large_coordinates_give_the_same_answer(lidar_pair):
    src, tgt, T_gt = lidar_pair
    offset = np.array([512_345.0, 5_401_234.0, 250.0])  # UTM-sized
    init = _start(T_gt, [0.3, 0.0, 0.0])
    a = register(src, tgt, "plane2plane", init=init, voxel_size=0.5, max_correspondence_distance=1.5)
    O = tf.translation_matrix(offset)
    b = register(src.points + offset, tgt.points + offset, "plane2plane", init=O @ init @ tf.invert(O),
                 voxel_size=0.5, max_correspondence_distance=1.5)
    back = tf.invert(O) @ b.T_target_source @ O
    err = tf.transform_errors(back, a.T_target_source)
    assert err["rotation_error_deg"] < 1e-4 and err["translation_error"] < 1e-4


def test_robust_kernels_run_and_converge(lidar_pair):
    src, tgt, T_gt = lidar_pair
    init = _start(T_gt, [0.3, 0.2, 0.0])
    for kernel in ("huber", "cauchy", "geman_mcclure", "tls"):
        r = register(src, tgt, "p2plane", init=init, voxel_size=0.25, max_correspondence_distance=1.0,
                     kernel=kernel, kernel_scale=0.3)
        err = tf.transform_errors(r.T_target_source, T_gt)
        assert err["rotation_error_deg"] < 1.0, (kernel, err)


def test_pyramid_recovers_from_a_larger_offset(lidar_pair):
    src, tgt, T_gt = lidar_pair
    init = _start(T_gt, [1.5, -1.0, 0.3])
    r = register(src, tgt, "gicp", init=init, voxel_size=0.25, max_correspondence_distance=1.0, pyramid_levels=3)
    err = tf.transform_errors(r.T_target_source, T_gt)
    assert err["rotation_error_deg"] < 0.6 and err["translation_error"] < 0.05


def test_normals_oriented_toward_viewpoint(data_dir):
    from mapfuse.io import read_cloud

    pts = read_cloud(data_dir / "lidar_pair_koide_gicp/small_gicp/target.ply").points[::10]
    n = estimate_normals(pts, k=15, viewpoint=np.zeros(3))
    assert np.all(np.einsum("ij,ij->i", n, -pts) >= 0)


def test_bad_inputs_raise(bunny_pair):
    src, tgt, _ = bunny_pair
    with pytest.raises(InputError, match="at least 3"):
        register(src.points[:2], tgt, "p2p")
    with pytest.raises(InputError, match="needs at least 10"):  # GICP's plane covariances: k = 10
        register(src.points[:8], tgt, "gicp", voxel_size=0)
    with pytest.raises(InputError, match="needs at least 20"):
        register(src.points[:10], tgt, "plane2plane", voxel_size=0)
    with pytest.raises(InputError, match="NaN"):
        bad = src.points.copy()
        bad[0] = np.nan
        register(bad, tgt, "p2p")
    with pytest.raises(InputError, match="unknown method"):
        register(src, tgt, "magic")
    with pytest.raises(InputError, match="rigid"):
        FineConfig(method="fgicp", with_scale=True).validate()
    with pytest.raises(RegistrationError, match="correspondences"):
        far = tf.translation_matrix([5.0, 0, 0])  # 5 m away from a 25 cm bunny: no overlap
        register(src, tgt, "gicp", init=far, voxel_size=0.002, max_correspondence_distance=0.01)


def test_single_plane_reports_degenerate_directions(data_dir):
    # a real roof: the planar building class of the LAS tile, flattened to its best-fit plane
    from mapfuse.io import read_cloud

    c = read_cloud(data_dir / "lidar_urban_las_pdal/4_6_crop.las")
    pts = c.points - c.points.mean(axis=0)
    pts[:, 2] = 0.0  # a single plane
    shifted = pts + np.array([0.5, 0.3, 0.0])
    r = register(shifted, pts, "p2plane", voxel_size=1.0, max_correspondence_distance=3.0)
    assert r.degenerate
    free = np.array(r.degenerate_directions)
    # unconstrained: translation in x, y and rotation about z
    assert free.shape[0] == 3
    span = free.T @ free
    for axis in (2, 3, 4):  # rz, tx, ty
        assert span[axis, axis] > 0.9


def test_one_and_two_threads_agree(lidar_pair):
    from mapfuse.geometry.neighbors import NeighborIndex

    src, tgt, _ = lidar_pair
    a = NeighborIndex(tgt.points, num_threads=1).knn(src.points[::7], 5)
    b = NeighborIndex(tgt.points, num_threads=2).knn(src.points[::7], 5)
    assert np.array_equal(a[0], b[0]) and np.allclose(a[1], b[1])


def test_registration_is_deterministic(bunny_pair):
    from mapfuse.registration import register_global

    src, tgt, T_gt = bunny_pair
    r1 = register_global(src.points, tgt.points)
    r2 = register_global(src.points, tgt.points)
    assert np.array_equal(r1.T_target_source, r2.T_target_source)
    f1 = register(src, tgt, "fgicp", init=T_gt, voxel_size=0.002, max_correspondence_distance=0.01)
    f2 = register(src, tgt, "fgicp", init=T_gt, voxel_size=0.002, max_correspondence_distance=0.01)
    assert np.array_equal(f1.T_target_source, f2.T_target_source)
