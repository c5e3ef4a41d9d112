"""CARMEN 2D laser logs (plain, .gz or .bz2): FLASER / RLASER, ROBOTLASER1/2 and RAWLASER1..4 messages.

``FLASER n r_1..r_n x y theta odom_x odom_y odom_theta ipc_timestamp [host [logger_timestamp]]`` (older
loggers wrote one or two trailing fields): the laser's pose and the robot's odometry pose, 180-deg front field.
``ROBOTLASER1 type start fov res max_range accuracy remission_mode n r_1..r_n m rem_1..rem_m laser_x laser_y
laser_theta robot_x robot_y robot_theta tv rv forward_safety side_safety turn_axis ipc_timestamp host
logger_timestamp``: its own field of view and resolution, the laser's and the robot's pose.
``RAWLASERk type start fov res max_range accuracy remission_mode n r_1..r_n m rem_1..rem_m ipc_timestamp host
logger_timestamp``: no pose; the robot's pose is the last ODOM message received.
The scan's stamp is its ipc_timestamp (the Freiburg relation files use it). Scan points are returned in the
robot frame: the laser's offset from the robot is the log's own laser pose seen from its robot pose.
"""

from __future__ import annotations

import bz2
import dataclasses
import gzip
import logging
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mapfuse.core.errors import FileFormatError

log = logging.getLogger(__name__)

# one laser kind is read per log, the first of these that it holds (a front laser before a rear one)
LASER_KINDS = ("ROBOTLASER1", "FLASER", "RAWLASER1", "ROBOTLASER2", "RLASER", "RAWLASER2", "RAWLASER3", "RAWLASER4")


