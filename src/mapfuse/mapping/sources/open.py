"""What a mapping input is: a 2D laser log, or a 3D sequence (clouds, RGB-D frames, stereo pairs), opened as one."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mapfuse.core.errors import InputError

LOG_SUFFIXES = (".clf", ".log", ".carmen")


def is_log(path: Path) -> bool:
    """A CARMEN laser log (optionally .gz / .bz2) rather than a folder or glob of clouds."""
    name = path.name.lower()
    for comp in (".bz2", ".gz"):
        if name.endswith(comp):
            name = name[: -len(comp)]
    return path.is_file() and name.endswith(LOG_SUFFIXES)


def is_2d_log(path: Path) -> bool:
    """A 2D laser log: a CARMEN file, or a ROS bag (its LaserScan topic; a bag without one is refused when read)."""
    from mapfuse.io.bags import is_bag

    return is_log(path) or is_bag(path)


@dataclass
class SequenceInputs:
    """Where a 3D sequence comes from: ``scans`` (a folder or glob of clouds, an RGB-D folder, a EuRoC mav0
    folder) or ``left`` / ``right`` image globs with ``calib``; the rest refine how each kind is read."""

    scans: str | None = None
    times: str | None = None
    intrinsics: tuple[float, float, float, float] | None = None
    depth_scale: float | None = None
    left: str | None = None
    right: str | None = None
    calib: str | None = None
    calib_right: str | None = None


def open_sequence(inputs: SequenceInputs, cfg):
    """The 3D sequence ``inputs`` name, read with the mapping config ``cfg`` (its rgbd, scans3d and stereo3d
    sections; given intrinsics and depth scale are written into ``cfg.rgbd``), and a word for its kind.

    A flag that does not fit the input's kind is refused with a one-line InputError."""
    from mapfuse.mapping.sources.rgbd import is_rgbd_folder, rgbd_sequence
    from mapfuse.mapping.sources.scans import scan_sequence
    from mapfuse.mapping.sources.stereo_pairs import is_euroc_folder, stereo_sequence

    a = inputs
    gap = cfg.scans3d.max_stamp_gap_factor
    if a.left or a.right or (a.scans and is_euroc_folder(Path(a.scans))):
        if a.intrinsics or a.depth_scale is not None:
            raise InputError("--intrinsics / --depth-scale are for RGB-D folders; stereo pairs take --calib")
        folder = None if a.left or a.right else a.scans
        if folder and a.times:
            raise InputError("--times is for image globs; a EuRoC folder's stamps come from cam0/data.csv")
        seq = stereo_sequence(a.left, a.right, a.calib, cfg.stereo3d, a.times, folder, a.calib_right, gap)
        return seq, "stereo pairs"
    if a.calib or a.calib_right:
        flag = "--calib" if a.calib else "--calib-right"
        raise InputError(f"{flag} is for stereo pairs (--left / --right or a EuRoC folder)")
    src = Path(a.scans)
    if is_rgbd_folder(src):
        if a.intrinsics:
            cfg.rgbd.fx, cfg.rgbd.fy, cfg.rgbd.cx, cfg.rgbd.cy = a.intrinsics
        if a.depth_scale is not None:
            cfg.rgbd.depth_scale = a.depth_scale
        if a.times:
            raise InputError("--times is for cloud sequences; RGB-D stamps come from associations.txt or the names")
        return rgbd_sequence(src, cfg.rgbd, gap), "RGB-D frames"
    if a.intrinsics or a.depth_scale is not None:
        raise InputError(f"{src}: --intrinsics / --depth-scale need an RGB-D folder (depth/ with images)")
    return scan_sequence(a.scans, a.times, cfg.scans3d), "clouds"
