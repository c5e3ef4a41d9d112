"""Why a low-overlap pair fails (issue 10 item 6): for each random pose, how many of the full-graph search's
feature matches are true (within the inlier threshold of the reference), the true partner's feature rank, the
largest clique of true matches vs the cliques found and each clique's pose error, where the three best cliques
end after rigid point-to-plane refinements in several window schedules (and how far refinements from 3 deg /
1.5 voxels and 2 deg / 1 voxel off end from them), and what register_global answers.

    PYTHONPATH=src python bench/low_overlap_diagnose.py [--distance 21] [--angle 1.6] [--poses 5]
                                                        [--set top_k_matches=3 ...]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import pin_threads  # noqa: E402

pin_threads()

import numpy as np  # noqa: E402
import yaml  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

import low_overlap as lo  # noqa: E402
from mapfuse import transforms as tf  # noqa: E402
from mapfuse.registration.candidates import full_graph_candidates, top_k_both_ways  # noqa: E402
from mapfuse.registration.config import GlobalConfig  # noqa: E402
from mapfuse.registration.global_ import _downsample_to  # noqa: E402
from mapfuse.registration.features import fpfh  # noqa: E402
from mapfuse.registration.max_clique import compatibility, largest_cliques  # noqa: E402
from mapfuse.registration import register_global  # noqa: E402
from mapfuse.simulate import random_similarity  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--distance", type=float, default=21.0)
    ap.add_argument("--angle", type=float, default=1.6)
    ap.add_argument("--poses", type=int, default=5)
    ap.add_argument("--set", action="append", default=[])
    args = ap.parse_args()
    overrides = {k: yaml.safe_load(v) for k, v in (x.split("=", 1) for x in args.set)}
    cfg = replace(GlobalConfig(with_scale=False, clique_search="full"), **overrides)
    src, tgt, T_gt, ov = lo.scanner_crops(args.distance, args.angle)
    print(f"{args.distance} m, {args.angle} rad: {ov:.0%} overlap by area, {len(src)} / {len(tgt)} points")
    rng = np.random.default_rng(0)
    for k in range(args.poses):
        P = random_similarity(rng, np.pi, 20.0, (1.0, 1.0))
        moved = tf.apply(P, src)
        cs, ct = moved.mean(0), tgt.mean(0)
        s_c, t_c = moved - cs, tgt - ct
        Tc = tf.translation_matrix(-ct) @ T_gt @ tf.invert(P) @ tf.translation_matrix(cs)  # centred truth
        vt = cfg.voxel_size or lo_rms(t_c) / 30.0
        t_d, vt = _downsample_to(t_c, vt, cfg.max_points, 0)
        s_d, _ = _downsample_to(s_c, vt, cfg.max_points, 0)
        eps = cfg.inlier_factor * vt
        f_t = fpfh(t_d, cfg.feature_radius_factor * vt, cfg.normal_radius_factor * vt)
        f_s = fpfh(s_d, cfg.feature_radius_factor * vt, cfg.normal_radius_factor * vt)
        # the overlap's source points and, for each, its true target point
        dist, j = cKDTree(t_d).query(tf.apply(Tc, s_d))
        in_ov = dist <= eps
        # feature rank of the true partner among target features
        dtrue = np.linalg.norm(f_s[in_ov] - f_t[j[in_ov]], axis=1)
        ranks = (np.linalg.norm(f_s[in_ov][:, None, :] - f_t[None, :, :], axis=2) < dtrue[:, None]).sum(1)
        si, ti = top_k_both_ways(f_s, f_t, cfg.top_k_matches, cKDTree(f_t))
        true = np.linalg.norm(tf.apply(Tc, s_d[si]) - t_d[ti], axis=1) <= eps
        adj = compatibility(np.ascontiguousarray(s_d[si]), np.ascontiguousarray(t_d[ti]), 1.0, 1.0,
                            cfg.graph_tolerance * eps)
        tr = np.nonzero(true)[0]
        sub = adj[np.ix_(tr, tr)]
        tcl = largest_cliques(sub, 1)
        cands = full_graph_candidates(s_d[si], t_d[ti], 1.0, 1.0, eps, cfg)
        errs = []
        for T, inl in cands:
            e = tf.transform_errors(T, Tc)
            errs.append(f"{len(inl)}:{e['rotation_error_deg']:.0f}d/{e['translation_error']:.1f}m")
        print(f"pose {k}: {in_ov.sum()} of {len(s_d)} source voxels overlap; true partner's feature rank "
              f"median {np.median(ranks):.0f}, <2: {(ranks < 2).sum()}, <5: {(ranks < 5).sum()}, <10: {(ranks < 10).sum()}; "
              f"{len(si)} matches, {true.sum()} true (within eps); true clique {len(tcl[0]) if tcl else 0}; "
              f"cliques {' '.join(errs)}")
        from mapfuse.registration.fine import register
        from mapfuse.registration.prepared import PreparedCloud
        prep = PreparedCloud(t_d, k_neighbors=10)
        from mapfuse.registration.stability import perturbed_starts

        def narrow(T0, windows):
            for w in windows:
                T0 = register(s_d, prep, "p2plane", init=T0, voxel_size=0.0, max_correspondence_distance=w * eps,
                              max_iterations=15, k_neighbors=10).T_target_source
            return T0

        for T, inl in cands[:3]:
            row = []
            for windows in ((1.0, 0.5), (0.5,), (2.0, 1.0, 0.5), (1.0, 0.5, 0.5)):
                home = narrow(T, windows)
                e = tf.transform_errors(home, Tc)
                moved_d = tf.apply(home, s_d)
                dd, _ = cKDTree(t_d).query(moved_d)
                centre = moved_d[dd <= eps].mean(0)
                st = []
                for ang, sh in ((3.0, 1.5), (2.0, 1.0)):
                    worst = 0.0
                    for start in perturbed_starts(home, centre, ang, sh * vt):
                        worst = max(worst, tf.transform_errors(narrow(start, windows), home)["rotation_error_deg"])
                    st.append(f"{worst:.2f}")
                row.append(f"{windows}: {e['rotation_error_deg']:.1f}d/{e['translation_error']:.2f}m st {'/'.join(st)}")
            print("   refined:", "; ".join(row))
        g = register_global(moved, tgt, replace(cfg, clique_search="greedy"))
        e = tf.transform_errors(g.T_target_source @ P, T_gt)
        print(f"   register_global: {e['rotation_error_deg']:.1f} deg / {e['translation_error']:.2f} m, trusted "
              f"{g.trustworthy}: {g.reason}")
    return 0


def lo_rms(p):
    return float(np.sqrt(np.mean(np.sum((p - p.mean(0)) ** 2, axis=1))))


if __name__ == "__main__":
    raise SystemExit(main())
