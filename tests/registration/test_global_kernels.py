"""The compiled kernels of the global stage compute what their reference definitions do, on real scans."""

import numpy as np

from mapfuse.geometry.neighbors import local_covariances, normals_from_covariances
from mapfuse.geometry.voxel import voxel_downsample
from mapfuse.registration.candidates import greedy_cliques, robust_similarity
from mapfuse.registration.features import feature_neighbours, fpfh, match_features


def _coarse(points, parts=30.0):
    c = points - points.mean(axis=0)
    voxel = float(np.sqrt(np.mean(np.sum(c * c, axis=1)))) / parts
    return voxel_downsample(c, voxel), voxel


def test_fused_fpfh_normals_are_those_of_the_radius_covariances(lidar_pair):
    """fpfh() estimates its normals from the feature radius search; the features must equal those made
    from geometry.local_covariances' normals (its own radius search) on the real LiDAR scan."""
    src, _, _ = lidar_pair
    pts, voxel = _coarse(src.points)
    normals, _ = normals_from_covariances(local_covariances(pts - pts.mean(axis=0), radius=2.5 * voxel))
    fused = fpfh(pts, 5 * voxel, 2.5 * voxel)
    given = fpfh(pts, 5 * voxel, 2.5 * voxel, normals=normals)
    assert fused.shape == (len(pts), 33)
    # normals of line-like neighbourhoods (two eigenvalues ~0: scan lines) are ill-defined and may turn
    # by ~1e-4 rad between the two summation orders; every other point's feature is the same
    same = np.abs(fused - given).max(axis=1) < 1e-9
    assert same.mean() > 0.9, same.mean()
    # each sub-histogram sums to 100 (PCL's scaling), except on points with no neighbour in the radius
    sums = fused.reshape(len(pts), 3, 11).sum(axis=2)
    assert np.isclose(sums, 100.0).all(axis=1).mean() > 0.99


def test_greedy_cliques_are_maximal_cliques_of_the_bunny_matches(bunny_pair):
    """Each greedy clique on the real bunny pair's match-consistency graph is a clique that no other
    match extends, and the largest holds the pair's consensus (hundreds of matches)."""
    src, tgt, _ = bunny_pair
    (s, voxel), (t, _) = _coarse(src.points), _coarse(tgt.points)
    f_s, f_t = fpfh(s, 5 * voxel, 2.5 * voxel), fpfh(t, 5 * voxel, 2.5 * voxel)
    si, ti = match_features(f_s, f_t, True, 0.95, 1000, neighbours=feature_neighbours(f_s, f_t))
    a, b = s[si], t[ti]
    ls = np.linalg.norm(a[:, None] - a[None], axis=2)
    lt = np.linalg.norm(b[:, None] - b[None], axis=2)
    adj = np.abs(lt - ls) <= 2 * 1.5 * voxel
    np.fill_diagonal(adj, False)
    cliques = greedy_cliques(adj, 5)
    assert len(cliques) == 5 and len(cliques[0]) > 100
    for c in cliques:
        sub = adj[np.ix_(c, c)]
        assert sub.sum() == len(c) * (len(c) - 1)  # every pair consistent
        assert not np.any(adj[:, c].all(axis=1))  # maximal: no match agrees with all of them
    found = robust_similarity(a, b, 1.0, 1.0, 1.5 * voxel, False)
    assert len(found[0][1]) >= len(cliques[0]) * 0.9
