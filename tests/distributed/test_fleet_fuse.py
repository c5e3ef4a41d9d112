"""Multi-session fusion: five real Stanford bunny range scans, each a session in its own scanner frame with
its bun.conf pose as the ground-truth placement and a rough pose a few degrees and millimetres off;
pairs registered on a local Dask cluster of 2 worker processes, one gtsam pose graph, one fused map."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from conftest import bunny_pose
from fleet_cases import bunny_vertices, local_cluster

from mapfuse.cli.main import main
from mapfuse.core import transforms as tf
from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import InputError
from mapfuse.core.trajectory import Trajectory
from mapfuse.distributed.fuse import (
    FuseConfig,
    PairResult,
    fuse_sessions,
    load_sessions,
    solve_pose_graph,
    write_fusion,
)
from mapfuse.io import read_cloud, read_trajectory, write_cloud, write_trajectory
from mapfuse.io.transforms import write_transform

SCANS = ("bun000", "bun045", "bun090", "bun270", "bun315")


def placement_rms(points: np.ndarray, T_est: np.ndarray, T_true: np.ndarray) -> float:
    """How far the session's own points land from where the ground truth puts them (RMS, metres)."""
    return float(np.sqrt(np.mean(np.sum((tf.apply(T_est, points) - tf.apply(T_true, points)) ** 2, axis=1))))


@pytest.fixture(scope="module")
def sessions(tmp_path_factory, data_dir):
    root = tmp_path_factory.mktemp("sessions")
    rng = np.random.default_rng(5)
    gt, entries = {}, []
    for i, name in enumerate(SCANS):
        pts = bunny_vertices(data_dir / f"stanford_bunny_scans/data/{name}.ply")
        scan = root / f"{name}.ply"
        write_cloud(scan, PointCloud(pts))  # the real scan, as a binary PLY
        T = bunny_pose(data_dir, f"{name}.ply")
        gt[name] = T
        c = tf.apply(T, pts).mean(axis=0)
        off = tf.make_transform(tf.so3_exp(rng.normal(size=3) * np.radians(2.0)), rng.normal(size=3) * 0.003)
        rough = T if i == 0 else tf.translation_matrix(c) @ off @ tf.translation_matrix(-c) @ T
        write_transform(root / f"{name}_rough.txt", rough)
        # the scanner sat at its frame's origin: a two-pose 'trajectory' (synthetic timing) to carry along
        write_trajectory(root / f"{name}.tum", Trajectory(np.array([0.0, 1.0]), np.tile(np.eye(4), (2, 1, 1))))
        entries.append({"name": name, "map": str(scan), "trajectory": f"{name}.tum", "rough": f"{name}_rough.txt"})
    entries[0]["anchor"] = True
    (root / "sessions.yaml").write_text(yaml.safe_dump({"sessions": entries}))
    return root, load_sessions(root / "sessions.yaml"), gt


@pytest.fixture(scope="module")
def client():
    with local_cluster() as c:
        yield c


@pytest.fixture(scope="module")
def fused(sessions, client):
    _, specs, _ = sessions
    return fuse_sessions(specs, FuseConfig(), client)


def test_five_sessions_placed_within_pair_accuracy(sessions, fused, data_dir):
    _, specs, gt = sessions
    assert fused.unplaced == [] and set(fused.T_common_session) == set(SCANS)
    used = [p for p in fused.pairs if p.status == "used"]
    assert len(used) >= len(SCANS) - 1
    # two views 135 degrees apart: registration trusts a fit 1.9 mm off (the used pairs: 0.05-0.3 mm) whose
    # covariance claims far better; the pose graph finds it inconsistent (chi2 ~1.5e3) and drops it
    assert {(p.target, p.source): p.status for p in fused.pairs}[("bun045", "bun270")] != "used"
    pts = {s.name: read_cloud(s.map).points for s in specs}
    pair_err = [placement_rms(pts[p.source], p.T_target_source, tf.invert(gt[p.target]) @ gt[p.source]) for p in used]
    worst_pair = max(pair_err)
    assert worst_pair < 2e-3  # the single-pair accuracy on these scans: about a millimetre
    for name in SCANS:
        err = placement_rms(pts[name], fused.T_common_session[name], gt[name])
        assert err <= worst_pair + 0.5e-3, (name, err, pair_err)
    rough_err = [placement_rms(pts[n], np.loadtxt(s.rough), gt[n]) for n, s in zip(SCANS, specs)]
    assert max(rough_err) > 5 * worst_pair  # the rough poses were far worse than the result


def test_one_wrong_pair_is_rejected(sessions, fused):
    _, specs, gt = sessions
    used = [p for p in fused.pairs if p.status == "used"]
    p0 = used[0]
    # a confident registration that is off by 20 degrees and 5 cm, as a wrong global match would be
    bad = PairResult(p0.target, p0.source, tf.make_transform(tf.so3_exp([0, 0, np.radians(20)]), [0.05, 0, 0])
                     @ p0.T_target_source, p0.covariance, True, 0.9, "injected", 0.0)
    good = [PairResult(p.target, p.source, p.T_target_source, p.covariance, True, p.fitness, "", 0.0) for p in used]
    initial = {n: np.loadtxt(s.rough) for n, s in zip(SCANS, specs)}
    poses, unplaced = solve_pose_graph(list(SCANS), SCANS[0], good + [bad], initial, gt[SCANS[0]], FuseConfig())
    assert bad.status == "rejected" and all(p.status == "used" for p in good) and not unplaced
    for n in SCANS:
        assert np.allclose(poses[n], fused.T_common_session[n], atol=1e-6)


