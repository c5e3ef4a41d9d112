"""One call from image paths to a VO result: monocular (left images only) or stereo (with right images),
undistorting a distorted monocular camera first. Used by `mapfuse vo`, `georef --moving-images` and the demo."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from mapfuse.core.errors import InputError
from mapfuse.sensors.calibration import StereoCalibration
from mapfuse.vo.config import VOConfig
from mapfuse.vo.images import check_image_size, iter_images
from mapfuse.vo.mono import MonoVO
from mapfuse.vo.stereo import StereoVO
from mapfuse.vo.tracker import VOResult

log = logging.getLogger(__name__)


class _Undistorter:
    def __init__(self, calib: StereoCalibration):
        self.calib = calib
        self.maps = None

    def __call__(self, img: np.ndarray) -> np.ndarray:
        cam = self.calib.left
        if self.calib.rectified or not np.any(cam.dist):
            return img
        if self.maps is None:
            size = (img.shape[1], img.shape[0])
            self.maps = cv2.initUndistortRectifyMap(cam.K, cam.dist, None, cam.K, size, cv2.CV_32FC1)
        return cv2.remap(img, self.maps[0], self.maps[1], cv2.INTER_LINEAR)


def run_mono_frames(frames, calib: StereoCalibration, config: VOConfig | None = None, progress=None) -> VOResult:
    undistort = _Undistorter(calib)
    vo = MonoVO(calib.left.K, config)
    for i, (ts, img) in enumerate(frames):
        check_image_size(img, calib, f"frame {i}")
        vo.process(undistort(img), ts)
        if progress:
            progress(i, vo.frames[-1])
    vo.finish()
    return vo.result()


def run_stereo_frames(frames, calib: StereoCalibration, config: VOConfig | None = None, progress=None) -> VOResult:
    vo = StereoVO(calib, config)
    for i, (ts, left, right) in enumerate(frames):
        if left.shape[:2] != right.shape[:2]:
            raise InputError(f"frame {i}: left image is {left.shape[1]}x{left.shape[0]}, right "
                             f"{right.shape[1]}x{right.shape[0]}")
        vo.process_pair(left, right, ts)
        if progress:
            progress(i, vo.frames[-1])
    vo.finish()
    return vo.result()


def stereo_frames(left_spec, right_spec, times=None, fps=None, limit=None):
    lefts = iter_images(left_spec, times, fps, limit=limit)
    rights = iter_images(right_spec, times, fps, limit=limit)
    n = 0
    for (t, a), b in zip(lefts, rights):
        yield t, a, b[1]
        n += 1
    # one side shorter than the other is a mistake in the inputs, not a shorter run
    if next(lefts, None) is not None or next(rights, None) is not None:
        raise InputError(f"left and right sequences have different lengths (they differ after {n} frames)")


def run_vo(images: str | Path, calib: StereoCalibration, right: str | Path | None = None,
           config: VOConfig | None = None, times=None, fps: float | None = None, limit: int | None = None,
           progress=None) -> VOResult:
    if right is not None:
        return run_stereo_frames(stereo_frames(images, right, times, fps, limit), calib, config, progress)
    return run_mono_frames(iter_images(images, times, fps, limit=limit), calib, config, progress)
