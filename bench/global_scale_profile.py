"""Where one viewpoint-mode global call spends its time, per stage (timers wrapped around each step).

    PYTHONPATH=src python bench/global_scale_profile.py

top2 -> bun000 with both scanner positions, rigid then unknown scale, one random pose after a warm-up call;
prints total time per stage and call counts (the verify.* rows are inside "verify").
"""
import collections
import sys
import time
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parent))
from harness import pin_threads; pin_threads()
import numpy as np
from mapfuse import transforms as tf
from mapfuse.io import read_cloud
from mapfuse.registration import register_global
import mapfuse.registration.global_ as G
import mapfuse.registration.verify as V
from mapfuse.simulate import random_similarity
from run import DATA
d = DATA / "stanford_bunny_scans/data"
top2, bun000 = (read_cloud(d / n).points for n in ("top2.ply", "bun000.ply"))
P = random_similarity(np.random.default_rng(1), np.pi, 0.3, (1.0, 1.0))
S=(0.0,0.0,1.0); vp = tuple(tf.apply(P, np.array([S]))[0])
src = tf.apply(P, top2)
kw = dict(source_viewpoint=vp, target_viewpoint=S)
register_global(src, bun000, with_scale=True, **kw)
T = collections.defaultdict(float); N = collections.Counter()
def wrap(mod, name, label=None):
    f = getattr(mod, name)
    def w(*a, **k):
        t = time.perf_counter(); r = f(*a, **k); T[label or name] += time.perf_counter() - t; N[label or name] += 1; return r
    setattr(mod, name, w)
for n in ("_downsample_to", "_oriented_normals", "fpfh", "feature_neighbours", "match_features", "robust_similarity",
          "nearest_both_ways", "pair_candidates", "overlap", "NeighborIndex", "verify", "overlap_constraint", "PreparedCloud"):
    wrap(G, n)
for n in ("refine_tight", "overlap", "alignment_violation", "observed", "register"):
    wrap(V, n, "verify." + n)
for ws in (False, True):
    T.clear(); N.clear()
    t = time.perf_counter(); g = register_global(src, bun000, with_scale=ws, **kw); tot = time.perf_counter() - t
    print(f"with_scale={ws}: {tot:.2f} s trusted={g.trustworthy} scale={g.scale:.4f}")
    for k, v in sorted(T.items(), key=lambda x: -x[1]):
        print(f"  {k:28s} {v:6.3f} s  x{N[k]}")
    if ws:
        hs = sorted({r['scale_hypothesis'] for r in g.scale_hypotheses})
        print("hyps", [round(h, 3) for h in hs])
