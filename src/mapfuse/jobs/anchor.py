"""Geo-reference a robot's own map from positions it recorded (GNSS fixes, surveyed markers): the aerial/ground
paper's ground robot arrives with a map in its SLAM frame and a stream of positions in a CRS; fitting the SLAM
trajectory to those positions (Umeyama, robust to multipath jumps) carries the map into the CRS.

Positions are read as CSV (t, x, y, z or named columns), TUM, or NMEA 0183 (GGA fixes; RMC dates make the
stamps Unix time), converted to the output CRS with pyproj and matched to the trajectory by time. The fit is
a least-median-of-squares search over three-point samples (no threshold to choose; it survives up to half the
fixes being wrong), then a least-squares refit on the fixes within ``inlier_sigmas`` robust standard
deviations of it. Residuals of every fix are reported.
"""

from __future__ import annotations

import calendar
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from pydantic import Field

from mapfuse.core import transforms as tf
from mapfuse.core.alignment import umeyama
from mapfuse.core.errors import FileFormatError, InputError
from mapfuse.core.trajectory import Trajectory
from mapfuse.core.typed_config import Bool, Int, Pos, typed_config

POSITION_FORMATS = ("csv", "tum", "nmea")
_COLUMN_NAMES = {
    "t": ("t", "time", "timestamp", "stamp", "timestamp_s", "time_s", "#timestamp"),
    "x": ("x", "lon", "longitude", "easting", "e", "longitude_deg"),
    "y": ("y", "lat", "latitude", "northing", "n", "latitude_deg"),
    "z": ("z", "alt", "altitude", "height", "h", "up", "height_m", "altitude_m"),
}


@typed_config
class AnchorConfig:
    """Settings of ``mapfuse anchor`` (types and ranges checked when made)."""

    # monocular SLAM maps have no metric scale: fitted by default; a metric (stereo, LiDAR, wheel) SLAM
    # trajectory is better fitted rigidly (with_scale: false), so that position noise cannot shrink the map
    with_scale: Bool = True
    # a fix is matched to the trajectory interpolated at its stamp when the poses around it are at most this far
    # apart in time (1 s: GNSS at 1-10 Hz against SLAM keyframes a few per second)
    max_gap_s: Pos = 1.0
    # fixes further than this many robust standard deviations (1.4826 x median residual) from the
    # least-median fit are outliers. SLAM errors are not Gaussian (drift): at 3, 2-13 % of clean fixes were
    # flagged on the four real trajectories of evo_trajectories (ORB mono fr2_desk, fr1_xyz, OpenVINS V1_01,
    # ORB KITTI 00, ground truth as 1 Hz fixes); at 6, 0-1 clean fixes, and every fix moved 5-30 m was flagged
    inlier_sigmas: Pos = 6.0
    # three-point samples tried by the least-median search (each an Umeyama fit on three fixes)
    samples: Int = Field(500, ge=1)
    seed: Int = 0
    # the fit needs the matched positions to span a plane: the second spread direction at least this fraction
    # of the first (a straight drive leaves the rotation about the line undetermined)
    min_spread_ratio: Pos = 0.01

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Positions:
    timestamps: np.ndarray  # (N,) s
    xyz: np.ndarray  # (N, 3) in the output CRS
    source: str


@dataclass
class AnchorResult:
    T_crs_map: np.ndarray  # 4x4 similarity (rigid with with_scale off): map / SLAM frame -> CRS
    scale: float
    matched: np.ndarray  # (M,) indices of the fixes matched to the trajectory
    residuals: np.ndarray  # (M, 3) fix - T @ trajectory position, CRS units
    inliers: np.ndarray  # (M,) bool
    metrics: dict


def read_positions(path: str | Path, fmt: str | None = None, crs_in=None, crs_out=None) -> Positions:
    """Fixes from ``path`` in ``crs_out`` (pyproj CRS objects; ``crs_in`` None: already in ``crs_out``, or WGS 84
    for NMEA). CSV / TUM columns are x = easting or longitude, y = northing or latitude, z = height."""
    from mapfuse.io.paths import require_file

    path = require_file(path, "positions")
    fmt = fmt or _guess_format(path)
    if fmt not in POSITION_FORMATS:
        raise InputError(f"unknown positions format {fmt!r}; use one of {', '.join(POSITION_FORMATS)}")
    if fmt == "nmea":
        t, xyz = _read_nmea(path)
        if crs_in is None:
            import pyproj

            crs_in = pyproj.CRS.from_epsg(4979)  # lon, lat, ellipsoidal height: what GGA gives
    elif fmt == "tum":
        t, xyz = _read_columns(path, names=False)
    else:
        t, xyz = _read_columns(path, names=True)
    if len(t) == 0:
        raise FileFormatError(f"{path}: no positions")
    if not np.all(np.isfinite(xyz)) or not np.all(np.isfinite(t)):
        raise FileFormatError(f"{path}: a position or stamp is not a finite number")
    order = np.argsort(t, kind="stable")
    if np.any(np.diff(t[order]) == 0):
        raise FileFormatError(f"{path}: two positions share a timestamp")
    t, xyz = t[order], xyz[order]
    if crs_in is not None and crs_out is not None and not crs_in.equals(crs_out):
        import pyproj

        tr = pyproj.Transformer.from_crs(crs_in, crs_out, always_xy=True)
        x, y, z = tr.transform(xyz[:, 0], xyz[:, 1], xyz[:, 2])
        xyz = np.column_stack([x, y, z])
        if not np.all(np.isfinite(xyz)):
            raise InputError(f"{path}: positions outside the area of {crs_out.name}")
    return Positions(t, xyz, str(path))


