"""Engine v2: prepared clouds and per-method factors on the real bunny pair.

Each factor's compiled linearisation is checked against finite differences of its own error:
``b`` is half the gradient (correspondences, weights and GICP information matrices frozen at the
linearisation point, as the factor's ``error`` documents), and at zero residual ``H`` is half the
Hessian of the cost exactly (Gauss-Newton is exact there).
"""

import numpy as np
import pytest

from mapfuse.core import transforms as tf
from mapfuse.registration import FineConfig, PreparedCloud, register
from mapfuse.registration.factors import FACTORS, FactorSettings, make_factor

SETTINGS = {"max_distance": 0.01, "kernel": "none", "kernel_scale": 0.002}


@pytest.fixture(scope="module")
def prepared_pair(bunny_pair):
    src, tgt, T_gt = bunny_pair
    # every 4th point of 2 mm voxels keeps the finite differences quick
    s = PreparedCloud(PreparedCloud.prepare(src, 0.002).original_points[::4], k_neighbors=20)
    t = PreparedCloud.prepare(tgt, 0.002, k_neighbors=20)
    T_c = tf.translation_matrix(-t.offset) @ T_gt @ tf.translation_matrix(s.offset)
    return s, t, T_c


def _fd_gradient(factor, T, dof, h=1e-6):
    g = np.zeros(dof)
    for k in range(dof):
        dx = np.zeros(dof)
        dx[k] = h
        g[k] = (factor.error(factor.retract(T, dx)) - factor.error(factor.retract(T, -dx))) / (2 * h)
    return g


# fgicp is rigid by definition (FineConfig rejects it with a scale)
@pytest.mark.parametrize("method,with_scale", [(m, False) for m in FACTORS] + [(m, True) for m in FACTORS if m != "fgicp"])
def test_b_is_half_the_gradient_of_the_error(prepared_pair, method, with_scale):
    s, t, T_c = prepared_pair
    # 2 deg and 2 mm off the reference: real, non-zero residuals
    T = tf.make_transform(tf.so3_exp(np.radians(2.0) * np.array([0.6, 0.0, 0.8])), [0.002, -0.001, 0.0]) @ T_c
    factor = make_factor(method, s, t, FactorSettings(with_scale=with_scale, **SETTINGS))
    H, b, e = factor.linearize(T)
    assert factor.valid.sum() > 500 and e > 0
    assert e == pytest.approx(factor.error(T), rel=1e-12)
    g = _fd_gradient(factor, T, factor.dof)
    assert np.allclose(2 * b, g, rtol=1e-4, atol=1e-6 * np.abs(g).max()), (2 * b, g)
    assert np.allclose(H, H.T) and np.all(np.linalg.eigvalsh(H) > 0)


@pytest.mark.parametrize("method", list(FACTORS))
def test_h_is_half_the_hessian_at_zero_residual(prepared_pair, method):
    s, t, _ = prepared_pair
    # the target is the source itself moved by a known pose: at that pose every residual is zero
    T_true = tf.make_transform(tf.so3_exp(np.array([0.1, -0.2, 0.3])), [0.01, 0.02, -0.01])
    moved = PreparedCloud(tf.apply(T_true, s.points), k_neighbors=20)
    T = tf.translation_matrix(-moved.offset) @ T_true
    factor = make_factor(method, s, moved, FactorSettings(**SETTINGS))
    H, b, e = factor.linearize(T)
    assert np.all(factor.idx == np.arange(len(s))) and e < 1e-20
    h = 1e-4
    fd = np.zeros((6, 6))
    for k in range(6):
        for j in range(6):
            dk, dj = np.eye(6)[k] * h, np.eye(6)[j] * h
            fd[k, j] = (factor.error(factor.retract(T, dk + dj)) - factor.error(factor.retract(T, dk - dj))
                        - factor.error(factor.retract(T, -dk + dj)) + factor.error(factor.retract(T, -dk - dj))) / (4 * h * h)
    assert np.allclose(2 * H, fd, rtol=1e-3, atol=1e-6 * np.abs(fd).max())


def test_prepared_clouds_are_reused_and_agree_with_raw_input(bunny_pair):
    src, tgt, T_gt = bunny_pair
    init = tf.make_transform(tf.so3_exp(np.radians(3.0) * np.array([0.0, 1.0, 0.0]))) @ T_gt
    raw = register(src, tgt, "gicp", init=init, voxel_size=0.002, max_correspondence_distance=0.01)
    s = PreparedCloud.prepare(src, 0.002)
    t = PreparedCloud.prepare(tgt, 0.002)
    a = register(s, t, "gicp", init=init, max_correspondence_distance=0.01)
    tree, covs = t.tree, t.covariances
    b = register(s, t, "gicp", init=init, max_correspondence_distance=0.01)
    assert t.tree is tree and t.covariances is covs  # nothing rebuilt by the second call
    assert np.allclose(a.T_target_source, raw.T_target_source, atol=1e-9)
    assert np.array_equal(a.T_target_source, b.T_target_source)


def test_one_and_two_threads_give_the_same_pose(lidar_pair):
    src, tgt, T_gt = lidar_pair
    cfg = FineConfig(method="gicp", voxel_size=0.25, max_correspondence_distance=1.0)
    a = register(src, tgt, init=T_gt, config=cfg, num_threads=1)
    b = register(src, tgt, init=T_gt, config=cfg, num_threads=2)
    c = register(src, tgt, init=T_gt, config=cfg, num_threads=0)
    for other in (b, c):
        assert tf.transform_errors(a.T_target_source, other.T_target_source)["rotation_error_deg"] < 1e-9
