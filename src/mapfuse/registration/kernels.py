"""Robust kernels as iteratively-reweighted least-squares weights w(r) for residual magnitudes r."""

from __future__ import annotations

import numpy as np

from mapfuse.core.choices import ROBUST_KERNELS
from mapfuse.core.errors import InputError

KERNELS = ROBUST_KERNELS


def robust_weights(r: np.ndarray, kernel: str, c: float) -> np.ndarray:
    """Weights for |residual| ``r`` with kernel scale ``c`` (same units as r)."""
    r = np.abs(np.asarray(r, float))
    if kernel == "none":
        return np.ones_like(r)
    if c <= 0:
        raise InputError(f"robust kernel scale must be positive, got {c}")
    if kernel == "huber":
        return np.where(r <= c, 1.0, c / np.maximum(r, 1e-300))
    if kernel == "cauchy":
        return 1.0 / (1.0 + (r / c) ** 2)
    if kernel == "geman_mcclure":
        return 1.0 / (1.0 + (r / c) ** 2) ** 2
    if kernel == "tls":
        return (r <= c).astype(float)
    raise InputError(f"unknown robust kernel {kernel!r}; use one of {', '.join(KERNELS)}")
