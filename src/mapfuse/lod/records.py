"""The point record every LOD stage passes around, and conversions from and to PointCloud.

Attributes kept: colour (16-bit), intensity (16-bit), classification (LAS class) and label (which robot,
written as LAS point_source_id). ``weight`` counts the original points a record stands for: 1 for input
points, the voxel's point count for the averaged points of inner nodes.
"""

from __future__ import annotations

import numpy as np

from mapfuse.core.cloud import PointCloud

RECORD = np.dtype([
    ("x", "<f8"), ("y", "<f8"), ("z", "<f8"),
    ("red", "<u2"), ("green", "<u2"), ("blue", "<u2"),
    ("intensity", "<u2"), ("classification", "u1"), ("label", "<u2"), ("weight", "<u4"), ("pad", "u1"),
])
# 40 bytes = 5 uint64 words: gathers run on the uint64 view, several times faster than on the records
_WORDS = RECORD.itemsize // 8
assert RECORD.itemsize == 8 * _WORDS


def take(rec: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``rec[index]`` for an integer index, by rows of uint64 words."""
    from mapfuse.lod.kernels import gather_rows

    words = np.ascontiguousarray(rec).view(np.uint64).reshape(-1, _WORDS)
    return gather_rows(words, np.asarray(index, dtype=np.int64)).reshape(-1).view(RECORD)

# a record without colour is drawn mid-grey rather than black
DEFAULT_GREY = 32768


def xyz(rec: np.ndarray) -> np.ndarray:
    return np.column_stack([rec["x"], rec["y"], rec["z"]])


def from_cloud(cloud: PointCloud) -> np.ndarray:
    """Records of a PointCloud: labels -> label (robot), extra['classification'] -> classification."""
    rec = np.zeros(len(cloud), dtype=RECORD)
    rec["x"], rec["y"], rec["z"] = cloud.points.T
    if cloud.colors is not None:
        c = np.clip(np.round(cloud.colors * 65535.0), 0, 65535).astype(np.uint16)
        rec["red"], rec["green"], rec["blue"] = c.T
    else:
        rec["red"] = rec["green"] = rec["blue"] = DEFAULT_GREY
    if cloud.intensity is not None:
        rec["intensity"] = np.clip(np.round(cloud.intensity), 0, 65535)
    if cloud.labels is not None:
        rec["label"] = np.clip(cloud.labels, 0, 65535)
    if "classification" in cloud.extra:
        rec["classification"] = np.clip(cloud.extra["classification"], 0, 255)
    rec["weight"] = 1
    return rec


def to_cloud(rec: np.ndarray) -> PointCloud:
    colors = np.column_stack([rec["red"], rec["green"], rec["blue"]]) / 65535.0
    return PointCloud(xyz(rec), colors=colors, intensity=rec["intensity"].astype(float),
                      labels=rec["label"].astype(np.int64),
                      extra={"classification": rec["classification"].copy()})
