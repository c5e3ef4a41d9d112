"""Transform helpers: synthetic values by nature (pure maths, no data involved)."""

import numpy as np
import pytest

from mapfuse.core import transforms as tf
from mapfuse.core.alignment import umeyama
from mapfuse.core.errors import InputError


def test_quaternion_orders_round_trip():
    R = tf.so3_exp([0.3, -0.2, 0.9])
    q_xyzw = tf.matrix_to_quat(R, "xyzw")
    q_wxyz = tf.matrix_to_quat(R, "wxyz")
    assert np.allclose(q_wxyz, tf.convert_quat(q_xyzw, "xyzw", "wxyz"))
    assert np.allclose(tf.quat_to_matrix(q_wxyz, "wxyz"), R)
    assert np.allclose(tf.quat_to_matrix(q_xyzw, "xyzw"), R)
    with pytest.raises(InputError):
        tf.quat_to_matrix(q_xyzw, "zyxw")


def test_sim3_invert_compose_apply():
    T = tf.make_transform(tf.so3_exp([0.1, 0.5, -0.3]), [4.0, -2.0, 1.0], scale=2.5)
    p = np.random.default_rng(0).normal(size=(10, 3))
    assert np.allclose(tf.apply(tf.invert(T), tf.apply(T, p)), p)
    assert np.allclose(tf.compose(T, tf.invert(T)), np.eye(4))
    s, R, t = tf.sim3_decompose(T)
    assert s == pytest.approx(2.5) and np.allclose(R @ R.T, np.eye(3))


def test_euler_zyx_matches_rz_ry_rx():
    ax, ay, az = 0.1, -0.4, 1.2
    R = tf.euler_zyx_to_matrix(ax, ay, az)
    Rx = tf.so3_exp([ax, 0, 0])
    Ry = tf.so3_exp([0, ay, 0])
    Rz = tf.so3_exp([0, 0, az])
    assert np.allclose(R, Rz @ Ry @ Rx)
    assert np.allclose(tf.matrix_to_euler_zyx(R), [ax, ay, az])


def test_so3_log_exp_and_rotation_error():
    w = np.array([0.2, -0.1, 0.05])
    assert np.allclose(tf.so3_log(tf.so3_exp(w)), w)
    assert tf.rotation_error_deg(tf.so3_exp([0, 0, np.radians(7)]), np.eye(3)) == pytest.approx(7.0)


def test_umeyama_recovers_similarity():
    rng = np.random.default_rng(1)
    T = tf.make_transform(tf.so3_exp([0.4, 0.2, -1.0]), [1, 2, 3], scale=0.37)
    p = rng.normal(size=(50, 3))
    est = umeyama(p, tf.apply(T, p), with_scale=True)
    assert np.allclose(est, T, atol=1e-9)
