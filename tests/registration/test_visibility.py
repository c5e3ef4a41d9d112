"""Free-space consistency on real scans: true alignments agree with what each sensor saw, wrong ones do not."""

import numpy as np
import pytest
from conftest import bunny_gt

from mapfuse.core import transforms as tf
from mapfuse.core.errors import InputError
from mapfuse.io import read_cloud
from mapfuse.registration import (
    FineConfig,
    GlobalConfig,
    register_coarse_to_fine,
    register_global,
)
from mapfuse.registration.fine import voxel_downsample
from mapfuse.registration.visibility import RangeImage, alignment_violation
from mapfuse.synthetic.simulate import random_similarity

# the Cyberware scanner looks along -z from +z in every scan's own frame (checked: normals oriented to
# +z agree between overlapping scans for >= 99 % of their shared points)
SCANNER = (0.0, 0.0, 1.0)


def _bunny(data_dir, name):
    return read_cloud(data_dir / "stanford_bunny_scans/data" / name).points


@pytest.mark.parametrize("name", ["bun045.ply", "bun090.ply", "top2.ply", "top3.ply"])
def test_true_bunny_alignments_respect_free_space(data_dir, name):
    src, tgt = voxel_downsample(_bunny(data_dir, name), 0.002), voxel_downsample(_bunny(data_dir, "bun000.ply"), 0.002)
    v = alignment_violation(bunny_gt(data_dir, name, "bun000.ply"), src, tgt, SCANNER, SCANNER, tolerance=0.004)
    assert v < 0.04, v


def test_wrong_low_overlap_poses_contradict_free_space(data_dir):
    """The poses the overlap-only search finds for top2 -> bun000 lay the top view through space that
    bun000's scanner saw as empty; they fit more points than the truth, so only this tells them apart."""
    src, tgt = _bunny(data_dir, "top2.ply"), _bunny(data_dir, "bun000.ply")
    T_gt = bunny_gt(data_dir, "top2.ply", "bun000.ply")
    sd, td = voxel_downsample(src, 0.002), voxel_downsample(tgt, 0.002)
    rng = np.random.default_rng(4)
    for _ in range(2):
        P = random_similarity(rng, np.pi, 0.3, (0.1, 10.0))
        T = register_global(tf.apply(P, src), tgt).T_target_source @ P  # no viewpoints: overlap only
        assert tf.transform_errors(T, T_gt)["rotation_error_deg"] > 10.0  # the search is wrong here ...
        assert alignment_violation(T, sd, td, SCANNER, SCANNER, tolerance=0.004) > 0.10  # ... and this shows it


def test_lidar_sweep_free_space(lidar_pair):
    """The sensor is the origin of each sweep; 'no return' zeros are ignored, not counted as seen."""
    src, tgt, T = lidar_pair
    sd, td = voxel_downsample(src.points, 0.25), voxel_downsample(tgt.points, 0.25)
    good = alignment_violation(T, sd, td, (0, 0, 0), (0, 0, 0), tolerance=0.5)
    for wrong in (tf.make_transform(tf.so3_exp([0, 0, np.radians(10)]), [0, 0, 0]) @ T,
                  tf.make_transform(np.eye(3), [2.0, 0, 0]) @ T):
        assert alignment_violation(wrong, sd, td, (0, 0, 0), (0, 0, 0), tolerance=0.5) > 2.5 * good
    assert good < 0.06


def test_low_overlap_pair_with_scanner_positions_rigid(data_dir):
    """top2 -> bun000 (8 % overlap) with both scanners known and the scale known: oriented pair
    hypotheses put the true pose among the candidates and free space picks it (measured on the bench's
    20 poses: found in all, 15 trusted, the rest refused as ambiguous; these 3 are all trusted)."""
    src, tgt = _bunny(data_dir, "top2.ply"), _bunny(data_dir, "bun000.ply")
    T_gt = bunny_gt(data_dir, "top2.ply", "bun000.ply")
    rng = np.random.default_rng(1)
    for _ in range(3):
        P = random_similarity(rng, np.pi, 0.3, (1.0, 1.0))
        vp = tuple(tf.apply(P, np.array([SCANNER]))[0])  # the viewpoint moves with its cloud
        g = register_global(tf.apply(P, src), tgt, with_scale=False, source_viewpoint=vp, target_viewpoint=SCANNER)
        e = tf.transform_errors(g.T_target_source @ P, T_gt)
        assert g.trustworthy, g.reason
        assert e["rotation_error_deg"] < 1.0 and e["translation_error"] < 0.002, e