def test_fused_outputs_and_cli(sessions, fused, client, tmp_path, capsys):
    root, specs, gt = sessions
    out = write_fusion(fused, specs, tmp_path / "fused")
    m = read_cloud(out / "fused_map.ply")
    labels = json.loads((out / "sessions.json").read_text())["labels"]
    assert sorted(labels.values()) == sorted(SCANS)
    assert len(m) == sum(len(read_cloud(s.map)) for s in specs) and set(np.unique(m.labels)) == {0, 1, 2, 3, 4}
    traj = read_trajectory(out / "bun090/trajectory.tum")
    assert np.linalg.norm(traj.positions[0] - gt["bun090"][:3, 3]) < 3e-3
    three = yaml.safe_load((root / "sessions.yaml").read_text())
    three["sessions"] = [{k: str(root / v) if k in ("map", "trajectory", "rough") else v for k, v in e.items()}
                         for e in three["sessions"][:3]]
    (tmp_path / "three.yaml").write_text(yaml.safe_dump(three))
    rc = main(["fuse", str(tmp_path / "three.yaml"), "--scheduler", client.scheduler.address, "-o", str(tmp_path / "cli")])
    assert rc == 0, capsys.readouterr().err
    got = json.loads((tmp_path / "cli/fusion.json").read_text())
    assert got["unplaced"] == [] and len(got["T_common_session"]) == 3
    for name in SCANS[:3]:
        T = np.loadtxt(tmp_path / f"cli/{name}/T_common_session.txt")  # fewer pairs: a slightly other solution
        assert placement_rms(read_cloud(root / f"{name}.ply").points, T, gt[name]) < 2e-3
    (tmp_path / "bad.yaml").write_text("sessions:\n  - {name: a, map: nope.ply}\n  - {name: b, map: nope.ply}\n")
    assert main(["fuse", str(tmp_path / "bad.yaml"), "-o", str(tmp_path / "bad")]) == 2
    assert "sessions[0] (a): map file" in capsys.readouterr().err and not (tmp_path / "bad").exists()


def test_session_of_unknown_scale_is_placed_by_a_similarity(sessions, client, tmp_path):
    """bun090 handed in scaled by a random factor (as a monocular VO map would be), `scale: unknown`, its rough
    pose a few degrees off and its scale 4 % off: the Similarity3 graph recovers the scale and the placement."""
    root, specs, gt = sessions
    rng = np.random.default_rng(11)
    k = float(rng.uniform(0.3, 3.0))
    entries = yaml.safe_load((root / "sessions.yaml").read_text())["sessions"]
    keep = [e for e in entries if e["name"] in ("bun000", "bun045", "bun090")]  # 3 pairs: lean
    scaled = next(e for e in keep if e["name"] == "bun090")
    pts = read_cloud(scaled["map"]).points
    write_cloud(tmp_path / "bun090_scaled.ply", PointCloud(pts * k))
    rough = np.loadtxt(root / scaled["rough"]) @ tf.make_transform(scale=1.04 / k)
    write_transform(tmp_path / "bun090_scaled_rough.txt", rough)
    scaled.update(map=str(tmp_path / "bun090_scaled.ply"), rough=str(tmp_path / "bun090_scaled_rough.txt"),
                  scale="unknown")
    for e in keep:
        for f in ("trajectory", "rough"):
            e[f] = str(root / e[f]) if not str(e[f]).startswith("/") else e[f]
    (tmp_path / "three.yaml").write_text(yaml.safe_dump({"sessions": keep}))
    three = load_sessions(tmp_path / "three.yaml")
    assert [s.free_scale for s in three] == [False, False, True]
    res = fuse_sessions(three, FuseConfig(), client)
    assert res.unplaced == []
    assert all(p.with_scale == ("bun090" in (p.target, p.source)) for p in res.pairs)
    s_est = tf.sim3_decompose(res.T_common_session["bun090"])[0]
    assert abs(s_est * k - 1.0) < 2e-3, (s_est, 1 / k)  # the 4 % rough scale error corrected
    gt_scaled = gt["bun090"] @ tf.make_transform(scale=1.0 / k)
    assert placement_rms(pts * k, res.T_common_session["bun090"], gt_scaled) < 2e-3
    for name in ("bun045",):  # a session of known scale stays rigid and in place
        T = res.T_common_session[name]
        assert abs(tf.sim3_decompose(T)[0] - 1.0) < 1e-5
        assert placement_rms(read_cloud(root / f"{name}.ply").points, T, gt[name]) < 2e-3
    with pytest.raises(InputError, match="scale must be one of known, unknown"):
        (tmp_path / "bad.yaml").write_text(yaml.safe_dump({"sessions": [dict(keep[0], scale="metric"), keep[1]]}))
        load_sessions(tmp_path / "bad.yaml")
