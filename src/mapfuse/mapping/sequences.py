"""Scan sequences as input: CARMEN 2D laser logs and folders / globs of point clouds in name order.

A CARMEN FLASER line is ``FLASER n r_1..r_n x y theta odom_x odom_y odom_theta ipc_timestamp host
logger_timestamp``; the scan's stamp is its ipc_timestamp (the Freiburg relation files use it).
"""

from __future__ import annotations

import bz2
import glob
import gzip
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mapfuse.errors import FileFormatError, InputError

log = logging.getLogger(__name__)


@dataclass
class LaserLog:
    """A 2D laser log: per scan its stamp, ranges and the robot's wheel-odometry pose (x, y, yaw)."""

    source: str
    stamps: np.ndarray  # (N,) ipc timestamps [s]
    ranges: np.ndarray  # (N, beams) [m]
    odometry: np.ndarray  # (N, 3) x, y, yaw of the wheel odometry
    skipped_lines: list[int] = field(default_factory=list)  # 1-based numbers of corrupt FLASER lines
    stamp_backsteps: int = 0  # scans whose stamp is earlier than the one before (kept in log order)
    # the log's ODOM messages (M, 4: stamp, x, y, yaw) in log order, and per scan how many came before it:
    # the FLASER line's own odometry is the last message received, up to one message period old
    odom_messages: np.ndarray | None = None
    odom_before: np.ndarray | None = None  # (N,) int

    def __len__(self) -> int:
        return len(self.stamps)

    @property
    def beam_angles(self) -> np.ndarray:
        """Beam i at -90 deg + i * step over the 180 deg front field: 1 deg for 180/181 beams, 0.5 for 360/361.

        This is the CARMEN front-laser convention the Freiburg logs follow (181 and 361 beams include
        both ends of the field).
        """
        n = self.ranges.shape[1]
        step = np.pi / (180 * max(1, n // 180))
        return -np.pi / 2 + np.arange(n) * step

    def points(self, i: int, min_range: float, max_range: float) -> np.ndarray:
        """Scan ``i`` as (M, 2) points in the laser frame; readings outside (min, max) are no returns."""
        r = self.ranges[i]
        ok = (r > min_range) & (r < max_range)
        a = self.beam_angles[ok]
        return np.column_stack([r[ok] * np.cos(a), r[ok] * np.sin(a)])

    def subset(self, sel) -> LaserLog:
        return LaserLog(self.source, self.stamps[sel], self.ranges[sel], self.odometry[sel],
                        list(self.skipped_lines), self.stamp_backsteps, self.odom_messages,
                        None if self.odom_before is None else self.odom_before[sel])


def _open_text(path: Path):
    if path.suffix == ".bz2":
        return bz2.open(path, "rt", errors="replace")
    if path.suffix == ".gz":
        return gzip.open(path, "rt", errors="replace")
    return path.open("rt", errors="replace")


# A FLASER line of 1,000 beams is ~10 kB; a line without a newline far beyond that is a corrupt (or
# decompression-bomb) log, refused before it is held in memory whole.
MAX_LINE_CHARS = 1 << 20


def _bounded_lines(fh, path: Path):
    lineno = 0
    while True:
        line = fh.readline(MAX_LINE_CHARS + 1)
        if not line:
            return
        lineno += 1
        if len(line) > MAX_LINE_CHARS:
            raise FileFormatError(f"{path}: line {lineno} is longer than {MAX_LINE_CHARS} characters "
                                  "(not a CARMEN log?)")
        yield lineno, line


def read_carmen(path: str | Path, max_bad_fraction: float = 0.01, max_stamp_backstep_s: float = 1.0) -> LaserLog:
    """Read the FLASER scans of a CARMEN log (plain, .gz or .bz2) in log order.

    A corrupt FLASER line (wrong count, non-numbers) is skipped with a warning and listed in
    ``skipped_lines``; more than ``max_bad_fraction`` of them is an error. Stamps that step back by
    less than ``max_stamp_backstep_s`` are host-clock jitter (the Intel log has 631, up to 0.9 s): the
    scans stay in log order and are counted; a larger step back means a spliced or shuffled log: error.
    """
    from mapfuse.io.paths import require_file

    path = require_file(path, "log file")
    stamps, ranges, odo, bad = [], [], [], []
    odom_msgs, odom_before = [], []
    beams = None
    try:
        with _open_text(path) as fh:
            for lineno, line in _bounded_lines(fh, path):
                if line.startswith("ODOM"):
                    tok = line.split()
                    try:  # ODOM x y theta tv rv accel ipc_timestamp ...; a corrupt one is just not used
                        m = [float(tok[7]), float(tok[1]), float(tok[2]), float(tok[3])]
                    except (ValueError, IndexError):
                        continue
                    if np.all(np.isfinite(m)):
                        odom_msgs.append(m)
                    continue
                if not line.startswith("FLASER"):
                    continue
                tok = line.split()
                try:
                    n = int(tok[1])
                    if len(tok) != 2 + n + 9 or (beams is not None and n != beams):
                        raise ValueError("field count")
                    vals = np.array(tok[2:2 + n + 7], dtype=np.float64)
                    if not np.all(np.isfinite(vals)):
                        raise ValueError("non-finite")
                except (ValueError, IndexError):
                    bad.append(lineno)
                    continue
                beams = n
                ranges.append(vals[:n])
                odo.append(vals[n + 3:n + 6])
                stamps.append(vals[n + 6])
                odom_before.append(len(odom_msgs))
    except (OSError, EOFError, UnicodeDecodeError) as exc:
        raise FileFormatError(f"{path}: cannot read the log ({type(exc).__name__}: {exc})") from None
    if not stamps:
        raise FileFormatError(f"{path}: no valid FLASER line (is this a CARMEN log?)")
    total = len(stamps) + len(bad)
    if bad:
        if len(bad) > max_bad_fraction * total:
            raise FileFormatError(f"{path}: {len(bad)} of {total} FLASER lines are corrupt (first at line {bad[0]})")
        log.warning("%s: skipped %d corrupt FLASER lines (first at line %d)", path, len(bad), bad[0])
    st = np.asarray(stamps)
    d = np.diff(st)
    if np.any(d < -max_stamp_backstep_s):
        k = int(np.argmax(d < -max_stamp_backstep_s)) + 1
        raise FileFormatError(f"{path}: scan stamps go back by {st[k - 1] - st[k]:.3f} s at scan {k} "
                              f"({st[k]!r} after {st[k - 1]!r}; limit {max_stamp_backstep_s} s)")
    backsteps = int(np.sum(d < 0))
    if backsteps:
        log.warning("%s: %d scan stamps step back (at most %.3f s); scans kept in log order", path, backsteps,
                    -float(d.min()))
    msgs = np.asarray(odom_msgs, dtype=np.float64).reshape(-1, 4) if odom_msgs else None
    return LaserLog(str(path), st, np.vstack(ranges), np.vstack(odo), skipped_lines=bad, stamp_backsteps=backsteps,
                    odom_messages=msgs, odom_before=np.asarray(odom_before, dtype=np.int64) if msgs is not None else None)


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