def _guess_format(path: Path) -> str:
    head = path.read_text(errors="replace")[:4096]
    if head.lstrip().startswith("$"):
        return "nmea"
    if path.suffix.lower() in (".nmea", ".gps"):
        return "nmea"
    return "csv" if ("," in head or path.suffix.lower() == ".csv") else "tum"


def _read_columns(path: Path, names: bool) -> tuple[np.ndarray, np.ndarray]:
    """t, x, y, z from whitespace or comma separated text: by header names when there is a header, else the
    first four columns (TUM's t x y z, quaternions ignored)."""
    lines = [ln.strip() for ln in path.read_text(errors="replace").splitlines()]
    lines = [ln for ln in lines if ln]
    cols = [0, 1, 2, 3]
    rows = []
    for i, ln in enumerate(lines):
        fields = [f.strip() for f in (ln.split(",") if "," in ln else ln.split())]
        if ln.startswith("#") and not names:
            continue
        try:
            values = [float(fields[c]) for c in cols]
        except (ValueError, IndexError):
            if i == 0 and names:  # a header: find the columns by name
                cols = _columns_by_name([f.lstrip("#").strip().lower() for f in fields], path)
                continue
            if ln.startswith("#"):
                continue
            raise FileFormatError(f"{path}:{i + 1}: expected t, x, y, z numbers, got {ln[:80]!r}") from None
        rows.append(values)
    data = np.array(rows, float).reshape(-1, 4)
    return data[:, 0], data[:, 1:4]


def _columns_by_name(header: list[str], path: Path) -> list[int]:
    out = []
    for key, aliases in _COLUMN_NAMES.items():
        hits = [i for i, h in enumerate(header) if h in aliases]
        if not hits:
            raise FileFormatError(f"{path}: the header names no {key} column (one of {', '.join(aliases)})")
        out.append(hits[0])
    return out


def _nmea_ok(sentence: str) -> bool:
    if "*" not in sentence:
        return True  # no checksum given
    body, _, given = sentence[1:].partition("*")
    check = 0
    for ch in body:
        check ^= ord(ch)
    try:
        return check == int(given[:2], 16)
    except ValueError:
        return False


def _nmea_angle(value: str, hemisphere: str, degree_digits: int) -> float:
    deg = float(value[:degree_digits])
    minutes = float(value[degree_digits:])
    out = deg + minutes / 60.0
    return -out if hemisphere in ("S", "W") else out


