"""Registration on the real 3DMatch fragment pairs (../shared/data/real_registration_pairs_3dmatch), which no
threshold was tuned on before issue 25: a trusted similarity has the right scale; p2p converges or says it stopped."""

from __future__ import annotations

import os

import numpy as np
import pytest

from mapfuse.core import transforms as tf
from mapfuse.core.errors import RegistrationError
from mapfuse.registration import register, register_coarse_to_fine

PAIRS = "real_registration_pairs_3dmatch"


def load_pair(data_dir, name):
    d = data_dir / PAIRS / name
    if not d.is_dir():  # as conftest's data_dir: a skip on a developer's machine, a failure under CI=true
        (pytest.fail if os.environ.get("CI", "").lower() == "true" else pytest.skip)(f"{d} not found")
    return np.load(d / "src.npy"), np.load(d / "tgt.npy"), np.loadtxt(d / "T_tgt_src_so3.txt")


def scaled_pose(seed: int):
    """A random pose and a scale in [0.1, 10] for the source (the global bench's draw)."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    R = tf.quat_to_matrix(q, "xyzw")
    return tf.make_transform(R, rng.uniform(-3.0, 3.0, 3)), float(np.exp(rng.uniform(np.log(0.1), np.log(10.0))))


def check_scaled(src, tgt, T_gt, seed):
    P, s = scaled_pose(seed)
    try:
        r = register_coarse_to_fine(tf.apply(P, src) * s, tgt, with_scale=True)
    except RegistrationError:  # nothing to refine from: a refusal too
        return None, None
    truth = T_gt @ tf.invert(tf.make_transform(scale=s) @ P)
    e = tf.transform_errors(r.T_target_source, truth)
    if r.trustworthy:
        # 3DMatch's ground truth is good to about a degree / a few cm; the scale is exactly 1
        assert e["scale_error"] <= 0.01, (r.reason, e)
        assert e["rotation_error_deg"] < 5.0 and e["translation_error"] < 0.3, e
        assert r.scale_profile is not None and r.scale_profile["best_factor"] is not None
    else:
        assert "scale" in r.reason or "unreliable" in r.reason or "fitness" in r.reason, r.reason
    return r, e


def test_sim3_on_a_real_partial_overlap_is_right_or_refused(data_dir):
    """hotel3 15 -> 8 (38 % overlap, 20 k points): trusted with the scale within 1 % (the profile moved it from the
    refinement's), else refused; measured 0.0-0.3 % scale error, trusted."""
    src, tgt, T_gt = load_pair(data_dir, "3dmatch_hotel3_15_8")
    r, e = check_scaled(src, tgt, T_gt, seed=3)
    assert r is not None and r.trustworthy, r and r.reason  # the wide-enough overlap is solved, not only refused


@pytest.mark.slow
@pytest.mark.parametrize("name", ["3dmatch_redkitchen_1_0", "3dmatch_redkitchen_7_0"])
def test_sim3_on_full_resolution_fragments_is_right_or_refused(data_dir, name):
    """redkitchen 1 -> 0 (67 %): the Sim(3) refinement alone ended 1.15 % off and was trusted; redkitchen 7 -> 0
    (29 %, 3DLoMatch range): 5 % off and trusted. Now every trusted answer is within 1 %."""
    src, tgt, T_gt = load_pair(data_dir, name)
    for seed in (11, 12):
        check_scaled(src, tgt, T_gt, seed)


@pytest.mark.slow
def test_p2p_on_a_full_resolution_fragment_converges_or_says_it_stopped(data_dir):
    """redkitchen 7 -> 0 at full resolution (246 k / 258 k points), default settings as `mapfuse register --method
    p2p` uses them, from 5 deg / 8 cm off: before, "did not converge within 50 iterations"; a cost still falling
    now gets more iterations (measured: converged at 63)."""
    src, tgt, T_gt = load_pair(data_dir, "3dmatch_redkitchen_7_0")
    start = tf.make_transform(tf.so3_exp(np.radians(5.0) * np.array([0.6, 0.8, 0.0])), [0.06, -0.04, 0.04]) @ T_gt
    r = register(src, tgt, "p2p", init=start)
    assert r.converged or r.stopped_improving, r.reason
    assert r.iterations > 50  # it needed the extension
    e = tf.transform_errors(r.T_target_source, T_gt)
    # p2p on this 29 % overlap settles 3.5 deg from the benchmark's pose (GICP 2.3 deg; the ground truth itself is
    # good to about a degree): closer than the start, and never worse
    assert e["rotation_error_deg"] < 4.5 and e["translation_error"] < 0.3, e
    d = r.to_dict()
    assert "stopped_improving" in d and d["reason"]
