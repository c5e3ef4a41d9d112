"""The sparse map the trackers share: landmarks (points, colour, observation count), live KLT tracks
and keyframe observations, kept as growable numpy arrays."""

from __future__ import annotations

import numpy as np


class Landmarks:
    def __init__(self) -> None:
        self.xyz = np.empty((0, 3))
        self.color = np.empty(0)
        self.n_obs = np.empty(0, int)
        self.alive = np.empty(0, bool)

    def __len__(self) -> int:
        return len(self.xyz)

    def add(self, xyz: np.ndarray, color: np.ndarray) -> np.ndarray:
        start = len(self.xyz)
        self.xyz = np.vstack([self.xyz, xyz])
        self.color = np.concatenate([self.color, color])
        self.n_obs = np.concatenate([self.n_obs, np.zeros(len(xyz), int)])
        self.alive = np.concatenate([self.alive, np.ones(len(xyz), bool)])
        return np.arange(start, start + len(xyz))


class Tracks:
    """Live feature tracks: current pixel, landmark (-1: none yet), birth keyframe and pixel there."""

    def __init__(self) -> None:
        self.uv = np.empty((0, 2), np.float32)
        self.lm = np.empty(0, int)
        self.birth_kf = np.empty(0, int)
        self.birth_uv = np.empty((0, 2), np.float32)
        self.ids = np.empty(0, int)  # stable id per track (frames before a mono initialisation use it)
        self.desc = np.empty((0, 32), np.uint8)  # ORB descriptor of the last match (detector "orb"; zeros for KLT)
        self._next_id = 0

    def __len__(self) -> int:
        return len(self.uv)

    def keep(self, mask: np.ndarray) -> None:
        self.uv, self.lm = self.uv[mask], self.lm[mask]
        self.birth_kf, self.birth_uv = self.birth_kf[mask], self.birth_uv[mask]
        self.ids = self.ids[mask]
        self.desc = self.desc[mask]

    def add(self, uv: np.ndarray, kf: int, desc: np.ndarray | None = None) -> None:
        if isinstance(uv, tuple):  # (pixels, descriptors) from features.detect_bucketed in ORB mode
            uv, desc = uv
        self.desc = np.vstack([self.desc, np.zeros((len(uv), 32), np.uint8) if desc is None else desc])
        self.uv = np.vstack([self.uv, uv.astype(np.float32)])
        self.lm = np.concatenate([self.lm, -np.ones(len(uv), int)])
        self.birth_kf = np.concatenate([self.birth_kf, np.full(len(uv), kf, int)])
        self.birth_uv = np.vstack([self.birth_uv, uv.astype(np.float32)])
        self.ids = np.concatenate([self.ids, np.arange(self._next_id, self._next_id + len(uv))])
        self._next_id += len(uv)


class Observations:
    """Keyframe observations (keyframe, landmark, pixel) for the bundle adjustment."""

    def __init__(self) -> None:
        self.kf = np.empty(0, int)
        self.lm = np.empty(0, int)
        self.uv = np.empty((0, 2))

    def add(self, kf: int | np.ndarray, lm: np.ndarray, uv: np.ndarray) -> None:
        self.kf = np.concatenate([self.kf, np.broadcast_to(kf, len(lm)).astype(int)])
        self.lm = np.concatenate([self.lm, lm])
        self.uv = np.vstack([self.uv, uv])

    def drop(self, mask: np.ndarray) -> None:
        keep = ~mask
        self.kf, self.lm, self.uv = self.kf[keep], self.lm[keep], self.uv[keep]
