"""The keyframe scans of a mapping run, kept compactly: one growing float32 buffer instead of an array per scan.

Loops and the final map need only the keyframes' points in their sensor frames; float32 keeps the
laser's millimetre resolution within tens of metres of the sensor, at half the memory and without a
Python object per scan.
"""

from __future__ import annotations

import numpy as np


class KeyframeScans:
    """scan index -> (M, 2) float32 points in the sensor frame, for the scans that were added."""

    def __init__(self, dim: int = 2, capacity: int = 4096):
        self.dim = dim
        self._buf = np.empty((capacity, dim), np.float32)
        self._used = 0
        self._span: dict[int, tuple[int, int]] = {}

    def add(self, index: int, points: np.ndarray) -> None:
        n = len(points)
        if self._used + n > len(self._buf):  # amortised doubling
            grown = np.empty((max(2 * len(self._buf), self._used + n), self.dim), np.float32)
            grown[: self._used] = self._buf[: self._used]
            self._buf = grown
        self._buf[self._used:self._used + n] = points
        self._span[int(index)] = (self._used, self._used + n)
        self._used += n

    def __getitem__(self, index) -> np.ndarray:
        a, b = self._span[int(index)]
        return self._buf[a:b]

    def __contains__(self, index) -> bool:
        return int(index) in self._span

    def __len__(self) -> int:
        return len(self._span)

    @property
    def nbytes(self) -> int:
        return int(self._buf.nbytes)
