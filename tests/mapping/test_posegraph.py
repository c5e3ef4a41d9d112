"""Pose-graph I/O and optimisation on real graphs (parking-garage.g2o) and gtsam's own data sets."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mapfuse.core import transforms as tf
from mapfuse.core.errors import FileFormatError
from mapfuse.mapping.posegraph import Edge, optimize, read_posegraph, write_g2o

gtsam = pytest.importorskip("gtsam")
GTSAM_DATA = Path(gtsam.__file__).parent / "Data"


@pytest.fixture(scope="session")
def garage_path(data_dir):
    return data_dir / "laser2d_radish_freiburg_slam_eval/g2o/parking-garage.g2o"


@pytest.fixture(scope="session")
def garage(garage_path):
    return read_posegraph(garage_path)


def _gtsam_lm(graph, values):
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(100)
    p.setRelativeErrorTol(1e-8)
    p.setAbsoluteErrorTol(1e-8)
    return gtsam.LevenbergMarquardtOptimizer(graph, values, p).optimize()


def test_parking_garage_reaches_gtsam_lm_cost(garage, garage_path):
    assert (len(garage.poses), len(garage.edges)) == (1661, 6275)
    ours = optimize(garage)
    g, v = gtsam.readG2o(str(garage_path), True)
    g.add(gtsam.PriorFactorPose3(0, v.atPose3(0), gtsam.noiseModel.Diagonal.Variances(
        np.array([1e-6, 1e-6, 1e-6, 1e-4, 1e-4, 1e-4]))))
    direct = g.error(_gtsam_lm(g, v))
    assert ours.final_cost == pytest.approx(direct, rel=1e-6)
    assert ours.final_cost < 1e-3 * ours.initial_cost


def test_toro_2d_graph_reaches_gtsam_lm_cost():
    path = GTSAM_DATA / "w100.graph"
    ours = optimize(read_posegraph(path))
    g, v = gtsam.load2D(str(path), None, 0, False, True, gtsam.NoiseFormat.NoiseFormatTORO)
    g.add(gtsam.PriorFactorPose2(0, v.atPose2(0), gtsam.noiseModel.Diagonal.Variances(np.array([1e-6, 1e-6, 1e-8]))))
    assert ours.final_cost == pytest.approx(g.error(_gtsam_lm(g, v)), rel=1e-6)


def test_sphere2500_without_vertices_converges_near_its_ground_truth():
    noisy = read_posegraph(GTSAM_DATA / "sphere2500.txt")  # edges only: initial poses chained
    truth = read_posegraph(GTSAM_DATA / "sphere2500_groundtruth.txt")
    res = optimize(noisy)
    keys = sorted(truth.poses)
    est = np.array([res.graph.poses[k][:3, 3] for k in keys])
    ref = np.array([truth.poses[k][:3, 3] for k in keys])
    init = np.array([noisy.poses[k][:3, 3] for k in keys])
    err = np.linalg.norm(est - ref, axis=1)
    # measured: median 1.96 m after vs 6.89 m for the chained initial poses (edge noise ~0.3 m)
    assert np.median(err) < 0.35 * np.median(np.linalg.norm(init - ref, axis=1))


@pytest.mark.parametrize("batch", [1, 100])
def test_isam2_matches_batch_lm(garage, batch):
    """Vertex by vertex (online) and 100 vertices per update (a batch file) reach LM's result."""
    lm = optimize(garage, "lm")
    isam = optimize(garage, "isam2", isam2_batch=batch)
    assert isam.iterations <= -(-len(garage.poses) // batch) + 10  # one update per batch, a few to finish
    d = [np.linalg.norm(lm.graph.poses[k][:3, 3] - isam.graph.poses[k][:3, 3]) for k in garage.poses]
    assert np.max(d) < 0.05
    assert isam.final_cost == pytest.approx(lm.final_cost, rel=0.05)


def _with_wrong_loops(graph, n, robust, seed=0):
    rng = np.random.default_rng(seed)
    g = type(graph)(graph.dim, dict(graph.poses), list(graph.edges))
    keys = sorted(g.poses)
    # weighted like the graph's own loop edges; a wrong place match lands metres off and turned
    info = next(e.information for e in graph.edges if abs(e.j - e.i) > 1)
    for _ in range(n):
        i, j = rng.choice(keys, 2, replace=False)
        wrong = tf.make_transform(tf.euler_zyx_to_matrix(0, 0, rng.uniform(-1, 1)), rng.uniform(-5, 5, 3))
        g.edges.append(Edge(int(i), int(j), wrong, info, "loop", robust, 1.0))
    return g


def test_cauchy_kernel_keeps_the_result_against_wrong_loops(garage):
    """Measured by how well the result still satisfies the graph's real edges (their gtsam cost).

    Positions are no measure here: the garage's rotation information is weak (about 1 rad sigma per
    edge), so even a correct graph can swing far at little cost.
    """
    from mapfuse.mapping.posegraph import PoseGraph, to_gtsam

    def real_cost(res):
        fg, v = to_gtsam(PoseGraph(garage.dim, res.graph.poses, garage.edges))
        return fg.error(v)

    clean = real_cost(optimize(garage))
    plain = real_cost(optimize(_with_wrong_loops(garage, 20, "none")))
    robust = real_cost(optimize(_with_wrong_loops(garage, 20, "cauchy")))
    # measured: clean 0.63, 20 wrong loops plain 6322, with Cauchy 2.75
    assert plain > 100 * clean
    assert robust < 10 * clean


def test_g2o_roundtrip_and_missing_vertex(garage, tmp_path):
    out = tmp_path / "g.g2o"
    write_g2o(out, garage)
    back = read_posegraph(out)
    assert len(back.poses) == len(garage.poses) and len(back.edges) == len(garage.edges)
    k = sorted(garage.poses)[100]
    np.testing.assert_allclose(back.poses[k], garage.poses[k], atol=1e-12)
    np.testing.assert_allclose(back.edges[7].information, garage.edges[7].information, rtol=1e-12)
    lines = out.read_text().splitlines()
    missing = [ln for ln in lines if not ln.startswith(f"VERTEX_SE3:QUAT {k} ")]
    (tmp_path / "m.g2o").write_text("\n".join(missing) + "\n")
    with pytest.raises(FileFormatError, match=f"vertex {k}"):
        read_posegraph(tmp_path / "m.g2o")


def test_posegraph_command(garage_path, tmp_path, capsys):
    from mapfuse.cli.main import main

    out = tmp_path / "opt.g2o"
    assert main(["posegraph", str(garage_path), "-o", str(out), "--json", str(tmp_path / "s.json")]) == 0
    cost = float(capsys.readouterr().out.split()[-1])
    assert cost == pytest.approx(optimize(read_posegraph(garage_path)).final_cost, rel=1e-9)
    assert len(read_posegraph(out).poses) == 1661
    (tmp_path / "bad.g2o").write_text("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 1 1 0 zero 1 0 0 1 0 1\n")
    assert main(["posegraph", str(tmp_path / "bad.g2o"), "-o", str(tmp_path / "x.g2o")]) != 0
    assert not (tmp_path / "x.g2o").exists()
