"""The scale scan's early stop (GlobalConfig.decisive_overlap / decisive_consensus) checked on the LiDAR pair:
every hypothesis visited, then the candidates' consensus and overlap printed for right and wrong scales, and the
early-stopped run beside it.

    PYTHONPATH=src python bench/global_decisive.py
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import pin_threads  # noqa: E402

pin_threads()

import numpy as np  # noqa: E402

from mapfuse import transforms as tf  # noqa: E402
from mapfuse.io import read_cloud  # noqa: E402
from mapfuse.registration import register_global  # noqa: E402
from mapfuse.simulate import random_similarity  # noqa: E402
from run import DATA  # noqa: E402
lp = DATA / "lidar_pair_koide_gicp/small_gicp"
src, tgt = read_cloud(lp / "source.ply").points, read_cloud(lp / "target.ply").points
T = np.loadtxt(lp / "T_target_source.txt")
rng = np.random.default_rng(3)
for k in range(3):
    P = random_similarity(rng, np.pi, 20.0, (0.3, 3.0))
    s_true = 1.0 / tf.sim3_decompose(P)[0]
    for full in (True, False):
        g = register_global(tf.apply(P, src), tgt, with_scale=True, **({"decisive_consensus": 10**6} if full else {}))
        e = tf.transform_errors(g.T_target_source @ P, T)
        print(f"pose {k} {'all hypotheses' if full else 'early stop'}: {e['rotation_error_deg']:.2f} deg, scale err {e['scale_error']:.4f}, "
              f"trusted {g.trustworthy}, {len({r['scale_hypothesis'] for r in g.scale_hypotheses})} hypotheses visited, {g.time_s:.2f} s")
        if full:
            for r in g.scale_hypotheses:
                if "fitness" not in r: continue
                right = abs(r["scale"] / s_true - 1) < 0.02
                ov = np.sqrt(r["fitness"] * r["coverage"])
                if right or ov > 0.3 or r["consensus"] > 30:
                    print(f"   hyp {r['scale_hypothesis'] / s_true:.3f}x true: scale {'right' if right else 'WRONG'} consensus {r['consensus']} overlap {ov:.2f}")
