"""Closed-form least-squares similarity between matched point sets (Umeyama 1991 / Arun / Horn)."""

from __future__ import annotations

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.errors import InputError


def umeyama(source: np.ndarray, target: np.ndarray, with_scale: bool = False,
            weights: np.ndarray | None = None) -> np.ndarray:
    """T minimising sum w_i |target_i - T source_i|^2; returns a 4x4 SE(3) or Sim(3)."""
    src = np.asarray(source, float)
    dst = np.asarray(target, float)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise InputError(f"umeyama needs two N x 3 arrays of equal shape, got {src.shape} and {dst.shape}")
    if len(src) < 3:
        raise InputError(f"umeyama needs at least 3 point pairs, got {len(src)}")
    w = np.ones(len(src)) if weights is None else np.asarray(weights, float)
    wsum = w.sum()
    if wsum <= 0:
        raise InputError("umeyama: all weights are zero")
    w = w / wsum
    mu_s = w @ src
    mu_d = w @ dst
    ds, dd = src - mu_s, dst - mu_d
    cov = (dd * w[:, None]).T @ ds
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    if with_scale:
        var_s = float(w @ np.einsum("ij,ij->i", ds, ds))
        if var_s <= 1e-300:
            raise InputError("umeyama: source points are all identical; scale undefined")
        s = float(np.trace(np.diag(S) @ D) / var_s)
    else:
        s = 1.0
    t = mu_d - s * R @ mu_s
    return tf.make_transform(R, t, scale=s)
