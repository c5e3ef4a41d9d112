"""4x4 transform text files (whitespace separated, 16 numbers or 12 for a 3x4)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.errors import FileFormatError
from mapfuse.io.atomic import write_text


def read_transform(path: str | Path) -> np.ndarray:
    from mapfuse.io.safe_yaml import read_text_file

    path = Path(path)
    text = read_text_file(path, "transform file", max_bytes=1 << 16)
    if "_" in text:  # float() reads 1_000 as 1000
        raise FileFormatError(f"{path}: underscore in a number")
    try:
        values = np.array(text.split(), dtype=float)
    except ValueError as exc:
        raise FileFormatError(f"{path}: not a numeric transform ({exc})") from None
    if values.size == 12:
        values = np.concatenate([values, [0, 0, 0, 1]])
    if values.size != 16:
        raise FileFormatError(f"{path}: expected 16 (4x4) or 12 (3x4) numbers, found {values.size}")
    T = values.reshape(4, 4)
    if not tf.is_valid_transform(T):
        raise FileFormatError(f"{path}: not a valid SE(3)/Sim(3) transform")
    return T


def write_transform(path: str | Path, T: np.ndarray) -> None:
    rows = "\n".join(" ".join(repr(float(v)) for v in row) for row in np.asarray(T))
    write_text(path, rows + "\n")