def _read_nmea(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """GGA fixes with a valid quality (1-5, 8: not 0 / invalid); height = MSL altitude + geoid separation
    (ellipsoidal, as EPSG:4979 wants). Stamps: seconds of the day, Unix time once an RMC sentence gave the date."""
    stamps, xyz, bad = [], [], 0
    day = None  # Unix time of 00:00 UTC of the current date (from RMC)
    for lineno, raw in enumerate(path.read_text(errors="replace").splitlines(), 1):
        line = raw.strip()
        if not line.startswith("$"):
            continue
        if not _nmea_ok(line):
            bad += 1
            continue
        fields = line.split("*")[0].split(",")
        kind = fields[0][3:]
        try:
            if kind == "RMC" and len(fields) > 9 and len(fields[9]) == 6:
                d = fields[9]
                day = calendar.timegm((2000 + int(d[4:6]), int(d[2:4]), int(d[0:2]), 0, 0, 0))
            elif kind == "GGA" and len(fields) > 11:
                if not fields[6] or int(fields[6]) in (0, 6, 7) or not fields[2] or not fields[4]:
                    continue  # no fix, dead reckoning or manual input
                hms = fields[1]
                sod = int(hms[0:2]) * 3600 + int(hms[2:4]) * 60 + float(hms[4:])
                lat = _nmea_angle(fields[2], fields[3], 2)
                lon = _nmea_angle(fields[4], fields[5], 3)
                height = float(fields[9]) + (float(fields[11]) if fields[11] else 0.0)
                stamps.append(sod + (day or 0))
                xyz.append((lon, lat, height))
        except ValueError:
            raise FileFormatError(f"{path}:{lineno}: malformed {kind} sentence {line[:80]!r}") from None
    if bad and not stamps:
        raise FileFormatError(f"{path}: {bad} NMEA sentences with a wrong checksum and no valid fix")
    return np.array(stamps, float), np.array(xyz, float).reshape(-1, 3)


def fit_anchor(trajectory: Trajectory, positions: Positions, config: AnchorConfig | None = None) -> AnchorResult:
    """T_crs_map fitted to the fixes the trajectory covers in time (see the module docstring)."""
    from mapfuse.eval.association import interpolate_poses

    cfg = config or AnchorConfig()
    if len(trajectory) < 2:
        raise InputError(f"the trajectory has {len(trajectory)} poses; anchoring needs at least 2")
    trajectory.check_monotonic()
    poses, inside = interpolate_poses(trajectory, positions.timestamps, cfg.max_gap_s)
    matched = np.flatnonzero(inside)
    if len(matched) < 3:
        raise InputError(f"only {len(matched)} of {len(positions.timestamps)} positions fall within the trajectory's "
                         f"time ({trajectory.timestamps[0]:.3f}-{trajectory.timestamps[-1]:.3f} s; positions "
                         f"{positions.timestamps[0]:.3f}-{positions.timestamps[-1]:.3f} s): need 3")
    src, dst = poses[:, :3, 3], positions.xyz[matched]
    centre = dst.mean(axis=0)  # projected coordinates are large: fit about their centre
    dst_c = dst - centre
    spread = np.linalg.svd(dst_c - dst_c.mean(axis=0), compute_uv=False)
    if spread[0] <= 0 or spread[1] < cfg.min_spread_ratio * spread[0]:
        raise InputError(f"the {len(matched)} matched positions lie on a line (spread {spread[1]:.3g} across vs "
                         f"{spread[0]:.3g} along): the rotation about it is not determined")
    T_c = _least_median(src, dst_c, cfg)
    r = np.linalg.norm(dst_c - tf.apply(T_c, src), axis=1)
    sigma = 1.4826 * float(np.median(r))
    inliers = r <= max(cfg.inlier_sigmas * sigma, 1e-9 * (spread[0] + 1.0))
    if inliers.sum() >= 3:
        T_c = umeyama(src[inliers], dst_c[inliers], with_scale=cfg.with_scale)
        r = np.linalg.norm(dst_c - tf.apply(T_c, src), axis=1)
        sigma = 1.4826 * float(np.median(r[inliers]))
        inliers = r <= max(cfg.inlier_sigmas * sigma, 1e-9 * (spread[0] + 1.0))
        T_c = umeyama(src[inliers], dst_c[inliers], with_scale=cfg.with_scale)
    T = tf.translation_matrix(centre) @ T_c
    res = dst - tf.apply(T, src)
    norm = np.linalg.norm(res, axis=1)
    scale = float(np.cbrt(np.linalg.det(T[:3, :3])))
    metrics = {
        "T_crs_map": T, "scale": scale, "with_scale": cfg.with_scale,
        "positions": {"given": int(len(positions.timestamps)), "matched": int(len(matched)),
                      "inliers": int(inliers.sum()), "outliers": int((~inliers).sum())},
        "residuals": {"unit": "CRS units (metres for a metric CRS)","rmse": float(np.sqrt(np.mean(norm[inliers] ** 2))), "median": float(np.median(norm[inliers])),
                        "max": float(norm[inliers].max()), "horizontal_rmse": float(np.sqrt(np.mean(
                            np.sum(res[inliers, :2] ** 2, axis=1)))),
                        "vertical_rmse": float(np.sqrt(np.mean(res[inliers, 2] ** 2))),
                        "outlier_threshold": float(cfg.inlier_sigmas * sigma)},
        "method": "least-median-of-squares over 3-fix samples, then Umeyama on the inliers",
    }
    return AnchorResult(T, scale, matched, res, inliers, metrics)


def _least_median(src: np.ndarray, dst: np.ndarray, cfg: AnchorConfig) -> np.ndarray:
    """The similarity (or rigid transform) of three-fix samples with the smallest median residual; the fit on
    every fix is one more candidate (it wins when there are no outliers)."""
    rng = np.random.default_rng(cfg.seed)
    best = umeyama(src, dst, with_scale=cfg.with_scale)
    best_med = float(np.median(np.linalg.norm(dst - tf.apply(best, src), axis=1)))
    n = len(src)
    for _ in range(cfg.samples if n > 3 else 0):
        idx = rng.choice(n, 3, replace=False)
        a = dst[idx]
        if np.linalg.norm(np.cross(a[1] - a[0], a[2] - a[0])) < 1e-12 * (1.0 + np.abs(a).max()) ** 2:
            continue  # collinear sample
        try:
            T = umeyama(src[idx], dst[idx], with_scale=cfg.with_scale)
        except InputError:
            continue
        med = float(np.median(np.linalg.norm(dst - tf.apply(T, src), axis=1)))
        if med < best_med:
            best, best_med = T, med
    return best
