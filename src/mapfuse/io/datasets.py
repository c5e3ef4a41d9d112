"""Ground-truth files of public datasets that have their own conventions."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.errors import FileFormatError


def read_bunny_conf(path: str | Path) -> dict[str, np.ndarray]:
    """Stanford bun.conf: ``bmesh <file> tx ty tz qx qy qz qw`` -> {file: T_world_scan}.

    The convention (checked against the scans' overlap): p_world = R(q)^T p_scan + t, i.e. the conjugate
    quaternion, translation added after the rotation."""
    path = Path(path)
    from mapfuse.io.safe_yaml import read_text_file

    lines = read_text_file(path, "poses file").splitlines()
    poses = {}
    for lineno, line in enumerate(lines, 1):
        p = line.split()
        if not p or p[0] != "bmesh":
            continue
        if len(p) != 9:
            raise FileFormatError(f"{path}:{lineno}: a bmesh line needs a name and 7 numbers")
        q = np.array(p[5:9], float)
        poses[p[1]] = tf.make_transform(tf.quat_to_matrix(q, "xyzw").T, np.array(p[2:5], float))
    if not poses:
        raise FileFormatError(f"{path}: no bmesh lines")
    return poses
