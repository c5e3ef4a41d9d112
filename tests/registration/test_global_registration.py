"""Global registration with no initial guess and unknown scale, on real pairs."""

import numpy as np
import pytest

from mapfuse.core import transforms as tf
from mapfuse.core.errors import InputError
from mapfuse.registration import register_coarse_to_fine, register_global
from mapfuse.synthetic.simulate import random_similarity


def _errors_in_source_frame(T_est, P, T_gt):
    """Undo the known perturbation P (source' = P source) so the error reads in target units."""
    s = tf.sim3_decompose(T_est @ P)[0]
    e = tf.transform_errors(T_est @ P, T_gt)
    return e["rotation_error_deg"], e["translation_error"], s


def _check_pair(src_pts, tgt_pts, T_gt, seed, trials, fine_rot_deg, fine_trans):
    rng = np.random.default_rng(seed)
    extent = float(np.linalg.norm(tgt_pts.max(0) - tgt_pts.min(0)))
    for _ in range(trials):
        P = random_similarity(rng, np.pi, extent, (0.05, 20.0))
        moved = tf.apply(P, src_pts)
        g = register_global(moved, tgt_pts)
        rot, trans, s = _errors_in_source_frame(g.T_target_source, P, T_gt)
        assert g.trustworthy, g.reason
        assert rot < 5.0 and trans < 0.05 * extent, (rot, trans)
        r = register_coarse_to_fine(moved, tgt_pts)
        rot, trans, s = _errors_in_source_frame(r.T_target_source, P, T_gt)
        assert r.trustworthy, r.reason
        assert rot < fine_rot_deg and trans < fine_trans, (rot, trans)
        assert s == pytest.approx(1.0, rel=0.01)


def test_bunny_side_pair_unknown_pose_and_scale(bunny_pair):
    src, tgt, T_gt = bunny_pair
    _check_pair(src.points, tgt.points, T_gt, seed=11, trials=3, fine_rot_deg=0.5, fine_trans=0.002)


def test_aerial_view_against_side_map(data_dir, bunny_side_union):
    """top2 (the bunny seen from above, like a drone) against the side scans fused into one 'ground' map."""
    from conftest import bunny_gt

    from mapfuse.io import read_cloud

    src = read_cloud(data_dir / "stanford_bunny_scans/data/top2.ply").points
    T_gt = bunny_gt(data_dir, "top2.ply", "bun000.ply")
    _check_pair(src, bunny_side_union.points, T_gt, seed=12, trials=3, fine_rot_deg=0.5, fine_trans=0.002)


def test_second_aerial_view_against_one_side_scan(data_dir):
    """top3, another view from above, against the single front scan bun000 (61 % of top3 within 1 mm of it)."""
    from conftest import bunny_gt

    from mapfuse.io import read_cloud

    d = data_dir / "stanford_bunny_scans/data"
    src, tgt = read_cloud(d / "top3.ply").points, read_cloud(d / "bun000.ply").points
    T_gt = bunny_gt(data_dir, "top3.ply", "bun000.ply")
    _check_pair(src, tgt, T_gt, seed=21, trials=3, fine_rot_deg=0.5, fine_trans=0.002)


def test_lidar_pair_unknown_pose_and_scale(lidar_pair):
    src, tgt, T_gt = lidar_pair
    # the reference T itself is ~1.5 cm / 0.2 deg uncertain
    _check_pair(src.points, tgt.points, T_gt, seed=13, trials=2, fine_rot_deg=0.6, fine_trans=0.1)


def test_rigid_global_without_scale(lidar_pair):
    src, tgt, T_gt = lidar_pair
    P = tf.make_transform(tf.so3_exp([0.3, -2.0, 0.8]), [30.0, -12.0, 4.0])
    g = register_global(tf.apply(P, src.points), tgt.points, with_scale=False)
    rot, trans, s = _errors_in_source_frame(g.T_target_source, P, T_gt)
    assert g.trustworthy and rot < 5.0 and trans < 2.0 and s == pytest.approx(1.0, abs=1e-9)


def test_bad_initial_guess_is_overruled(lidar_pair):
    """A rough fix off by tens of metres, tens of degrees and tens of percent in scale."""
    src, tgt, T_gt = lidar_pair
    bad = tf.make_transform(tf.so3_exp([0, 0, np.radians(35)]), [25.0, -15.0, 3.0], scale=1.3) @ T_gt
    r = register_coarse_to_fine(src, tgt, init=bad)
    rot, trans, s = _errors_in_source_frame(r.T_target_source, np.eye(4), T_gt)
    assert r.trustworthy and rot < 0.6 and trans < 0.1 and s == pytest.approx(1.0, rel=0.01)
    assert r.chosen == "global"