@dataclass
class LaserLog:
    """A 2D laser log: per scan its stamp, ranges and the robot's wheel-odometry pose (x, y, yaw)."""

    source: str
    stamps: np.ndarray  # (N,) ipc timestamps [s]
    ranges: np.ndarray  # (N, beams) [m]; scans with fewer beams are padded with 0 (no return)
    odometry: np.ndarray | None  # (N, 3) x, y, yaw of the robot's wheel odometry; None: the log has none
    skipped_lines: list[int] = field(default_factory=list)  # 1-based numbers of corrupt laser lines
    stamp_backsteps: int = 0  # scans whose stamp is earlier than the one before (kept in log order)
    # the log's ODOM messages (M, 4: stamp, x, y, yaw) in log order, and per scan how many came before it:
    # the laser line's own odometry is the last message received, up to one message period old
    odom_messages: np.ndarray | None = None
    odom_before: np.ndarray | None = None  # (N,) int
    kind: str = "FLASER"  # the laser message read
    # per scan the first beam's angle and the step between beams [rad]; None: the FLASER convention
    # (beam_angles), which these logs' 180/181/360/361-beam front lasers follow
    angle_start: np.ndarray | None = None
    angle_step: np.ndarray | None = None
    laser_offset: np.ndarray | None = None  # (N, 3) the laser's pose in the robot frame; None: at the origin

    def __len__(self) -> int:
        return len(self.stamps)

    @property
    def beams(self) -> int:
        return self.ranges.shape[1]

    @property
    def beam_angles(self) -> np.ndarray:
        """Beam i at -90 deg + i * step over the 180 deg front field: 1 deg for 180/181 beams, 0.5 for 360/361.

        This is the CARMEN front-laser convention the Freiburg FLASER logs follow (181 and 361 beams include
        both ends of the field).
        """
        n = self.ranges.shape[1]
        step = np.pi / (180 * max(1, n // 180))
        return -np.pi / 2 + np.arange(n) * step

    def scan_angles(self, i: int) -> np.ndarray:
        if self.angle_start is None:
            return self.beam_angles
        return self.angle_start[i] + np.arange(self.beams) * self.angle_step[i]

    def points_laser_frame(self, i: int, min_range: float, max_range: float) -> np.ndarray:
        """Scan ``i`` as (M, 2) points in the laser's own frame; readings outside (min, max) are no returns."""
        r = self.ranges[i]
        ok = (r > min_range) & (r < max_range)
        a = self.scan_angles(i)[ok]
        return np.column_stack([r[ok] * np.cos(a), r[ok] * np.sin(a)])

    def points(self, i: int, min_range: float, max_range: float) -> np.ndarray:
        """Scan ``i`` as (M, 2) points in the robot frame (the laser offset applied)."""
        p = self.points_laser_frame(i, min_range, max_range)
        if self.laser_offset is None:
            return p
        x, y, t = self.laser_offset[i]
        c, s = np.cos(t), np.sin(t)
        return np.column_stack([c * p[:, 0] - s * p[:, 1] + x, s * p[:, 0] + c * p[:, 1] + y])

    def sensor_origin(self, i: int) -> np.ndarray:
        """The laser's position in the robot frame (where its rays start)."""
        return np.zeros(2) if self.laser_offset is None else self.laser_offset[i, :2].copy()

    def subset(self, sel) -> LaserLog:
        def cut(a):
            return None if a is None else a[sel]

        return dataclasses.replace(self, stamps=self.stamps[sel], ranges=self.ranges[sel],
                                   odometry=cut(self.odometry), skipped_lines=list(self.skipped_lines),
                                   odom_before=cut(self.odom_before), angle_start=cut(self.angle_start),
                                   angle_step=cut(self.angle_step), laser_offset=cut(self.laser_offset))


@dataclass
class _Scan:
    ranges: np.ndarray
    stamp: float
    laser_pose: np.ndarray | None  # odometry frame
    robot_pose: np.ndarray | None
    angle_start: float | None = None
    angle_step: float | None = None


def _finite(vals) -> np.ndarray:
    a = np.asarray(vals, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError("non-finite")
    return a


def _parse_flaser(tok: list[str]) -> _Scan:
    n = int(tok[1])
    extra = len(tok) - (2 + n + 6)  # ipc_timestamp, then host and logger_timestamp on newer loggers
    if n < 1 or not 1 <= extra <= 3:
        raise ValueError("field count")
    vals = _finite(tok[2:2 + n + 7])
    return _Scan(vals[:n], float(vals[n + 6]), vals[n:n + 3], vals[n + 3:n + 6])


def _parse_raw_header(tok: list[str]) -> tuple[float, float, int, int]:
    """(start angle, step, beams, index after the remissions) of a ROBOTLASER / RAWLASER line."""
    start, fov, res = (float(t) for t in tok[2:5])
    n = int(tok[8])
    m = int(tok[9 + n])
    if n < 1 or m < 0 or not (np.isfinite(start) and np.isfinite(res) and res > 0 and np.isfinite(fov)):
        raise ValueError("header")
    return start, res, n, 10 + n + m


def _parse_robotlaser(tok: list[str]) -> _Scan:
    start, res, n, k = _parse_raw_header(tok)
    if len(tok) != k + 11 + 3:
        raise ValueError("field count")
    ranges = _finite(tok[9:9 + n])
    poses = _finite(tok[k:k + 6])
    return _Scan(ranges, float(_finite([tok[-3]])[0]), poses[:3], poses[3:6], start, res)


def _parse_rawlaser(tok: list[str]) -> _Scan:
    start, res, n, k = _parse_raw_header(tok)
    if len(tok) != k + 3:
        raise ValueError("field count")
    return _Scan(_finite(tok[9:9 + n]), float(_finite([tok[-3]])[0]), None, None, start, res)


_PARSERS = {"FLASER": _parse_flaser, "RLASER": _parse_flaser, "ROBOTLASER1": _parse_robotlaser,
            "ROBOTLASER2": _parse_robotlaser, **{f"RAWLASER{k}": _parse_rawlaser for k in range(1, 5)}}


def _open_text(path: Path):
    if path.suffix == ".bz2":
        return bz2.open(path, "rt", errors="replace")
    if path.suffix == ".gz":
        return gzip.open(path, "rt", errors="replace")
    return path.open("rt", errors="replace")


# A laser line of 1,000 beams is ~10 kB; a line without a newline far beyond that is a corrupt (or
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


def _parse_odom(tok: list[str]):
    try:  # ODOM x y theta tv rv accel ipc_timestamp ...; a corrupt one is just not used
        m = [float(tok[7]), float(tok[1]), float(tok[2]), float(tok[3])]
    except (ValueError, IndexError):
        return None
    return m if np.all(np.isfinite(m)) else None


def _scan_lines(path: Path):
    """The log's laser lines by kind ({kind: [(lineno, tokens, ODOM messages before it)]}), its ODOM
    messages, and how many lines of each message name it holds."""
    by_kind: dict[str, list] = {}
    odom: list = []
    names: Counter = Counter()
    try:
        with _open_text(path) as fh:
            for lineno, line in _bounded_lines(fh, path):
                tok = line.split()
                if not tok or tok[0].startswith("#"):
                    continue
                names[tok[0]] += 1
                if tok[0] == "ODOM":
                    m = _parse_odom(tok)
                    if m is not None:
                        odom.append(m)
                elif tok[0] in _PARSERS:
                    by_kind.setdefault(tok[0], []).append((lineno, tok, len(odom)))
    except (OSError, EOFError, UnicodeDecodeError) as exc:
        raise FileFormatError(f"{path}: cannot read the log ({type(exc).__name__}: {exc})") from None
    return by_kind, odom, names


def _no_laser_error(path: Path, names: Counter) -> FileFormatError:
    found = ", ".join(f"{k} ({v})" for k, v in names.most_common(8)) or "no messages"
    return FileFormatError(f"{path}: no laser message of a known kind ({', '.join(LASER_KINDS)}); "
                           f"the log holds {found}")


def _robot_from_laser(robot: np.ndarray, laser: np.ndarray) -> np.ndarray:
    """The laser's pose in the robot frame, per scan (N, 3)."""
    d = laser[:, :2] - robot[:, :2]
    c, s = np.cos(robot[:, 2]), np.sin(robot[:, 2])
    yaw = np.arctan2(np.sin(laser[:, 2] - robot[:, 2]), np.cos(laser[:, 2] - robot[:, 2]))
    return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], yaw])


