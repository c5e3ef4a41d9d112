"""Trajectory readers and writers: TUM, KITTI poses, EuRoC ground-truth CSV.

TUM:   ``t tx ty tz qx qy qz qw`` (quaternion order xyzw), seconds.
KITTI: 12 numbers per line, row-major 3x4 [R|t]; no stamps (index, or a times file).
EuRoC: ``timestamp[ns], px, py, pz, qw, qx, qy, qz, ...`` (quaternion order wxyz).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from mapfuse.core.choices import TRAJECTORY_FORMATS
from mapfuse.core.errors import FileFormatError
from mapfuse.core.trajectory import Trajectory
from mapfuse.io.atomic import write_text
from mapfuse.io.limits import DEFAULT_LIMITS


def trajectory_format(path: str | Path, fmt: str | None = None) -> str:
    if fmt:
        fmt = fmt.lower()
        if fmt not in TRAJECTORY_FORMATS:
            raise FileFormatError(f"unknown trajectory format {fmt!r}; known: {', '.join(TRAJECTORY_FORMATS)}")
        return fmt
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".tum":
        return "tum"
    if ext == ".kitti":
        return "kitti"
    if ext == ".csv":
        return "euroc"
    if ext == ".txt":
        # a TUM line has 8 numbers, a KITTI line 12: decide from the first data line
        for line in _lines(path):
            n = len(line[1].replace(",", " ").split())
            if n == 8:
                return "tum"
            if n == 12:
                return "kitti"
            raise FileFormatError(f"{path}:{line[0]}: {n} columns; TUM needs 8, KITTI 12 (use --format)")
        raise FileFormatError(f"{path}: empty trajectory file")
    raise FileFormatError(f"{path}: cannot tell the trajectory format from {ext!r}; pass a format (tum, kitti, euroc)")


def _lines(path: Path):
    from mapfuse.io.safe_yaml import read_text_file

    text = read_text_file(path, "trajectory file")
    for lineno, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if s and not s.startswith("#") and not s.startswith("%"):
            yield lineno, s


def _table(path: Path, width: int | tuple[int, int], delimiter: str | None = None) -> tuple[np.ndarray, list]:
    """The numbers and the line number of each row (for messages about a row).

    numpy parses the rows (C speed, no per-value Python objects: a million poses stay in megabytes); only
    when it refuses them does the line-by-line scan run, to name the first bad line."""
    import io
    import warnings

    lo, hi = (width, width) if isinstance(width, int) else width
    numbered = list(_lines(path))
    if not numbered:
        raise FileFormatError(f"{path}: no poses")
    linenos = [n for n, _ in numbered]
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            table = np.loadtxt(io.StringIO("\n".join(s for _, s in numbered)), delimiter=delimiter, ndmin=2,
                               dtype=np.float64, comments=None)
        ok = lo <= table.shape[1] <= hi
    except ValueError:
        ok = False
    if not ok:
        _raise_first_bad_line(path, numbered, lo, hi, delimiter)
    table = np.ascontiguousarray(table[:, :lo])
    if not np.all(np.isfinite(table)):
        bad = int(np.argmax(~np.all(np.isfinite(table), axis=1)))
        raise FileFormatError(f"{path}:{linenos[bad]}: non-finite value in pose {bad}")
    return table, linenos


def _raise_first_bad_line(path: Path, numbered: list, lo: int, hi: int, delimiter: str | None):
    for lineno, s in numbered:
        parts = s.split(delimiter) if delimiter else s.split()
        if not lo <= len(parts) <= hi:
            expect = str(lo) if lo == hi else f"{lo}..{hi}"
            raise FileFormatError(f"{path}:{lineno}: {len(parts)} columns, expected {expect}")
        if "_" in s:  # float() reads 1_000 as 1000
            raise FileFormatError(f"{path}:{lineno}: underscore in a number in {s[:60]!r}")
        try:
            [float(p) for p in parts]
        except ValueError:
            raise FileFormatError(f"{path}:{lineno}: non-numeric value in {s[:60]!r}") from None
    # each line fits alone, not together (an EuRoC row with a second one spliced on): name the first odd one
    widths = [len(s.split(delimiter) if delimiter else s.split()) for _, s in numbered]
    odd = next(k for k, w in enumerate(widths) if w != widths[0])
    raise FileFormatError(f"{path}:{numbered[odd][0]}: {widths[odd]} columns where line {numbered[0][0]} has "
                          f"{widths[0]} (two records on one line?)")


def quaternion_tolerance() -> float:
    """|norm(q) - 1| allowed; MAPFUSE_QUATERNION_TOLERANCE overrides it (``inf`` normalises any quaternion)."""
    value = os.environ.get("MAPFUSE_QUATERNION_TOLERANCE")
    if value is None:
        return DEFAULT_LIMITS.quaternion_norm_tolerance
    try:
        tol = float(value)
    except ValueError:
        raise FileFormatError(f"MAPFUSE_QUATERNION_TOLERANCE={value!r} is not a number") from None
    if not tol >= 0:
        raise FileFormatError(f"MAPFUSE_QUATERNION_TOLERANCE={value!r} must be >= 0")
    return tol


def _check_quaternions(path: Path, q: np.ndarray, linenos: list, tol: float) -> None:
    err = np.abs(np.linalg.norm(q, axis=1) - 1.0)
    if np.any(err > tol):
        i = int(np.argmax(err > tol))
        if not np.linalg.norm(q[i]) > 0:
            raise FileFormatError(f"{path}:{linenos[i]}: quaternion with zero norm: a corrupt pose")
        raise FileFormatError(f"{path}:{linenos[i]}: quaternion norm {np.linalg.norm(q[i]):.6g} is off 1 by more than "
                              f"{tol:g}: a corrupt pose (set MAPFUSE_QUATERNION_TOLERANCE=inf to normalise anyway)")


def _check_rotations(path: Path, R: np.ndarray, linenos: list, tol: float) -> None:
    err = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad = (err > tol) | (det < 0)
    if np.any(bad):
        i = int(np.argmax(bad))
        raise FileFormatError(f"{path}:{linenos[i]}: the rotation block is not orthonormal (|R^T R - I| = {err[i]:.3g}, "
                              f"det {det[i]:.3g}; at most {tol:g} is rounding)")


def read_trajectory(path: str | Path, fmt: str | None = None, timestamps: np.ndarray | None = None,
                    ordered_stamps: bool = True) -> Trajectory:
    """Read a trajectory; ``timestamps`` gives KITTI poses their times (index otherwise).

    Stamps that step back are an error unless ``ordered_stamps`` is False (poses paired by index, e.g.
    a laser log whose host clock jitters, as the Intel log's does)."""
    path = Path(path)
    from mapfuse.io.bags import is_bag, read_bag_trajectory

    if fmt in (None, "bag") and is_bag(path):  # ROS 1/2 bag: its one Odometry / PoseStamped topic
        return read_bag_trajectory(path)
    fmt = trajectory_format(path, fmt)
    tol = quaternion_tolerance()
    if fmt == "tum":
        table, linenos = _table(path, 8)
        _check_quaternions(path, table[:, 4:8], linenos, tol)
        traj = Trajectory.from_positions_quats(table[:, 0], table[:, 1:4], table[:, 4:8], order="xyzw")
    elif fmt == "kitti":
        table, linenos = _table(path, 12)
        poses = np.tile(np.eye(4), (len(table), 1, 1))
        poses[:, :3, :] = table.reshape(-1, 3, 4)
        # the quaternion tolerance (0.01) let a rotation off by 0.008 through; its variable still overrides
        rot_tol = tol if "MAPFUSE_QUATERNION_TOLERANCE" in os.environ else DEFAULT_LIMITS.pose_rotation_tolerance
        _check_rotations(path, poses[:, :3, :3], linenos, rot_tol)
        stamps = np.arange(len(table), dtype=float) if timestamps is None else np.asarray(timestamps, float)
        if len(stamps) != len(poses):
            raise FileFormatError(f"{path}: {len(poses)} poses but {len(stamps)} timestamps")
        traj = Trajectory(stamps, poses)
    else:
        table, linenos = _table(path, (8, 64), delimiter=",")
        _check_quaternions(path, table[:, 4:8], linenos, tol)
        traj = Trajectory.from_positions_quats(table[:, 0] * 1e-9, table[:, 1:4], table[:, 4:8], order="wxyz")
    if not ordered_stamps:
        return traj
    try:
        traj.check_monotonic()
    except Exception as exc:
        raise FileFormatError(f"{path}: {exc}") from None
    return traj


def _num(v: float) -> str:
    return repr(float(v))


def write_trajectory(path: str | Path, traj: Trajectory, fmt: str | None = None) -> None:
    """Write atomically with full float64 precision."""
    path = Path(path)
    fmt = trajectory_format(path, fmt) if fmt or path.suffix.lower() in (".tum", ".kitti", ".csv") else "tum"
    if fmt == "tum":
        q = traj.quaternions("xyzw")
        rows = np.column_stack([traj.timestamps, traj.positions, q])
        text = "# timestamp tx ty tz qx qy qz qw\n" + "\n".join(" ".join(_num(v) for v in r) for r in rows)
    elif fmt == "kitti":
        rows = traj.poses[:, :3, :].reshape(len(traj), 12)
        text = "\n".join(" ".join(_num(v) for v in r) for r in rows)
    else:
        q = traj.quaternions("wxyz")
        stamps = np.round(traj.timestamps * 1e9).astype(np.int64)
        lines = ["#timestamp [ns],p_x [m],p_y [m],p_z [m],q_w [],q_x [],q_y [],q_z []"]
        for s, p, qq in zip(stamps, traj.positions, q):
            lines.append(",".join([str(int(s))] + [_num(v) for v in (*p, *qq)]))
        text = "\n".join(lines)
    write_text(path, text + "\n")


__all__ = ["read_trajectory", "write_trajectory", "trajectory_format", "TRAJECTORY_FORMATS"]