def test_low_overlap_pair_with_scanner_positions_unknown_scale(data_dir):
    """The same pair with an unknown scale in [0.05, 20]: a shrunken source then fits better than the
    truth (fitness 0.62 vs 0.20), so not every pose is found (measured 4 of 6); what matters is that a
    found pose is accurate after the fine stage and a missed one is refused, never trusted wrong."""
    src, tgt = _bunny(data_dir, "top2.ply"), _bunny(data_dir, "bun000.ply")
    T_gt = bunny_gt(data_dir, "top2.ply", "bun000.ply")
    extent = float(np.linalg.norm(tgt.max(0) - tgt.min(0)))
    rng = np.random.default_rng(5)
    found = 0
    for _ in range(6):
        P = random_similarity(rng, np.pi, extent, (0.05, 20.0))
        vp = tuple(tf.apply(P, np.array([SCANNER]))[0])
        r = register_coarse_to_fine(tf.apply(P, src), tgt,
                                    global_config=GlobalConfig(source_viewpoint=vp, target_viewpoint=SCANNER))
        e = tf.transform_errors(r.T_target_source @ P, T_gt)
        right = e["rotation_error_deg"] < 1.0 and e["translation_error"] < 0.002 and e["scale_error"] < 0.01
        assert right or not r.trustworthy, (e, r.reason)
        found += right and r.trustworthy
    assert found >= 3


def test_viewpoints_keep_true_solutions(data_dir, lidar_pair):
    src, tgt = _bunny(data_dir, "bun045.ply"), _bunny(data_dir, "bun000.ply")
    T_gt = bunny_gt(data_dir, "bun045.ply", "bun000.ply")
    P = random_similarity(np.random.default_rng(8), np.pi, 0.3, (0.05, 20.0))
    vp = tuple(tf.apply(P, np.array([SCANNER]))[0])
    res = register_coarse_to_fine(tf.apply(P, src), tgt, global_config=GlobalConfig(source_viewpoint=vp,
                                                                                   target_viewpoint=SCANNER))
    e = tf.transform_errors(res.T_target_source @ P, T_gt)
    assert res.trustworthy, res.reason
    assert e["rotation_error_deg"] < 0.5 and e["translation_error"] < 0.002 and e["scale_error"] < 0.01
    assert res.free_space_violation < 0.04

    s, t, T = lidar_pair
    g = register_global(s, t, with_scale=False, source_viewpoint=(0, 0, 0), target_viewpoint=(0, 0, 0))
    assert g.trustworthy and tf.transform_errors(g.T_target_source, T)["rotation_error_deg"] < 5.0


def test_bad_viewpoints():
    pts = np.random.default_rng(0).normal(size=(200, 3))
    with pytest.raises(InputError, match="3 finite numbers"):
        alignment_violation(np.eye(4), pts, pts, (0.0, 1.0), None)
    with pytest.raises(InputError, match="3 finite numbers"):
        register_global(pts, pts, target_viewpoint=(0.0, np.nan, 1.0))
    with pytest.raises(InputError, match="3 finite numbers"):
        FineConfig(source_viewpoint=(0.0, 0.0, np.inf)).validate()
    with pytest.raises(InputError, match="at the viewpoint"):
        RangeImage(np.zeros((10, 3)), (0.0, 0.0, 0.0))


