"""3D scan sequences as input: a folder or glob of clouds in name order, with stamps.

Stamps come from a times file (KITTI's times.txt: one per line, or ``--times``), else from the file
names when every name is a number (TUM-style 1305031102.175304.pcd, KITTI-style 000042.bin), else the
index. Scans are read lazily, one at a time, so memory does not grow with the sequence; a scan that
cannot be read is reported as (None, why) and the mapper skips it and counts it.
"""

from __future__ import annotations

import glob
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import FileFormatError, InputError
from mapfuse.mapping.sources.config import Scans3DConfig

CLOUD_SUFFIXES = (".bin", ".pcd", ".ply", ".las", ".laz", ".npy")
TIMES_FILES = ("times.txt", "timestamps.txt")
_NUMBER = re.compile(r"^[+-]?\d+(\.\d+)?$")


@dataclass
class ScanSequence:
    paths: list[Path]
    stamps: np.ndarray
    stamp_source: str  # times file | names | index

    def __len__(self) -> int:
        return len(self.paths)

    def subset(self, n: int) -> ScanSequence:
        return ScanSequence(self.paths[:n], self.stamps[:n], self.stamp_source)

    def clouds(self) -> Iterator[tuple[PointCloud | None, str | None]]:
        from mapfuse.io import read_cloud

        for p in self.paths:
            try:
                yield read_cloud(p), None
            except FileFormatError as exc:
                yield None, str(exc)


def _numeric_key(p: Path):
    return (0, float(p.stem), p.name) if _NUMBER.match(p.stem) else (1, 0.0, p.name)


def check_stamps(stamps: np.ndarray, where: str, max_gap_factor: float | None = None) -> None:
    """Strictly increasing, and no gap longer than ``max_gap_factor`` x the median step (None: Scans3DConfig's)."""
    if max_gap_factor is None:
        max_gap_factor = Scans3DConfig().max_stamp_gap_factor
    if len(stamps) < 2:
        return
    dt = np.diff(stamps)
    if np.any(dt <= 0):
        i = int(np.flatnonzero(dt <= 0)[0])
        raise InputError(f"{where}: stamps are not increasing at scan {i + 1} ({stamps[i]!r} then {stamps[i + 1]!r})")
    med = float(np.median(dt))
    if len(stamps) > 3 and np.any(dt > max_gap_factor * med):
        i = int(np.argmax(dt))
        raise InputError(f"{where}: a gap of {dt[i]:.6g} s after scan {i} ({dt[i] / med:.0f}x the median step "
                         f"{med:.3g} s; limit {max_gap_factor:g}x): the sequence is missing scans")


def scan_sequence(spec: str, times: str | None = None, cfg: Scans3DConfig | None = None) -> ScanSequence:
    """A folder or glob of cloud files, in name order (numerically when every name is a number)."""
    p = Path(spec)
    if p.is_dir():
        paths = [q for q in p.iterdir() if q.is_file() and q.suffix.lower() in CLOUD_SUFFIXES]
        where = str(p)
    elif any(ch in spec for ch in "*?["):
        paths = [Path(q) for q in glob.glob(spec) if Path(q).is_file()]
        where = spec
    else:
        raise InputError(f"{spec}: no such folder (give a folder or a glob of clouds)")
    if not paths:
        raise InputError(f"{where}: no point clouds ({', '.join(CLOUD_SUFFIXES)}) found")
    if len({q.suffix.lower() for q in paths}) > 1:
        raise InputError(f"{where}: mixed cloud formats ({', '.join(sorted({q.suffix for q in paths}))}); "
                         "give a glob that picks one")
    paths.sort(key=_numeric_key)
    if len(paths) < 2:
        raise InputError(f"{where}: a sequence needs at least 2 scans, found {len(paths)}")
    times_path = Path(times) if times else next((p / t for t in TIMES_FILES if p.is_dir() and (p / t).is_file()), None)
    if times_path is not None:
        stamps = read_times(times_path)
        if len(stamps) != len(paths):
            raise InputError(f"{times_path}: {len(stamps)} stamps for {len(paths)} scans")
        source = str(times_path)
    elif all(_NUMBER.match(q.stem) for q in paths):
        stamps, source = np.array([float(q.stem) for q in paths]), "names"
        if len(set(stamps)) != len(stamps):
            raise InputError(f"{where}: two scans have the same number as name")
    else:
        stamps, source = np.arange(len(paths), dtype=float), "index"
    check_stamps(stamps, str(times_path or where), (cfg or Scans3DConfig()).max_stamp_gap_factor)
    return ScanSequence(paths, stamps, source)


def read_times(path: Path) -> np.ndarray:
    from mapfuse.io.paths import require_file

    require_file(path, "times file")
    vals = []
    for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        try:
            v = float(tok[0])
        except ValueError:
            raise FileFormatError(f"{path}:{n}: not a time stamp: {line.strip()[:60]!r}") from None
        if not np.isfinite(v):
            raise FileFormatError(f"{path}:{n}: non-finite time stamp")
        vals.append(v)
    if not vals:
        raise FileFormatError(f"{path}: no time stamps")
    return np.array(vals)
