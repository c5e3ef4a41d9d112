"""Stereo pairs as a scan sequence: each pair through the stereo front end (rectify, SGBM, reproject) into
a cloud in the left camera's frame (x right, y down, z forward), coloured by the left image.

Pairs come from two globs (left and right images in name order, the same count) or a EuRoC ``mav0``
folder (cam0/ and cam1/ with data.csv and sensor.yaml). Stamps: a times file, the EuRoC data.csv, or the
left image names when every name is a number (integers above 1e15 are nanoseconds, EuRoC / ROS names),
else the index. Pairs are matched lazily, one at a time.
"""

from __future__ import annotations

import glob
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import InputError, MapfuseError
from mapfuse.mapping.sources.config import Stereo3DConfig
from mapfuse.mapping.sources.scans import _NUMBER, check_stamps, read_times

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pgm", ".ppm", ".bmp", ".tif", ".tiff")
NANOSECOND_NAMES = 1e15  # an integer name above this is a stamp in ns (EuRoC: 1403715273262142976)


def is_euroc_folder(path: Path) -> bool:
    return path.is_dir() and all((path / c / "data.csv").is_file() for c in ("cam0", "cam1"))


@dataclass
class StereoSequence:
    lefts: list[Path]
    rights: list[Path]
    stamps: np.ndarray
    stamp_source: str
    calib: object  # sensors.calibration.StereoCalibration
    cfg: Stereo3DConfig

    def __len__(self) -> int:
        return len(self.lefts)

    def subset(self, n: int) -> StereoSequence:
        return StereoSequence(self.lefts[:n], self.rights[:n], self.stamps[:n], self.stamp_source, self.calib, self.cfg)

    @property
    def max_depth(self) -> float:
        c = self.cfg
        return float(c.max_depth or c.max_depth_baselines * self.calib.baseline)

    def clouds(self) -> Iterator[tuple[PointCloud | None, str | None]]:
        import cv2

        from mapfuse.sensors import SGBMConfig, stereo_to_cloud

        c = self.cfg
        sgbm = SGBMConfig(block_size=c.block_size, uniqueness_ratio=c.uniqueness_ratio,
                          num_disparities=c.num_disparities)
        for lp, rp in zip(self.lefts, self.rights):
            left, right = cv2.imread(str(lp), cv2.IMREAD_UNCHANGED), cv2.imread(str(rp), cv2.IMREAD_UNCHANGED)
            if left is None or right is None:
                yield None, f"{lp if left is None else rp}: not a readable image"
                continue
            try:
                cloud, _ = stereo_to_cloud(left, right, self.calib, sgbm, c.min_depth, self.max_depth, c.scale)
            except MapfuseError as exc:
                yield None, f"{lp}: {exc}"
                continue
            yield cloud, None


def _images(spec: str, what: str) -> list[Path]:
    p = Path(spec)
    if p.is_dir():
        paths = [q for q in p.iterdir() if q.is_file() and q.suffix.lower() in IMAGE_SUFFIXES]
    else:
        paths = [Path(q) for q in glob.glob(spec) if Path(q).is_file()]
    if not paths:
        raise InputError(f"{what} {spec}: no images found")
    numeric = all(_NUMBER.match(q.stem) for q in paths)
    return sorted(paths, key=(lambda q: (float(q.stem), q.name)) if numeric else (lambda q: q.name))


def _euroc_camera(folder: Path) -> tuple[list[Path], np.ndarray]:
    csv = folder / "data.csv"
    paths, stamps = [], []
    for n, line in enumerate(csv.read_text(errors="replace").splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        tok = [t.strip() for t in line.split(",")]
        try:
            stamps.append(int(tok[0]) * 1e-9)
        except (ValueError, IndexError):
            raise InputError(f"{csv}:{n}: expected 'timestamp_ns,filename', got {line.strip()[:60]!r}") from None
        if len(tok) < 2 or not (folder / "data" / tok[1]).is_file():
            raise InputError(f"{csv}:{n}: image {tok[1] if len(tok) > 1 else '?'} missing in {folder / 'data'}")
        paths.append(folder / "data" / tok[1])
    return paths, np.array(stamps)


def stereo_sequence(left: str | None, right: str | None, calib_path: str | None, cfg: Stereo3DConfig,
                    times: str | None = None, folder: str | None = None, calib_right: str | None = None,
                    max_gap_factor: float | None = None) -> StereoSequence:
    """Pairs from ``left`` / ``right`` globs (or folders) or a EuRoC ``folder``; ``calib_path`` as `mapfuse stereo`
    reads it (a EuRoC folder defaults to its cam0/sensor.yaml)."""
    from mapfuse.sensors import read_calibration

    if folder is not None:
        f = Path(folder)
        lefts, stamps = _euroc_camera(f / "cam0")
        rights, stamps_r = _euroc_camera(f / "cam1")
        if len(lefts) != len(rights) or not np.allclose(stamps, stamps_r, atol=1e-3):
            raise InputError(f"{f}: cam0 and cam1 list different frames ({len(lefts)} and {len(rights)})")
        source = str(f / "cam0" / "data.csv")
        calib_path = calib_path or str(f / "cam0" / "sensor.yaml")
    else:
        if not (left and right):
            raise InputError("stereo input needs both --left and --right")
        lefts, rights = _images(left, "--left"), _images(right, "--right")
        if len(lefts) != len(rights):
            raise InputError(f"{len(lefts)} left and {len(rights)} right images: pairs need the same count")
        if times:
            stamps, source = read_times(Path(times)), times
            if len(stamps) != len(lefts):
                raise InputError(f"{times}: {len(stamps)} stamps for {len(lefts)} stereo pairs")
        elif all(_NUMBER.match(q.stem) for q in lefts):
            stamps, source = np.array([float(q.stem) for q in lefts]), "names"
            if np.all(stamps > NANOSECOND_NAMES):
                stamps = np.array([int(q.stem) * 1e-9 for q in lefts])
                source = "names (ns)"
        else:
            stamps, source = np.arange(len(lefts), dtype=float), "index"
    if calib_path is None:
        raise InputError("stereo pairs need --calib (EuRoC cam0 sensor.yaml, KITTI/ORB-SLAM yaml, mapfuse calibration)")
    if len(lefts) < 2:
        raise InputError(f"a sequence needs at least 2 stereo pairs, found {len(lefts)}")
    check_stamps(stamps, source, max_gap_factor)
    if cfg.min_depth is not None and cfg.max_depth is not None and cfg.min_depth >= cfg.max_depth:
        raise InputError(f"stereo3d.min_depth {cfg.min_depth} must be below max_depth {cfg.max_depth}")
    return StereoSequence(lefts, rights, stamps, source, read_calibration(calib_path, calib_right), cfg)