def read_carmen(path: str | Path, max_bad_fraction: float = 0.01) -> LaserLog:
    """Read the laser scans of a CARMEN log in log order (the first kind of LASER_KINDS it holds).

    A corrupt laser line (wrong count, non-numbers) is skipped with a warning and listed in
    ``skipped_lines``; more than ``max_bad_fraction`` of them is an error. Stamps that step back (host-clock
    jitter: the Intel log has 631, up to 0.9 s) keep the scans in log order, counted and warned about.
    """
    from mapfuse.io.paths import require_file

    path = require_file(path, "log file")
    by_kind, odom_msgs, names = _scan_lines(path)
    kind = next((k for k in LASER_KINDS if k in by_kind), None)
    if kind is None:
        raise _no_laser_error(path, names)
    parse = _PARSERS[kind]
    scans, bad, odom_before = [], [], []
    for lineno, tok, before in by_kind[kind]:
        try:
            scans.append(parse(tok))
        except (ValueError, IndexError):
            bad.append(lineno)
            continue
        odom_before.append(before)
    total = len(scans) + len(bad)
    if not scans:
        raise FileFormatError(f"{path}: no valid {kind} line among {total} (first corrupt at line {bad[0]})")
    if bad:
        if len(bad) > max_bad_fraction * total:
            raise FileFormatError(f"{path}: {len(bad)} of {total} {kind} lines are corrupt (first at line {bad[0]})")
        log.warning("%s: skipped %d corrupt %s lines (first at line %d)", path, len(bad), kind, bad[0])
    if kind.startswith("FLASER") or kind == "RLASER":
        beams = {len(s.ranges) for s in scans}
        if len(beams) > 1:  # the FLASER angle convention follows the beam count: one count per log
            raise FileFormatError(f"{path}: {kind} lines with {len(beams)} different beam counts "
                                  f"({', '.join(map(str, sorted(beams)))})")
    stamps = np.array([s.stamp for s in scans])
    backsteps = _warn_backsteps(path, stamps)
    msgs = np.asarray(odom_msgs, dtype=np.float64).reshape(-1, 4) if odom_msgs else None
    before = np.asarray(odom_before, dtype=np.int64)
    odometry, offset = _poses(scans, msgs, before)
    width = max(len(s.ranges) for s in scans)
    ranges = np.zeros((len(scans), width))
    for k, s in enumerate(scans):
        ranges[k, :len(s.ranges)] = s.ranges
    raw = scans[0].angle_start is not None
    return LaserLog(str(path), stamps, ranges, odometry, skipped_lines=bad, stamp_backsteps=backsteps,
                    odom_messages=msgs, odom_before=before if msgs is not None else None, kind=kind,
                    angle_start=np.array([s.angle_start for s in scans]) if raw else None,
                    angle_step=np.array([s.angle_step for s in scans]) if raw else None, laser_offset=offset)


def _warn_backsteps(path: Path, stamps: np.ndarray) -> int:
    d = np.diff(stamps)
    backsteps = int(np.sum(d < 0))
    if backsteps:
        k = int(np.argmin(d)) + 1
        log.warning("%s: %d scan stamps step back (at most %.3f s, at scan %d); scans mapped in log order",
                    path, backsteps, -float(d.min()), k)
    return backsteps


def _poses(scans: list[_Scan], msgs: np.ndarray | None, before: np.ndarray):
    """(odometry (N, 3) or None, laser offset (N, 3) or None) of the parsed scans."""
    if scans[0].robot_pose is not None:
        robot = np.vstack([s.robot_pose for s in scans])
        offset = _robot_from_laser(robot, np.vstack([s.laser_pose for s in scans]))
        return robot, (offset if np.any(np.abs(offset) > 1e-9) else None)
    if msgs is None:
        return None, None
    # RAWLASER: the last ODOM message received before the scan (the first one before any arrived)
    return msgs[np.clip(before - 1, 0, len(msgs) - 1), 1:].copy(), None
