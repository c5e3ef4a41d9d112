"""The evidence behind the low-overlap trust thresholds (GlobalConfig.max_low_overlap_rmse, min_low_overlap,
min_low_overlap_consensus, min_low_overlap_constraint): one JSON line per answer, right or wrong, with what the
trust checks read.

    PYTHONPATH=src python bench/diagnostics/low_overlap_evidence.py [--poses 3] [--distances 16 18 20 21 22 24 26]
                                                        [--only disc] [--scale] [--set clique_search=full]

Cases: scanner crops of the LiDAR pair (bench/suites/low_overlap.py, 12 m reach, three lines), its half-space crops
("slab"), top2 / bun090 / bun270 / bun180 / top3 -> bun000, and indoor Kinect frame pairs 1->3, 1->5, 2->5 of
rgbd_5frames_slambook2, whole and cropped (left / right 45 % of the image). Right: < 2 deg (bunny 3 deg) and < 2 voxels
(and < 2 % scale); the RGB-D pairs: < 5 deg and < 0.5 m (their reference's scatter). ``rmse_v``: inlier RMSE / target voxel; ``con``: verify.overlap_constraint of the answer
and the stability of the answer returned (the full-graph search's when the escalation was trusted).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # bench/: harness, peers, suites
from harness import pin_threads  # noqa: E402

pin_threads()

import numpy as np  # noqa: E402
import yaml  # noqa: E402
from suites import low_overlap as lo  # noqa: E402
from suites.registration import DATA, bunny_pose  # noqa: E402

import mapfuse.registration.global_search as global_  # noqa: E402
from mapfuse.core import transforms as tf
from mapfuse.io import read_cloud  # noqa: E402
from mapfuse.registration import register_global  # noqa: E402
from mapfuse.synthetic.simulate import random_similarity  # noqa: E402

_constraint = global_.overlap_constraint
_last: dict[str, float] = {}


def _recorded(*args, **kwargs):
    _last["c"] = _constraint(*args, **kwargs)
    return _last["c"]


global_.overlap_constraint = _recorded  # the constraint is evidence, not a result field: read it on its way
_first_failure = global_.first_failure


def _judged(checks, evidence, cfg):
    failure = _first_failure(checks, evidence, cfg)
    _last.setdefault("judged", []).append((evidence, failure, _last.get("c", -1.0)))
    return failure


def _answer_evidence():
    """The evidence of the answer register_global returned: the full-graph search's when the escalation was
    trusted, else the first search's (the trust checks run once per search)."""
    judged = _last.pop("judged")
    evidence, _, constraint = judged[1] if len(judged) == 2 and judged[1][1] is None else judged[0]
    _last["evidence"], _last["c"] = evidence, constraint


global_.first_failure = _judged  # so is the stability (trust.GlobalEvidence)


RGBD_EXTENT = 3.0  # the random poses' translations (m) for the RGB-D cases
RIGHT_RGBD = (5.0, 0.5)  # deg, m: the RGB-D reference's own scatter


def rgbd_cases(pairs=((1, 3), (1, 5), (2, 5))):
    """Indoor room-scale pairs from the real slambook2 Kinect frames: whole frames and crops (the source keeps
    the image's left 45 %, the target its right 45 %), reference = pose.txt refined by plane-to-plane ICP on the
    whole frames. That reference is loose: refinements from pose.txt with other voxels / windows end 1.4-3.9 deg
    and 0.05-0.49 m apart (measured), so an answer counts as right within 5 deg and 0.5 m here (RIGHT_RGBD)."""
    import cv2

    from mapfuse.registration import register
    from mapfuse.sensors.depth import depth_to_cloud

    d = DATA / "rgbd_5frames_slambook2"
    K = np.array([[518.0, 0, 325.5], [0, 519.0, 253.5], [0, 0, 1]])
    poses = np.loadtxt(d / "pose.txt")
    T_wc = [tf.make_transform(tf.quat_to_matrix(p[3:7], "xyzw"), p[:3]) for p in poses]
    depth = [cv2.imread(str(d / f"depth/{i}.pgm"), cv2.IMREAD_UNCHANGED) for i in range(1, 6)]

    def cloud(i, cols=None):
        dp = depth[i - 1].copy()
        if cols is not None:
            keep = np.zeros(dp.shape[1], bool)
            keep[cols] = True
            dp[:, ~keep] = 0
        return depth_to_cloud(dp, K, 1000.0, max_depth=7.0).points

    out = {}
    for a, b in pairs:
        T_conf = tf.invert(T_wc[b - 1]) @ T_wc[a - 1]
        T_ref = register(cloud(a), cloud(b), "plane2plane", init=T_conf, voxel_size=0.02,
                         max_correspondence_distance=0.08).T_target_source
        for name, (s, t) in {"frames": (cloud(a), cloud(b)),
                             "crops": (cloud(a, slice(0, 288)), cloud(b, slice(352, 640)))}.items():
            ov = lo.area_overlap(s, t, T_ref, 0.05)
            out[f"rgbd {a}->{b} {name} ({ov:.0%} by area)"] = (s, t, T_ref, RGBD_EXTENT)
    return out


