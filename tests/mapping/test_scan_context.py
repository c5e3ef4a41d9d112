"""Scan Context on a real outdoor LiDAR scan (lidar_pair_koide_gicp), rotated in yaw."""

from __future__ import annotations

import numpy as np
import pytest

from mapfuse.core import transforms as tf
from mapfuse.core.errors import InputError
from mapfuse.mapping.scan3d.scan_context import ScanContextConfig, scan_context, scan_context_distance, shift_to_yaw


@pytest.fixture(scope="module")
def scan(lidar_pair):
    return lidar_pair[0].points


def _yawed(points, deg):
    return tf.apply(tf.make_transform(tf.euler_zyx_to_matrix(0, 0, np.deg2rad(deg))), points)


def test_yaw_by_whole_sectors_is_an_exact_column_shift(scan):
    cfg = ScanContextConfig()
    a = scan_context(scan, cfg)
    b = scan_context(_yawed(scan, 36.0 + 3.0), cfg)  # 6.5 sectors: bins cut mid-sector, no edge effects
    d, shift = scan_context_distance(a, b)
    assert d < 0.1
    assert shift_to_yaw(shift, cfg.sectors) == pytest.approx(np.deg2rad(-39.0), abs=np.deg2rad(6.0))
    np.testing.assert_allclose(a.ring_key, b.ring_key, atol=0.05)  # the ring key ignores yaw


@pytest.mark.parametrize("deg", [90.0, -150.0, 200.0])
def test_distance_is_rotation_invariant_and_finds_the_yaw(scan, deg):
    cfg = ScanContextConfig()
    a = scan_context(scan, cfg)
    b = scan_context(_yawed(scan, deg), cfg)
    d, shift = scan_context_distance(a, b)
    assert d < 0.1
    err = (shift_to_yaw(shift, cfg.sectors) + np.deg2rad(deg) + np.pi) % (2 * np.pi) - np.pi
    assert abs(err) <= np.deg2rad(6.0)


def test_another_place_is_farther_than_the_same_place_rotated(scan):
    cfg = ScanContextConfig()
    a = scan_context(scan, cfg)
    same = scan_context_distance(a, scan_context(_yawed(scan, 90.0), cfg))[0]
    moved = scan.copy()
    moved[:, :2] -= np.array([25.0, 10.0])  # the sensor 27 m away in the same scene
    other = scan_context_distance(a, scan_context(moved, cfg))[0]
    assert other > same + 0.1


def test_too_few_points(scan):
    with pytest.raises(InputError, match="at least"):
        scan_context(scan[:10])
