"""Scale profile of a trusted Sim(3) on the real 3DMatch pairs (issue 25 item 3): how the overlap-trimmed cost of a
fixed-scale rigid refinement varies with the scale around the pipeline's answer, against the true scale.

    PYTHONPATH=src python bench/diagnostics/scale_profile.py [--poses 2] [--only redkitchen]
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from harness import pin_threads  # noqa: E402

pin_threads()
import numpy as np  # noqa: E402
from suites.registration_real import SCALE_RANGE, _random_rotvec, k_seed, real_pairs  # noqa: E402

from mapfuse.core import transforms as tf
from mapfuse.registration import FineConfig, GlobalConfig, register, register_coarse_to_fine  # noqa: E402
from mapfuse.registration.trust import scale_about  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--poses", type=int, default=2)
    ap.add_argument("--only", default="")
    ap.add_argument("--groups", default="3dmatch")
    args = ap.parse_args()
    for name, (src, tgt, T_gt, _) in real_pairs(args.groups.split(",")).items():
        if args.only and args.only not in name:
            continue
        extent = float(np.linalg.norm(tgt.max(0) - tgt.min(0)))
        rng = np.random.default_rng(k_seed(name) + 1)
        for k in range(args.poses):
            P = tf.make_transform(tf.so3_exp(_random_rotvec(rng)), rng.uniform(-extent, extent, 3))
            s = float(np.exp(rng.uniform(np.log(SCALE_RANGE[0]), np.log(SCALE_RANGE[1]))))
            S = tf.make_transform(scale=s)
            moved = tf.apply(P, src) * s
            r = register_coarse_to_fine(moved, tgt, with_scale=True)
            g = r.global_result
            true = T_gt @ tf.invert(S @ P)
            s_true = tf.sim3_decompose(true)[0]
            e = tf.transform_errors(r.T_target_source, true)
            print(f"{name} pose {k}: trusted {r.trustworthy} ({r.reason[:90]}); global scale err "
                  f"{tf.sim3_decompose(g.T_target_source)[0] / s_true - 1:+.4f}, Sim(3) refinement "
                  f"{(r.scale_profile or {}).get('refined_scale', r.scale) / s_true - 1:+.4f}, answer {r.scale / s_true - 1:+.4f}, "
                  f"rot {e['rotation_error_deg']:.2f} deg", flush=True)
            gv = g.voxel_size_target
            fcfg = FineConfig(method="gicp", with_scale=False, voxel_size=gv / 2, max_correspondence_distance=gv,
                              pyramid_levels=1, kernel="cauchy", kernel_scale=gv / 2, gicp_covariance="normalised")
            c = moved.mean(axis=0)
            from mapfuse.geometry.neighbors import NeighborIndex
            from mapfuse.geometry.voxel import voxel_downsample
            from mapfuse.registration.trust import overlap_distances, overlap_weights

            td = voxel_downsample(tgt, gv / 2)
            sd = voxel_downsample(moved, gv / 2 / r.scale)
            index = NeighborIndex(td)
            w = gv
            wst, wts = overlap_weights(*overlap_distances(r.T_target_source, sd, td, index), w)
            line = []
            for f in (0.96, 0.97, 0.98, 0.99, 1.0, 1.01, 1.02, 1.03, 1.04):
                q = register(moved, tgt, init=scale_about(r.T_target_source, f, c), config=fcfg)
                d_st, d_ts = overlap_distances(q.T_target_source, sd, td, index)
                a = np.minimum(d_st / w ** 2, 1).mean()
                b = np.minimum(d_ts / w ** 2, 1).mean()
                line.append(f"{q.scale / s_true - 1:+.3f}:{a:.4f}/{b:.4f}/{wst * a + wts * b:.4f}")
            print(f"   weights {wst:.2f}/{wts:.2f}")
            print("   true scale error: source->target / target->source / weighted " + "  ".join(line), flush=True)


if __name__ == "__main__":
    main()