def cases(distances):
    out = {}
    for dist in distances:
        for ang in (0.0, 1.6, 3.1):
            s, t, T, ov = lo.scanner_crops(dist, ang)
            out[f"scanners {dist:g} m, line {ang:g} ({ov:.0%} by area)"] = (s, t, T, 20.0)
    s, t, T, _, _ = lo.lidar_crop()
    out["slab"] = (s, t, T, 20.0)
    b = DATA / "stanford_bunny_scans/data"
    T0 = tf.invert(bunny_pose("bun000.ply"))
    for n in ("top2.ply", "bun090.ply", "bun270.ply", "bun180.ply", "top3.ply"):
        out[n[:-4]] = (read_cloud(b / n).points, read_cloud(b / "bun000.ply").points, T0 @ bunny_pose(n), 0.2)
    out.update(rgbd_cases())
    return out


def _rounded(x, digits):
    return None if x is None else round(float(x), digits)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--poses", type=int, default=3)
    ap.add_argument("--distances", type=float, nargs="+", default=[16, 18, 20, 21, 22, 24, 26])
    ap.add_argument("--only", default="", help="cases whose name contains this")
    ap.add_argument("--scale", action="store_true")
    ap.add_argument("--set", action="append", default=[], help="a GlobalConfig override, key=value (YAML value)")
    args = ap.parse_args()
    overrides = {k: yaml.safe_load(v) for k, v in (x.split("=", 1) for x in args.set)}
    for name, (s, t, T_gt, extent) in cases(args.distances).items():
        if args.only not in name:
            continue
        rng = np.random.default_rng(0)
        for k in range(args.poses):
            P = random_similarity(rng, np.pi, extent, (0.3, 3.0) if args.scale else (1.0, 1.0))
            g = register_global(tf.apply(P, s), t, with_scale=args.scale, **overrides)
            _answer_evidence()
            e = tf.transform_errors(g.T_target_source @ P, T_gt)
            if extent == RGBD_EXTENT:
                ok = e["rotation_error_deg"] < RIGHT_RGBD[0] and e["translation_error"] < RIGHT_RGBD[1]
            else:
                ok = (e["scale_error"] < 0.02 and e["rotation_error_deg"] < (3.0 if extent < 1 else 2.0)
                      and e["translation_error"] < 2 * g.voxel_size_target)
            print(json.dumps(dict(
                case=name, k=k, ok=bool(ok), rot=round(e["rotation_error_deg"], 1), tr=round(e["translation_error"], 3),
                cons=g.consensus, fit=round(g.fitness, 3), cov=round(g.coverage, 3),
                ov=round(float(np.sqrt(g.fitness * g.coverage)), 3), amb=round(g.ambiguity, 3),
                rmse_v=round(g.inlier_rmse / g.voxel_size_target, 3), con=round(_last.get("c", -1.0), 4),
                st_deg=_rounded(_last["evidence"].stability_deg, 2), st_vox=_rounded(_last["evidence"].stability_voxels, 2),
                trusted=g.trustworthy)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
