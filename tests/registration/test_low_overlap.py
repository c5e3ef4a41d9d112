"""Low-overlap pairs without sensor positions, from random poses (issue 10, item 6): solved where the
engine solves them, and never trusted when wrong where it does not (the LiDAR crops).

The bunny references are bun.conf's poses refined by plane-to-plane ICP: for bun270 the data settle
2.2 deg / 2.5 mm from bun.conf's pose (measured, bench/low_overlap.py), which is the reference's error,
not the registration's."""

import numpy as np
import pytest
from conftest import bunny_gt

from mapfuse.core import transforms as tf
from mapfuse.geometry.neighbors import NeighborIndex
from mapfuse.io import read_cloud
from mapfuse.registration import register, register_global
from mapfuse.synthetic.simulate import random_similarity


def _refined_reference(src, tgt, T_conf):
    return register(src, tgt, "plane2plane", init=T_conf, voxel_size=0.002,
                    max_correspondence_distance=0.005).T_target_source


@pytest.mark.parametrize("name", ["bun090.ply", "bun270.ply"])
def test_side_scans_90_deg_apart_are_solved_from_random_poses(data_dir, name):
    d = data_dir / "stanford_bunny_scans/data"
    src, tgt = read_cloud(d / name).points, read_cloud(d / "bun000.ply").points
    T_ref = _refined_reference(src, tgt, bunny_gt(data_dir, name, "bun000.ply"))
    rng = np.random.default_rng(7)
    solved = 0
    for _ in range(3):
        P = random_similarity(rng, np.pi, 0.2, (1.0, 1.0))
        g = register_global(tf.apply(P, src), tgt, with_scale=False)
        e = tf.transform_errors(g.T_target_source @ P, T_ref)
        right = e["rotation_error_deg"] < 2.0 and e["translation_error"] < 2 * g.voxel_size_target
        assert right or not g.trustworthy, (e, g.reason)  # never trusted when wrong
        solved += right and g.trustworthy
    # measured (bench/low_overlap.py, seed 0): 3 of 3 each; here bun270's first pose is refused
    # (overlap 0.32 < 0.45, 30 deg off), so not every pose is solved
    assert solved >= 1


def test_lidar_crops_with_little_overlap_are_never_trusted_wrong(lidar_pair):
    """The LiDAR pair cut by two half-spaces to 15-30 % of the points overlapping (5 % by area: the shared strip
    lies next to the sensor, where the points crowd): not solved (0 of 3 poses with either clique search;
    KISS-Matcher 0 of 3 too, bench/low_overlap.py), and refused every time. The greedy search's refusal
    escalates to the full-graph search (escalate_to_full), so both run here."""
    src, tgt, T = lidar_pair
    s_t = tf.apply(T, src.points)
    cut = float(np.median(s_t[:, 0]))
    s_keep = src.points[s_t[:, 0] > cut]
    for w in np.linspace(0.5, 30.0, 60):
        t_keep = tgt.points[tgt.points[:, 0] < cut + w]
        _, d2 = NeighborIndex(t_keep).nearest(tf.apply(T, s_keep))
        if 0.15 <= (d2 <= 0.25).mean() <= 0.30:
            break
    else:
        pytest.fail("no crop with 15-30 % overlap")
    _never_trusted_wrong(s_keep, t_keep, T, np.random.default_rng(11))


def _never_trusted_wrong(src, tgt, T, rng, poses=2):
    """Rigid global registration from ``poses`` random poses: right (< 2 deg, < 2 voxels) or refused."""
    for _ in range(poses):
        P = random_similarity(rng, np.pi, 20.0, (1.0, 1.0))
        g = register_global(tf.apply(P, src), tgt, with_scale=False)
        e = tf.transform_errors(g.T_target_source @ P, T)
        right = e["rotation_error_deg"] < 2.0 and e["translation_error"] < 2 * g.voxel_size_target
        assert right or not g.trustworthy, (e, g.reason)


