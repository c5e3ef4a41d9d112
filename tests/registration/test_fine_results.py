"""Point-to-point convergence, the covariance about the source centroid, and result files that are
written even when the answer is refused (flags and exit code say so)."""

import json

import numpy as np

from mapfuse.cli.main import main
from mapfuse.core import transforms as tf
from mapfuse.registration import register

FIVE_DEG = tf.make_transform(tf.so3_exp(np.radians(5.0) * np.array([0.6, 0.8, 0.0])))


def test_p2p_converges_from_5_deg_on_the_bunny(bunny_pair):
    """The issue's case: p2p with the default settings from a 5 deg start took the whole 50-iteration cap
    (measured now without the acceleration: 49). Anderson mixing halves that (measured: 26)."""
    src, tgt, T_gt = bunny_pair
    init = FIVE_DEG @ T_gt
    r = register(src, tgt, "p2p", init=init)
    plain = register(src, tgt, "p2p", init=init, anderson_memory=0)
    assert r.converged and r.iterations <= 35, r.iterations
    assert 1.5 * r.iterations <= plain.iterations, (r.iterations, plain.iterations)
    for res in (r, plain):
        err = tf.transform_errors(res.T_target_source, T_gt)
        assert err["rotation_error_deg"] < 0.5 and err["translation_error"] < 0.001, err


def test_covariance_is_about_the_source_centroid_and_independent_of_the_offset(lidar_pair):
    src, tgt, T_gt = lidar_pair
    init = tf.translation_matrix([0.3, 0.0, 0.0]) @ T_gt @ FIVE_DEG
    kw = {"voxel_size": 0.5, "max_correspondence_distance": 1.5}
    a = register(src, tgt, "gicp", init=init, **kw)
    offset = np.array([512_345.0, 5_401_234.0, 250.0])  # UTM-sized coordinates
    O = tf.translation_matrix(offset)
    b = register(src.points + offset, tgt.points + offset, "gicp", init=O @ init @ tf.invert(O), **kw)
    assert np.allclose(b.covariance_point, a.covariance_point + offset, atol=1e-6)
    assert np.allclose(a.covariance, b.covariance, rtol=1e-4, atol=1e-14)
    sd = b.standard_deviations
    assert np.all(sd["translation_m"] < 0.05) and np.all(sd["rotation_deg"] < 0.5), sd
    # about the origin the same uncertainty reads as kilometres of translation
    at_origin = b.covariance_at(np.zeros(3))
    assert np.sqrt(at_origin[3:6, 3:6].diagonal()).max() > 100 * sd["translation_m"].max()
    d = b.to_dict()
    assert d["covariance_about"] == "source_centroid" and len(d["std"]["translation_m"]) == 3


def test_cli_writes_the_result_file_when_it_refuses(tmp_path, data_dir, capsys):
    d = data_dir / "stanford_bunny_scans/data"
    out = tmp_path / "r.json"
    rc = main(["register", str(d / "bun045.ply"), str(d / "bun000.ply"), "--method", "p2p", "--voxel", "0.002",
               "--max-iterations", "2", "-o", str(out), "--output-cloud", str(tmp_path / "moved.ply")])
    assert rc == 3
    assert "did not converge" in capsys.readouterr().err
    res = json.loads(out.read_text())
    assert res["converged"] is False and res["trusted"] is False and res["iterations"] == 2
    assert not (tmp_path / "moved.ply").exists()  # the moved cloud only for a trusted answer
