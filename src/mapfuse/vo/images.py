"""Image sequences for the VO: a glob pattern, a folder or a video file (OpenCV VideoCapture), with
timestamps from a EuRoC data.csv, a times file or the frame rate; and the KITTI calib.txt reader."""

from __future__ import annotations

import glob as globmod
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.errors import FileFormatError, InputError
from mapfuse.sensors.calibration import PinholeCamera, StereoCalibration, read_calibration, validate_stereo

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mkv", ".mov", ".webm", ".m4v", ".mpg", ".mpeg")
DEFAULT_FPS = 10.0  # KITTI's rate, used when nothing else gives the frames' times


def read_image(path: str | Path, grey: bool = False) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FileFormatError(f"{path}: cannot read the image (missing, or not an image OpenCV can decode)")
    return img


def image_files(spec: str | Path) -> list[Path]:
    """Sorted image paths of a folder or a glob pattern (a EuRoC cam folder: its data/ subfolder)."""
    spec = str(spec)
    if any(ch in spec for ch in "*?["):
        files = [Path(p) for p in sorted(globmod.glob(spec))]
    else:
        folder = Path(spec)
        if not folder.is_dir():
            raise FileFormatError(f"{spec}: no such folder, glob pattern or video file")
        if (folder / "data").is_dir() and (folder / "data.csv").is_file():
            folder = folder / "data"
        files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)
    files = [p for p in files if p.suffix.lower() in IMAGE_EXTENSIONS]
    if not files:
        raise InputError(f"{spec}: no images ({', '.join(IMAGE_EXTENSIONS)}) found")
    return files


def is_video(spec: str | Path) -> bool:
    return Path(str(spec)).suffix.lower() in VIDEO_EXTENSIONS


def _euroc_stamps(files: list[Path]) -> np.ndarray | None:
    csv = files[0].parent.parent / "data.csv"
    if files[0].parent.name != "data" or not csv.is_file():
        return None
    table = {}
    for line in csv.read_text().splitlines():
        parts = [p.strip() for p in line.split(",")]
        if len(parts) >= 2 and not line.startswith("#"):
            table[parts[1]] = int(parts[0]) * 1e-9
    stamps = [table.get(f.name) for f in files]
    return None if any(s is None for s in stamps) else np.array(stamps)


def frame_times(files: list[Path], times_file: str | Path | None = None, fps: float | None = None) -> np.ndarray:
    if times_file is not None:
        try:
            t = np.loadtxt(times_file, ndmin=1, dtype=float)
        except (OSError, ValueError) as exc:
            raise FileFormatError(f"{times_file}: cannot read timestamps ({exc})") from None
        t = t[:, 0] if t.ndim == 2 else t
        if len(t) < len(files):
            raise InputError(f"{times_file}: {len(t)} timestamps for {len(files)} images")
        return t[:len(files)]
    if fps is None:
        stamps = _euroc_stamps(files)
        if stamps is not None:
            return stamps
    return np.arange(len(files)) / float(fps or DEFAULT_FPS)


def iter_images(spec: str | Path, times_file=None, fps: float | None = None, grey: bool = True,
                limit: int | None = None) -> Iterator[tuple[float, np.ndarray]]:
    """(timestamp, image) for every frame of a folder, glob or video."""
    if is_video(spec):
        yield from _iter_video(spec, fps, grey, limit)
        return
    files = image_files(spec)[:limit]
    for t, f in zip(frame_times(files, times_file, fps), files):
        yield float(t), read_image(f, grey)


def _iter_video(path, fps, grey, limit) -> Iterator[tuple[float, np.ndarray]]:
    if not Path(str(path)).is_file():
        raise FileFormatError(f"{path}: no such video file")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise FileFormatError(f"{path}: OpenCV cannot open the video")
    rate = fps or cap.get(cv2.CAP_PROP_FPS) or DEFAULT_FPS
    i = 0
    try:
        while limit is None or i < limit:
            ok, frame = cap.read()
            if not ok:
                break
            yield i / rate, (cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if grey and frame.ndim == 3 else frame)
            i += 1
    finally:
        cap.release()
    if i == 0:
        raise FileFormatError(f"{path}: the video has no readable frame")


def read_kitti_calib(path: str | Path, image_size: tuple[int, int] = (0, 0),
                     require_baseline: bool = False) -> StereoCalibration:
    """KITTI calib.txt: lines ``P0: 12 numbers`` and ``P1: ...`` (or the same without names). P0 is the
    left grey camera; the baseline is -P1[0, 3] / P1[0, 0]. Rectified, no distortion. Validated as every
    calibration is (finite pinhole K, a baseline no larger than a rig's; non-zero when ``require_baseline``)."""
    from mapfuse.io.safe_yaml import read_text_file

    path = Path(path)
    rows = {}
    lines = read_text_file(path, "calibration file", 1 << 20).splitlines()
    unnamed = 0
    for lineno, line in enumerate(lines, 1):
        s = line.strip()
        if not s:
            continue
        name, _, rest = s.partition(":") if ":" in s else (f"P{unnamed}", "", s)
        if ":" not in s:
            unnamed += 1
        vals = rest.split()
        if name.strip() in ("P0", "P1"):
            if len(vals) != 12:
                raise FileFormatError(f"{path}:{lineno}: {name} needs 12 numbers, got {len(vals)}")
            try:
                rows[name.strip()] = np.array([float(v) for v in vals]).reshape(3, 4)
            except ValueError:
                raise FileFormatError(f"{path}:{lineno}: non-numeric value") from None
    if "P0" not in rows:
        raise FileFormatError(f"{path}: no P0 line (KITTI calib.txt)")
    P0 = rows["P0"]
    K = P0[:, :3]
    if abs(K[0, 0]) < 1e-9:
        raise FileFormatError(f"{path}: P0 has a zero focal length")
    cam = PinholeCamera(K, np.zeros(5), image_size)
    baseline = 0.0
    if "P1" in rows:
        P1 = rows["P1"]
        baseline = -(P1[0, 3] - P0[0, 3]) / P1[0, 0]
    calib = StereoCalibration(cam, cam, tf.make_transform(None, [-baseline, 0, 0]), rectified=True)
    return validate_stereo(calib, str(path), require_baseline=require_baseline)


def _looks_kitti(path: Path) -> bool:
    try:
        head = path.read_text(errors="replace")[:4000]
    except OSError:
        return False
    first = head.strip().splitlines()[0] if head.strip() else ""
    return first.startswith("P0") or (len(first.split()) == 12 and ":" not in first)


def load_calibration(path: str | Path, right: str | Path | None = None,
                     monocular: bool = False) -> StereoCalibration:
    """Any calibration `mapfuse stereo` reads (EuRoC, KITTI/ORB-SLAM yaml, mapfuse/OpenCV yaml) or a KITTI
    calib.txt; ``monocular`` accepts a file without a stereo baseline."""
    from mapfuse.io.paths import require_file

    path = require_file(path, "calibration file")
    if _looks_kitti(path):
        return read_kitti_calib(path, require_baseline=not monocular)
    return read_calibration(path, right, require_baseline=not monocular)


def check_image_size(img: np.ndarray, calib: StereoCalibration, what: str = "image") -> None:
    w, h = calib.left.size
    if w and h and (img.shape[1], img.shape[0]) != (w, h):
        raise InputError(f"{what} is {img.shape[1]}x{img.shape[0]} but the calibration is for {w}x{h}")