def test_full_graph_clique_recovers_the_true_matches_among_outliers(lidar_pair):
    """Real LiDAR points: 150 true correspondences (the reference pose) hidden among 3,000 wrong ones;
    the largest clique of the whole compatibility graph is (nearly) the true set."""
    from mapfuse.registration.max_clique import compatibility, largest_cliques

    src, _, T = lidar_pair
    rng = np.random.default_rng(0)
    pts = src.points[rng.choice(len(src.points), 3150, replace=False)]
    s = pts.copy()
    t = tf.apply(T, pts) + rng.normal(scale=0.01, size=pts.shape)
    t[150:] = t[150:][rng.permutation(3000)]  # the other 3,000 matched to the wrong points
    cliques = largest_cliques(compatibility(s, t, 1.0, 1.0, 0.1), 4)
    true = int((cliques[0] < 150).sum())
    # the greedy growth (PMC's heuristic, not an exact search) measured 136 true + 3 wrong here
    assert true >= 130 and len(cliques[0]) - true <= 5


def _scanner_crops(lidar_pair, distance, angle, reach=12.0):
    """What two scanners of ``reach`` m (horizontal) would see from ``distance`` m apart, cut from the real
    LiDAR pair: the source keeps what lies near the first position, the target what lies near the second
    (both on a line through the sensor at ``angle`` rad, target frame). Occlusion is not simulated; the
    point density stays the real sensor's."""
    src, tgt, T = lidar_pair
    u = np.array([np.cos(angle), np.sin(angle), 0.0]) * distance / 2.0
    s_t = tf.apply(T, src.points)
    return (src.points[np.linalg.norm((s_t + u)[:, :2], axis=1) < reach],
            tgt.points[np.linalg.norm((tgt.points - u)[:, :2], axis=1) < reach], T)


def _area_overlap(src, tgt, T, voxel=0.25):
    """The source's overlap by area: its voxels (0.25 m) within 2 voxels of the target's, aligned."""
    from mapfuse.geometry.voxel import voxel_downsample

    _, d2 = NeighborIndex(voxel_downsample(tgt, voxel)).nearest(voxel_downsample(tf.apply(T, src), voxel))
    return float((d2 <= (2 * voxel) ** 2).mean())


@pytest.mark.parametrize("angle", [0.0, 1.6, 3.1])
def test_scans_from_scanners_20_m_apart_are_solved_and_trusted(lidar_pair, angle):
    """18-26 % overlap by area, no sensor positions: found and trusted from random poses (bench/low_overlap.py
    measured 6 of 6 and 20 of 20 over the three lines; the overlap is below min_overlap, so the low-overlap
    evidence - inlier RMSE, consensus, constraint - is what trusts them)."""
    src, tgt, T = _scanner_crops(lidar_pair, 20.0, angle)
    assert 0.15 <= _area_overlap(src, tgt, T) <= 0.30
    rng = np.random.default_rng(5)
    for _ in range(2):
        P = random_similarity(rng, np.pi, 20.0, (1.0, 1.0))
        g = register_global(tf.apply(P, src), tgt, with_scale=False)
        e = tf.transform_errors(g.T_target_source @ P, T)
        assert e["rotation_error_deg"] < 2.0 and e["translation_error"] < 2 * g.voxel_size_target, (e, g.reason)
        assert g.trustworthy, g.reason
        assert np.sqrt(g.fitness * g.coverage) < 0.45  # solved through the low-overlap path, not the old one


@pytest.mark.parametrize("angle", [0.0, 3.1])
def test_scans_from_scanners_21_m_apart_are_solved_by_the_full_graph_search(lidar_pair, angle):
    """12-18 % overlap by area: the greedy search's answer is refused (or wrong), the full-graph search it
    escalates to finds the pose, and its low-overlap evidence trusts it (measured 6 of 6 on these lines)."""
    src, tgt, T = _scanner_crops(lidar_pair, 21.0, angle)
    assert 0.10 <= _area_overlap(src, tgt, T) <= 0.20
    P = random_similarity(np.random.default_rng(5), np.pi, 20.0, (1.0, 1.0))
    g = register_global(tf.apply(P, src), tgt, with_scale=False)
    e = tf.transform_errors(g.T_target_source @ P, T)
    assert e["rotation_error_deg"] < 2.0 and e["translation_error"] < 2 * g.voxel_size_target, (e, g.reason)
    assert g.trustworthy, g.reason


