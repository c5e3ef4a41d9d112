"""Temporal averaging with motion compensation (panoramic-camera thesis, Sec. 2.2.5 and 3.3.3).

The prior (already filtered) cloud is moved into the new frame by T_delta, then union-combined:
new points far from every prior point are kept as they are, prior points close to a new point are kept
(averaged with it when ``new_weight`` > 0), and prior points with no new point nearby are dropped.
"""

from __future__ import annotations

import numpy as np

from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import InputError
from mapfuse.geometry.neighbors import NeighborIndex


def temporal_union(new: PointCloud, prior: PointCloud | None, T_delta: np.ndarray | None = None,
                   match_distance: float = 0.02, new_weight: float = 0.5) -> PointCloud:
    """Merge ``prior`` (moved by ``T_delta`` = T_new_prior) into ``new``.

    ``new_weight`` weights a matched new point against its prior (0: keep the prior position,
    1: take the new one); labels of matched prior points carry over to the output (plane labels).
    """
    if prior is None or len(prior) == 0:
        return new
    if len(new) == 0:
        raise InputError("temporal filter got an empty new cloud")
    if not 0 <= new_weight <= 1:
        raise InputError(f"new_weight must be in [0, 1], got {new_weight}")
    moved = prior if T_delta is None else prior.transformed(T_delta)
    idx_new, d2_new = NeighborIndex(moved.points).nearest(new.points)  # new -> closest prior
    matched_new = d2_new <= match_distance ** 2
    _, d2_prior = NeighborIndex(new.points).nearest(moved.points)
    keep_prior = d2_prior <= match_distance ** 2
    # each matched new point folds into its prior; priors near a new point survive
    fused = moved.select(keep_prior)
    prior_index = np.nonzero(keep_prior)[0]
    slot = np.full(len(moved), -1)
    slot[prior_index] = np.arange(len(prior_index))
    tgt = slot[idx_new[matched_new]]
    ok = tgt >= 0
    if new_weight > 0 and ok.any():
        acc = np.zeros((len(fused), 3))
        cnt = np.zeros(len(fused))
        np.add.at(acc, tgt[ok], new.points[matched_new][ok])
        np.add.at(cnt, tgt[ok], 1.0)
        has = cnt > 0
        pts = fused.points.copy()
        pts[has] = (1 - new_weight) * pts[has] + new_weight * (acc[has] / cnt[has, None])
        fused.points = pts
    fresh = new.select(~matched_new)
    if fused.labels is not None and fresh.labels is None:
        fresh.labels = np.full(len(fresh), -1)
    if fresh.labels is not None and fused.labels is None:
        fused.labels = np.full(len(fused), -1)
    return PointCloud.concatenate([fused, fresh])