def test_no_return_zeros_are_not_contradictions(lidar_pair):
    """Zeros written for 'no return' lie at the sensor; moved by the alignment they must not count."""
    src, tgt, T = lidar_pair
    sd, td = voxel_downsample(src.points, 0.25), voxel_downsample(tgt.points, 0.25)
    base = alignment_violation(T, sd, td, (0, 0, 0), (0, 0, 0), tolerance=0.5)
    with_zeros = np.vstack([sd, np.zeros((len(sd) // 10, 3))])  # 10 % no-return points
    assert alignment_violation(T, with_zeros, td, (0, 0, 0), (0, 0, 0), tolerance=0.5) == pytest.approx(base)


def _scaled_with_viewpoints(data_dir, name: str, scale: float, seed: int):
    """``name`` -> bun000 moved by a random pose (``seed``) and scaled by ``scale``, both scanners known, unknown
    scale: the global result and its errors against bun.conf."""
    src, tgt = _bunny(data_dir, name), _bunny(data_dir, "bun000.ply")
    P = tf.make_transform(scale=scale) @ random_similarity(np.random.default_rng(seed), np.pi, 0.3, (1.0, 1.0))
    vp = tuple(tf.apply(P, np.array([SCANNER]))[0])
    g = register_global(tf.apply(P, src), tgt, source_viewpoint=vp, target_viewpoint=SCANNER)
    return g, tf.transform_errors(g.T_target_source @ P, bunny_gt(data_dir, name, "bun000.ply"))


def test_scale_scan_with_viewpoints_stops_at_a_decisive_hypothesis(data_dir):
    """With viewpoints and an unknown scale on a wide overlap (bun045 -> bun000, scaled by 7.3), the scan
    over scale hypotheses starts at the extent-ratio prior and stops once one is decisive: fewer
    hypotheses tried than configured, and the answer is trusted with its scale within 1 % (issue 10)."""
    g, e = _scaled_with_viewpoints(data_dir, "bun045.ply", 7.3, 3)
    assert g.trustworthy, g.reason
    assert e["rotation_error_deg"] < 2.0 and e["translation_error"] < 0.005 and e["scale_error"] < 0.01
    tried = {h["scale_hypothesis"] for h in g.scale_hypotheses}
    assert len(tried) < GlobalConfig().scale_hypotheses


def _bench_scaled_poses(extent, n_pairs_before, n_poses):
    """bench/global_viewpoints_scale.py's (bench/run.py's) draws for the pair after ``n_pairs_before`` others."""
    rng = np.random.default_rng(2026)
    draws = []
    for pair in range(n_pairs_before + 1):
        for _ in range(n_poses):
            P = random_similarity(rng, np.pi, extent, (1.0, 1.0))
            draws.append((P, float(np.exp(rng.uniform(np.log(0.05), np.log(20.0))))))
    return draws[n_pairs_before * n_poses:]


def test_unknown_scale_with_viewpoints_refuses_an_unpinned_scale(data_dir):
    """top2 -> bun000 (8 % overlap), both scanners known, unknown scale: the bench's 20-pose pose 10 was trusted
    166 deg off with its scale 41 % off (a neighbouring scale hypothesis' answer on a sliver of overlap). Its
    scale is not pinned down (refinements from 5 % off drift 9 %), so it must be refused; pose 1, right, stays
    trusted (its refinements return within 1.1 %)."""
    src, tgt = _bunny(data_dir, "top2.ply"), _bunny(data_dir, "bun000.ply")
    T_gt = bunny_gt(data_dir, "top2.ply", "bun000.ply")
    extent = float(np.linalg.norm(tgt.max(0) - tgt.min(0)))
    draws = _bench_scaled_poses(extent, 2, 20)  # after the bench's LiDAR and bun045 pairs
    # the search over every scale hypothesis, with the full screening share for three of them, is the one that
    # trusted pose 10 (the default climb no longer reaches that answer: checked below as well)
    every_hypothesis = {"scale_search": "all", "verify_full_hypotheses": 3}
    outcomes = {}
    for pose, overrides in ((10, every_hypothesis), (1, every_hypothesis), (10, {}), (1, {})):
        P, s = draws[pose]
        S = tf.make_transform(scale=s)
        g = register_global(tf.apply(P, src) * s, tgt, source_viewpoint=tuple(tf.apply(S @ P, np.array([SCANNER]))[0]),
                            target_viewpoint=SCANNER, **overrides)
        e = tf.transform_errors(g.T_target_source @ S @ P, T_gt)
        outcomes[pose, bool(overrides)] = (e["rotation_error_deg"] < 5.0 and e["translation_error"] < 0.05 * extent, g, e)
    right, g, e = outcomes[10, True]
    assert right or (not g.trustworthy and "scale not pinned" in g.reason), (e, g.reason)
    right, g, e = outcomes[10, False]
    assert right or not g.trustworthy, (e, g.reason)
    for search in (True, False):
        right, g, e = outcomes[1, search]
        assert right and g.trustworthy, (e, g.reason)
        assert e["scale_error"] < 0.01  # a trusted Sim(3)'s scale within 1 % (issue 10 item 7)


def test_scale_climb_stops_at_a_clear_peak_and_searches_past_a_flat_one():
    """global_._climb on made-up score curves (no real data has a chosen prior error): started four hypotheses
    below a clear peak it walks up to it and stops one past it; on a curve with no clear peak it visits all."""
    from mapfuse.registration.global_search import _climb

    def run(scores, start):
        seen = []

        def evaluate(k):
            seen.append(k)
            return scores[k]
        _climb(evaluate, len(scores), start, 1, 1.3, lambda: False)
        return seen

    floor_then_peak = [0.15, 0.13, 0.17, 0.28, 0.85, 0.30, 0.12, 0.11, 0.10]  # a noisy floor, then the true scale
    seen = run(floor_then_peak, 0)
    assert seen[:5] == [0, 1, 2, 3, 4] and set(seen) == {0, 1, 2, 3, 4, 5}
    assert run(floor_then_peak, 4) == [4, 3, 5]
    flat = [0.15, 0.14, 0.16, 0.15, 0.14, 0.16, 0.15, 0.15, 0.14]
    assert sorted(run(flat, 4)) == list(range(9))
    assert run([None, 0.5, 0.2], 2) == [2, 1, 0]  # a hypothesis without candidates scores below any other


def test_scale_climb_with_viewpoints_tries_few_hypotheses(data_dir):
    """top2 -> bun000 (8 % overlap, no decisive hypothesis), both scanners known, unknown scale 3.1: the climb
    from the extent-ratio prior evaluates 3 to 5 of the 9 scale hypotheses and the answer is right and trusted
    with its scale within 1 %."""
    g, e = _scaled_with_viewpoints(data_dir, "top2.ply", 3.1, 1)
    assert g.trustworthy, g.reason
    assert e["rotation_error_deg"] < 5.0 and e["scale_error"] < 0.01
    tried = {h["scale_hypothesis"] for h in g.scale_hypotheses}
    assert 3 <= len(tried) <= 5
