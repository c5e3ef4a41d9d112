"""Scan sequences as input: CARMEN 2D laser logs (mapping.carmen) and folders / globs of point clouds in
name order."""

from __future__ import annotations

import glob
import logging
import re
from pathlib import Path

import numpy as np

from mapfuse.core.errors import FileFormatError, InputError
from mapfuse.mapping.sources.carmen import LaserLog, read_carmen  # noqa: F401  (the 2D logs' reader lives there)

log = logging.getLogger(__name__)


CLOUD_SUFFIXES = (".bin", ".pcd", ".ply", ".las", ".laz", ".npy")


def _natural_key(p: Path):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]


def list_scan_files(spec: str | Path) -> list[Path]:
    """The cloud files of a folder or a glob, in natural name order (scan2 before scan10)."""
    spec = str(spec)
    p = Path(spec)
    if p.is_dir():
        files = [f for f in p.iterdir() if f.suffix.lower() in CLOUD_SUFFIXES and f.is_file()]
    else:
        files = [Path(f) for f in glob.glob(spec) if Path(f).is_file()]
    if not files:
        raise InputError(f"{spec}: no point cloud files ({', '.join(CLOUD_SUFFIXES)}) found")
    return sorted(files, key=_natural_key)


def scan_stamps(files: list[Path], times_file: str | Path | None = None) -> np.ndarray:
    """Stamps from a times file (one per line), else a number in each name, else the index."""
    if times_file is not None:
        try:
            t = np.loadtxt(times_file, ndmin=1, usecols=0)
        except (OSError, ValueError) as exc:
            raise FileFormatError(f"{times_file}: cannot read stamps ({exc})") from None
        if len(t) != len(files):
            raise InputError(f"{times_file}: {len(t)} stamps for {len(files)} scans")
    else:
        nums = [re.findall(r"\d+(?:\.\d+)?", f.stem) for f in files]
        if all(nums):
            t = np.array([float(n[-1]) for n in nums])
            if len(np.unique(t)) != len(t):
                t = np.arange(len(files), dtype=float)
        else:
            t = np.arange(len(files), dtype=float)
    d = np.diff(t)
    if np.any(d <= 0):
        k = int(np.argmax(d <= 0)) + 1
        raise InputError(f"scan stamps are not increasing at scan {k} ({files[k].name}: {t[k]!r} after {t[k - 1]!r})")
    return t
