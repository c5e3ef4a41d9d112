"""RGB-D frame folders as a scan sequence: each depth image back-projected to a cloud in the camera frame.

Layouts: TUM (``depth/`` + ``rgb/`` with ``associations.txt`` as written by TUM's associate.py, or
``depth.txt``) and numbered frames (``depth/1.pgm`` ... with ``color/`` or ``rgb/`` beside, as the
slambook2 sample). The intrinsics and depth scale are the camera's and must be given; frames are
read lazily. The colour image of a frame (the association's other image, or the numbered frame in
``color/`` / ``rgb/``) colours its points; a frame without a readable colour image of the depth's size
stays grey (no colour), which the map then drops for every frame, with a warning.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import InputError
from mapfuse.mapping.sources.config import RGBDConfig
from mapfuse.mapping.sources.scans import _NUMBER, check_stamps

DEPTH_SUFFIXES = (".png", ".pgm", ".tif", ".tiff")
COLOR_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".bmp")
COLOR_FOLDERS = ("color", "rgb")
ASSOCIATION_FILES = ("associations.txt", "associate.txt", "association.txt")


def is_rgbd_folder(path: Path) -> bool:
    d = path / "depth"
    return path.is_dir() and d.is_dir() and any(q.suffix.lower() in DEPTH_SUFFIXES for q in d.iterdir())


@dataclass
class RGBDSequence:
    depth_paths: list[Path]
    stamps: np.ndarray
    stamp_source: str
    cfg: RGBDConfig
    color_paths: list[Path | None] | None = None  # one per frame; None: no colour

    def __len__(self) -> int:
        return len(self.depth_paths)

    def subset(self, n: int) -> RGBDSequence:
        colors = None if self.color_paths is None else self.color_paths[:n]
        return RGBDSequence(self.depth_paths[:n], self.stamps[:n], self.stamp_source, self.cfg, colors)

    def _color(self, i: int, shape) -> np.ndarray | None:
        import cv2

        p = None if self.color_paths is None else self.color_paths[i]
        if p is None:
            return None
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)  # BGR
        if img is None or img.shape[:2] != tuple(shape):
            return None
        return img[:, :, ::-1]

    @property
    def K(self) -> np.ndarray:
        c = self.cfg
        return np.array([[c.fx, 0, c.cx], [0, c.fy, c.cy], [0, 0, 1.0]])

    def clouds(self) -> Iterator[tuple[PointCloud | None, str | None]]:
        import cv2

        from mapfuse.sensors.depth import depth_to_cloud

        c = self.cfg
        for i, p in enumerate(self.depth_paths):
            depth = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if depth is None or depth.ndim != 2:
                yield None, f"{p}: not a readable single-channel depth image"
                continue
            try:
                yield depth_to_cloud(depth, self.K, c.depth_scale, self._color(i, depth.shape), min_depth=c.min_depth,
                                     max_depth=c.max_depth, stride=c.stride), None
            except InputError as exc:
                yield None, f"{p}: {exc}"


def _associations(folder: Path) -> tuple[list[Path], np.ndarray] | None:
    for name in ASSOCIATION_FILES:
        f = folder / name
        if not f.is_file():
            continue
        paths, stamps, colors = [], [], []
        for n, line in enumerate(f.read_text(errors="replace").splitlines(), 1):
            tok = line.split()
            if not tok or tok[0].startswith("#"):
                continue
            pairs = list(zip(tok[0::2], tok[1::2]))
            hit = [(t, q) for t, q in pairs if "depth" in q]
            if len(tok) < 4 or not hit:
                raise InputError(f"{f}:{n}: expected 'stamp rgb/x.png stamp depth/x.png', got {line.strip()[:60]!r}")
            try:
                stamps.append(float(hit[0][0]))
            except ValueError:
                raise InputError(f"{f}:{n}: not a time stamp: {hit[0][0]!r}") from None
            paths.append(folder / hit[0][1])
            other = [q for t, q in pairs if "depth" not in q and Path(q).suffix.lower() in COLOR_SUFFIXES]
            colors.append(folder / other[0] if other and (folder / other[0]).is_file() else None)
        return paths, np.array(stamps), colors
    return None


def _numbered_colors(folder: Path, depth_paths: list[Path]) -> list[Path | None]:
    """The colour image with the depth image's name (any image suffix) in color/ or rgb/."""
    out = []
    for d in depth_paths:
        hit = next((folder / sub / (d.stem + suf) for sub in COLOR_FOLDERS for suf in COLOR_SUFFIXES
                    if (folder / sub / (d.stem + suf)).is_file()), None)
        out.append(hit)
    return out


def rgbd_sequence(folder: str | Path, cfg: RGBDConfig, max_gap_factor: float | None = None) -> RGBDSequence:
    folder = Path(folder)
    if not is_rgbd_folder(folder):
        raise InputError(f"{folder}: not an RGB-D folder (needs depth/ with images)")
    missing = [k for k in ("fx", "fy", "cx", "cy") if getattr(cfg, k) is None]
    if missing:
        raise InputError(f"{folder}: RGB-D frames need the camera intrinsics (--intrinsics FX FY CX CY); "
                         f"missing {', '.join(missing)}")
    if not cfg.depth_scale > 0:
        raise InputError(f"depth scale must be positive, got {cfg.depth_scale}")
    assoc = _associations(folder)
    if assoc is not None:
        paths, stamps, colors = assoc
        source = "associations"
        for p in paths:
            if not p.is_file():
                raise InputError(f"{p}: listed in the associations but missing")
    else:
        paths = [q for q in (folder / "depth").iterdir() if q.suffix.lower() in DEPTH_SUFFIXES]
        numeric = all(_NUMBER.match(q.stem) for q in paths)
        paths.sort(key=(lambda q: float(q.stem)) if numeric else (lambda q: q.name))
        # numbered frames 1, 2, ... are indices; TUM names are seconds
        stamps = np.array([float(q.stem) for q in paths]) if numeric else np.arange(len(paths), dtype=float)
        source = "names" if numeric else "index"
        colors = _numbered_colors(folder, paths)
    if len(paths) < 2:
        raise InputError(f"{folder}: a sequence needs at least 2 depth frames, found {len(paths)}")
    check_stamps(stamps, str(folder), max_gap_factor)
    return RGBDSequence(paths, stamps, source, cfg, colors)
