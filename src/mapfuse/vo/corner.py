"""Corner recovery (the corner-recovery paper): where the tracked-feature count collapses relative to its
running median, or the primary odometry failed, the frame takes the motion of a second source (ICP of
consecutive stereo clouds, or of laser scans in the planar mode) instead, then the primary resumes.

The rule works on plain per-frame sequences so any pair of motion sources can share it: ``counts[i]``
(features, or any quality count), ``primary[i]`` and ``fallback[i]`` the motion from frame i-1 to frame i
as a homogeneous matrix (3x3 SE(2) or 4x4 SE(3); None where that source has nothing)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapfuse.core.errors import InputError
from mapfuse.vo.config import CornerConfig


def collapse_flags(counts, config: CornerConfig | None = None) -> np.ndarray:
    """True where ``counts[i] < collapse_ratio * median(counts of the previous unflagged frames)``: the
    median runs over the last ``median_window`` frames that were not themselves flagged, so a long blur
    does not drag its own reference down."""
    cfg = config or CornerConfig()
    c = np.asarray(counts, float)
    flags = np.zeros(len(c), bool)
    history: list[float] = []
    for i, v in enumerate(c):  # one step per frame: a few thousand at most, each O(window)
        if len(history) >= cfg.min_history:
            ref = float(np.median(history[-cfg.median_window:]))
            flags[i] = (not np.isfinite(v)) or v < cfg.collapse_ratio * ref
        if not flags[i] and np.isfinite(v):
            history.append(v)
    return flags


@dataclass
class CornerDecision:
    motions: list[np.ndarray]  # the motion used per frame (identity for frame 0)
    flagged: np.ndarray  # bool per frame: feature collapse or primary failure
    source: list[str]  # "primary" | "fallback" | "primary (no fallback)" | "start"
    reasons: list[str]

    def to_dict(self) -> dict:
        return {"flagged_frames": np.flatnonzero(self.flagged).tolist(), "motion_source": self.source,
                "reasons": self.reasons}


def choose_motions(counts, primary, fallback, config: CornerConfig | None = None) -> CornerDecision:
    """Per frame, the primary motion unless the frame is flagged (feature collapse, or the primary is
    missing) and the fallback has a motion for it."""
    n = len(counts)
    if len(primary) != n or len(fallback) != n:
        raise InputError(f"counts ({n}), primary ({len(primary)}) and fallback ({len(fallback)}) motions must "
                         "have one entry per frame")
    flags = collapse_flags(counts, config)
    dim = next((np.asarray(m).shape[0] for m in list(primary) + list(fallback) if m is not None), 4)
    motions, source, reasons = [], [], []
    for i in range(n):
        p, f = primary[i], fallback[i]
        failed = p is None or not np.all(np.isfinite(p))
        reason = "primary failed" if failed else ("feature collapse" if flags[i] else "")
        flags[i] = flags[i] or failed
        if i == 0:
            motions.append(np.eye(dim))
            source.append("start")
        elif flags[i] and f is not None:
            motions.append(np.asarray(f, float))
            source.append("fallback")
        elif failed:
            motions.append(np.eye(dim))
            source.append("none (held)")
        else:
            motions.append(np.asarray(p, float))
            source.append("primary" if not flags[i] else "primary (no fallback)")
        reasons.append(reason)
    return CornerDecision(motions, flags, source, reasons)


def chain(motions: list[np.ndarray], start: np.ndarray | None = None) -> np.ndarray:
    """Poses T_world_i from per-frame motions T_(i-1)_i (frame 0's motion is ignored)."""
    dim = np.asarray(motions[0]).shape[0]
    poses = np.empty((len(motions), dim, dim))
    poses[0] = np.eye(dim) if start is None else start
    for i in range(1, len(motions)):
        poses[i] = poses[i - 1] @ motions[i]
    return poses


def relative_motions(poses: np.ndarray) -> list[np.ndarray]:
    """T_(i-1)_i from poses T_world_i (frame 0: identity)."""
    poses = np.asarray(poses, float)
    out = [np.eye(poses.shape[1])]
    for i in range(1, len(poses)):
        out.append(np.linalg.inv(poses[i - 1]) @ poses[i])
    return out