def test_scans_from_scanners_21_m_apart_on_the_hardest_line_are_solved(lidar_pair):
    """12 % overlap by area on the line where a clique 1 deg from the truth used to be refined 8 deg off in one
    wide window and refused: narrowing windows keep it, and refinements from 3 deg / 1.5 voxels off come back
    to it, which trusts it although its overlap's constraint is small (0.007); at half the voxel the answer is
    polished (bench/low_overlap.py: 4 of 5 poses solved and trusted, the fifth refused)."""
    src, tgt, T = _scanner_crops(lidar_pair, 21.0, 1.6)
    assert 0.10 <= _area_overlap(src, tgt, T) <= 0.14
    P = random_similarity(np.random.default_rng(0), np.pi, 20.0, (1.0, 1.0))
    g = register_global(tf.apply(P, src), tgt, with_scale=False)
    e = tf.transform_errors(g.T_target_source @ P, T)
    assert e["rotation_error_deg"] < 2.0 and e["translation_error"] < 2 * g.voxel_size_target, (e, g.reason)
    assert g.trustworthy and g.low_overlap, g.reason


def test_a_stable_wrong_pose_is_refused(lidar_pair):
    """Scanners 24 m apart share nothing; from this pose the full-graph search's answer is 180 deg off yet a
    stable minimum (refinements from 3 deg / 1.5 voxels off return within 0.03 deg / 0.01 voxel): its
    overlapping points do not coincide closely enough (inlier RMSE 0.75 voxel) and a rival fits 76 % as well,
    so it is refused; stability alone would not have been enough (bench/low_overlap_evidence.py)."""
    src, tgt, T = _scanner_crops(lidar_pair, 24.0, 0.0)
    P = random_similarity(np.random.default_rng(0), np.pi, 20.0, (1.0, 1.0))
    g = register_global(tf.apply(P, src), tgt, with_scale=False)
    e = tf.transform_errors(g.T_target_source @ P, T)
    assert e["rotation_error_deg"] > 10.0  # wrong, as measured
    assert not g.trustworthy, g.reason


@pytest.mark.parametrize("distance, angle", [(21.0, 1.6), (22.0, 0.0), (24.0, 1.6)])
def test_scanner_crops_with_less_overlap_are_never_trusted_wrong(lidar_pair, distance, angle):
    """12 % on the hardest line (the second pose: 37 deg off, refused), 5-10 % (22 m: near misses 4-5 deg
    off whose overlap lets the pose turn) and no overlap at all (24 m): found or refused, never trusted when
    wrong (each refusal also runs the full-graph search)."""
    src, tgt, T = _scanner_crops(lidar_pair, distance, angle)
    _never_trusted_wrong(src, tgt, T, np.random.default_rng(0))


def test_low_overlap_answer_survives_the_coarse_to_fine_pipeline(lidar_pair):
    """The pipeline (georef's and `mapfuse register`'s) keeps a trusted low-overlap answer: 12-18 % overlap by
    area explains under 20 % of the source at the fine stage, which is no reason to refuse a pose the global
    stage's evidence vouched for and the refinement kept in place."""
    from mapfuse.registration import register_coarse_to_fine

    src, tgt, T = _scanner_crops(lidar_pair, 21.0, 3.1)
    P = random_similarity(np.random.default_rng(5), np.pi, 20.0, (1.0, 1.0))
    r = register_coarse_to_fine(tf.apply(P, src), tgt, with_scale=False)
    assert r.global_result.low_overlap and r.fine_result.fitness < 0.2
    e = tf.transform_errors(r.T_target_source @ P, T)
    assert r.trustworthy, r.reason
    assert e["rotation_error_deg"] < 1.0 and e["translation_error"] < 0.3, e