def test_non_overlapping_clouds_are_not_trusted(data_dir, lidar_pair):
    """The bunny against a street scan: whatever the search finds must not be called a success."""
    from mapfuse.io import read_cloud

    bunny = read_cloud(data_dir / "stanford_bunny_scans/data/bun000.ply").points
    _, tgt, _ = lidar_pair
    r = register_coarse_to_fine(bunny, tgt.points)
    assert not r.trustworthy


def test_too_small_input():
    with pytest.raises(InputError, match="at least 20"):
        register_global(np.random.default_rng(0).normal(size=(10, 3)), np.zeros((100, 3)))


def test_aerial_view_against_one_side_scan_is_never_confidently_wrong(data_dir):
    """top2 -> bun000 alone: only ~8 % of top2 lies within 2 mm of bun000, and wrong poses fit the
    coarse geometry better than the true one. mapfuse must then either find the pose or say that it
    cannot, never return a trusted wrong pose - with an unknown scale (where a shrunken source covering
    part of the target is the typical wrong answer) and rigidly."""
    from conftest import bunny_gt

    from mapfuse.io import read_cloud

    d = data_dir / "stanford_bunny_scans/data"
    src, tgt = read_cloud(d / "top2.ply").points, read_cloud(d / "bun000.ply").points
    T_gt = bunny_gt(data_dir, "top2.ply", "bun000.ply")
    rng = np.random.default_rng(4)
    for k in range(8):
        P = random_similarity(rng, np.pi, 0.3, (0.05, 20.0) if k < 6 else (1.0, 1.0))
        g = register_global(tf.apply(P, src), tgt, with_scale=k < 6)
        rot, _, _ = _errors_in_source_frame(g.T_target_source, P, T_gt)
        assert rot < 5.0 or not g.trustworthy, (k, rot, g.reason)


def test_initial_guess_alone_when_global_finds_nothing(lidar_pair, monkeypatch):
    """If the global stage cannot produce any candidate, a user's guess is still refined (not discarded)."""
    import mapfuse.registration.pipeline as pipeline
    from mapfuse.core.errors import RegistrationError

    def no_candidates(*args, **kwargs):
        raise RegistrationError("global registration found no consistent correspondences at any scale")

    monkeypatch.setattr(pipeline, "register_global", no_candidates)
    src, tgt, T_gt = lidar_pair
    guess = tf.make_transform(tf.so3_exp([0, 0, np.radians(3)]), [0.4, -0.3, 0.0]) @ T_gt
    r = register_coarse_to_fine(src, tgt, init=guess, with_scale=False)
    rot, trans, _ = _errors_in_source_frame(r.T_target_source, np.eye(4), T_gt)
    assert r.chosen == "initial_guess" and r.global_result is None and rot < 0.6 and trans < 0.1
    with pytest.raises(RegistrationError, match="no consistent"):
        register_coarse_to_fine(src, tgt)


def test_feature_matching_takes_the_configs_thread_count(bunny_pair):
    """Real FPFH features of bun045 / bun000: the matches are the same on 1, 2 and every core (num_threads 0)."""
    from scipy.spatial import cKDTree

    from mapfuse.geometry.voxel import voxel_downsample
    from mapfuse.registration.candidates import nearest_both_ways, top_k_both_ways
    from mapfuse.registration.features import fpfh, match_features

    src, tgt, _ = bunny_pair
    a, b = voxel_downsample(src.points, 0.004), voxel_downsample(tgt.points, 0.004)
    fa, fb = fpfh(a, 0.02, 0.01), fpfh(b, 0.02, 0.01)
    tree = cKDTree(fb)
    for fn in (lambda n: top_k_both_ways(fa, fb, 3, tree, n), lambda n: nearest_both_ways(fa, fb, tree, n),
               lambda n: match_features(fa, fb, True, 0.95, None, tree, n)):
        one, two, every = fn(1), fn(2), fn(0)
        assert len(one[0]) > 100
        for other in (two, every):
            assert np.array_equal(one[0], other[0]) and np.array_equal(one[1], other[1])
