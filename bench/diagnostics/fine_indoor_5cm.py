"""Fine GICP accuracy against small_gicp on the 3DMatch pairs at a user's 5 cm voxel (issue 25 item 2): which
setting moves mapfuse's rotation error (voxel anchor, neighbourhood k, stop tolerance, window).

    PYTHONPATH=src python bench/diagnostics/fine_indoor_5cm.py [--voxel 0.05] [--draws 3]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from harness import pin_threads  # noqa: E402

pin_threads()
import numpy as np  # noqa: E402
import peers  # noqa: E402
from suites.registration_real import k_seed, real_pairs, start_poses  # noqa: E402

from mapfuse.core import transforms as tf
from mapfuse.registration import register  # noqa: E402

VARIANTS = {
    "gicp": {},
    "gicp lattice": {"voxel_anchor": "lattice"},
    "gicp k=20": {"k_neighbors": 20},
    "gicp tight stop": {"rotation_tolerance_rad": 1e-4, "translation_tolerance": 1e-4},
    "gicp normalised": {"gicp_covariance": "normalised"},
    "fgicp": {"method": "fgicp"},
}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--voxel", type=float, default=0.05)
    ap.add_argument("--window-voxels", type=float, default=4.0)
    ap.add_argument("--draws", type=int, default=3)
    ap.add_argument("--phases", type=int, default=0,
                    help="instead: N common random shifts of both clouds in [0, voxel)^3 (one start each), "
                         "median errors of mapfuse gicp (mean / lattice grid) and small_gicp GICP")
    args = ap.parse_args()
    if args.phases:
        return phases(args)
    v, w = args.voxel, args.window_voxels * args.voxel
    for name, (src, tgt, T_gt, _) in real_pairs(["3dmatch"]).items():
        errs = {}
        for init in start_poses(T_gt, v * 2, args.draws, k_seed(name)):  # 10 cm at 5 cm voxels
            for label, kw in VARIANTS.items():
                kw = {"method": "gicp", **kw}
                r = register(src, tgt, init=init, voxel_size=v, max_correspondence_distance=w, **kw)
                errs.setdefault(label, []).append(tf.transform_errors(r.T_target_source, T_gt)["rotation_error_deg"])
            T = peers.small_gicp_align("GICP", v, w, 2)(src, tgt, init)
            errs.setdefault("small_gicp GICP", []).append(tf.transform_errors(T, T_gt)["rotation_error_deg"])
        print(name, "  ".join(f"{k}: {np.median(e):.3f}" for k, e in errs.items()), flush=True)


def phases(args):
    """A single grid phase is a noisy accuracy measure (bench/suites/engine.py --grid-phases): the same relative pose
    between both clouds shifted by d (T' = Tr(d) T Tr(-d)), over N seeded shifts."""
    v, w = args.voxel, args.window_voxels * args.voxel
    rng = np.random.default_rng(0)
    for name, (src, tgt, T_gt, _) in real_pairs(["3dmatch"]).items():
        init = start_poses(T_gt, v * 2, 1, k_seed(name))[0]
        errs = {"gicp": [], "gicp lattice": [], "small_gicp GICP": []}
        for _ in range(args.phases):
            d = rng.uniform(0.0, v, 3)
            D = tf.translation_matrix(d)
            s, t, i, g = src + d, tgt + d, D @ init @ tf.invert(D), D @ T_gt @ tf.invert(D)
            for label, anchor in (("gicp", "mean"), ("gicp lattice", "lattice")):
                r = register(s, t, "gicp", init=i, voxel_size=v, max_correspondence_distance=w, voxel_anchor=anchor)
                errs[label].append(tf.transform_errors(r.T_target_source, g)["rotation_error_deg"])
            errs["small_gicp GICP"].append(tf.transform_errors(peers.small_gicp_align("GICP", v, w, 2)(s, t, i), g)
                                           ["rotation_error_deg"])
        print(f"{name} ({args.phases} phases, median / max rotation error):",
              "  ".join(f"{k}: {np.median(e):.3f} / {np.max(e):.3f}" for k, e in errs.items()), flush=True)


if __name__ == "__main__":
    main()
