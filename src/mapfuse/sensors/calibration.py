"""Camera and stereo calibration: data model, readers (EuRoC sensor.yaml, KITTI/ORB-SLAM yaml,
mapfuse/OpenCV YAML), writer, and Zhang's chessboard calibration via OpenCV."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.errors import FileFormatError, InputError
from mapfuse.io.limits import DEFAULT_LIMITS, ReaderLimits
from mapfuse.io.paths import require_file


@dataclass
class PinholeCamera:
    K: np.ndarray  # 3x3
    dist: np.ndarray  # OpenCV distortion coefficients (k1 k2 p1 p2 [k3 ...])
    size: tuple[int, int]  # (width, height)

    def __post_init__(self):
        self.K = np.asarray(self.K, float).reshape(3, 3)
        self.dist = np.asarray(self.dist, float).ravel()
        self.size = (int(self.size[0]), int(self.size[1]))


@dataclass
class StereoCalibration:
    """Left/right cameras and T_right_left (maps left-camera points into the right camera frame)."""

    left: PinholeCamera
    right: PinholeCamera
    T_right_left: np.ndarray
    rectified: bool = False  # images already rectified (KITTI): no remap needed
    rms_px: float | None = None
    per_pair_rms_px: list[float] = field(default_factory=list)

    @property
    def baseline(self) -> float:
        return math.hypot(*map(float, self.T_right_left[:3, 3]))  # no overflow to inf for a 1e305 T


# the lengths OpenCV's distortion models define. Not 0: an empty list in a calibration file is what a broken
# export or an unfilled template leaves, and reading it as "no distortion" rectifies a real lens wrongly
# without a word (EuRoC's k1 = -0.28 moves its image corners by tens of pixels); an undistorted camera
# writes its zeros ([0, 0, 0, 0]), one line
DISTORTION_LENGTHS = (4, 5, 8, 12, 14)


def validate_camera(cam: PinholeCamera, source: str, name: str = "camera") -> PinholeCamera:
    """Finite positive focal lengths, a pinhole K, a distortion vector of a length OpenCV knows."""
    K = cam.K
    if not np.all(np.isfinite(K)):
        raise InputError(f"{source}: {name} K holds NaN or inf")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise InputError(f"{source}: {name} focal lengths fx={K[0, 0]!r}, fy={K[1, 1]!r} must be positive")
    if not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise InputError(f"{source}: {name} K is not an upper-triangular pinhole matrix with last row [0 0 1]")
    if cam.dist.size not in DISTORTION_LENGTHS or not np.all(np.isfinite(cam.dist)):
        zeros = " (an undistorted camera: write [0, 0, 0, 0])" if cam.dist.size == 0 else ""
        raise InputError(f"{source}: {name} has {cam.dist.size} distortion coefficients; OpenCV models take "
                         f"{', '.join(map(str, DISTORTION_LENGTHS))} finite values{zeros}")
    if min(cam.size) < 0 or (0 in cam.size and max(cam.size) > 0):
        raise InputError(f"{source}: {name} image size {cam.size} is not a width x height (or 0 x 0 if unknown)")
    return cam


def validate_stereo(calib: StereoCalibration, source: str, require_baseline: bool = True,
                    limits: ReaderLimits = DEFAULT_LIMITS) -> StereoCalibration:
    """Both cameras valid, the same image size, T_right_left a rigid motion with a non-zero baseline of at most
    ``limits.max_stereo_baseline`` (non-zero only when ``require_baseline``: a monocular camera's file may
    hold an identity T_right_left)."""
    tol = limits.rotation_tolerance
    validate_camera(calib.left, source, "left camera")
    validate_camera(calib.right, source, "right camera")
    if calib.left.size != calib.right.size:
        raise InputError(f"{source}: image size mismatch: left {calib.left.size}, right {calib.right.size}")
    T = np.asarray(calib.T_right_left, float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(f"{source}: T_right_left must be a finite 4x4 transform")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > tol or np.linalg.det(R) <= 0:
        raise InputError(f"{source}: the stereo rotation R is not orthonormal with det +1 "
                         f"(|R^T R - I| = {np.abs(R.T @ R - np.eye(3)).max():.3g})")
    if require_baseline and not calib.baseline > 0:
        raise InputError(f"{source}: the stereo baseline is zero: the cameras coincide")
    if not calib.baseline <= limits.max_stereo_baseline:
        raise InputError(f"{source}: the stereo baseline {calib.baseline:.3g} is no rig's (at most "
                         f"{limits.max_stereo_baseline:g} in the file's unit: 10 km in metres, 10 m in mm)")
    return calib


def _yaml_matrix(node) -> np.ndarray:
    if isinstance(node, dict) and "data" in node:
        if "sizes" in node:  # OpenCV n-d matrix (1-D vectors)
            return np.asarray(node["data"], float).reshape([int(v) for v in node["sizes"]])
        return np.asarray(node["data"], float).reshape(int(node["rows"]), int(node["cols"]))
    return np.asarray(node, float)


def _load_yaml(path: Path) -> dict:
    from mapfuse.io.safe_yaml import read_text_file, safe_load_yaml_text

    text = read_text_file(path, "calibration file", 1 << 20)
    if text.startswith("%YAML"):
        text = text.split("\n", 1)[1]  # OpenCV's directive line is YAML 1.0, which PyYAML rejects
    text = text.replace("!!opencv-matrix", "").replace("!!opencv-nd-matrix", "")
    data = safe_load_yaml_text(text, str(path))
    if not isinstance(data, dict):
        raise FileFormatError(f"{path}: expected a mapping")
    return data


def read_euroc_camera(path: str | Path) -> tuple[PinholeCamera, np.ndarray]:
    """EuRoC cam sensor.yaml -> (camera, T_body_sensor)."""
    path = Path(path)
    d = _load_yaml(path)
    try:
        fu, fv, cu, cv = d["intrinsics"]
        K = np.array([[fu, 0, cu], [0, fv, cv], [0, 0, 1.0]])
        cam = PinholeCamera(K, d["distortion_coefficients"], tuple(d["resolution"]))  # no silent zeros
        T_BS = _yaml_matrix(d["T_BS"])
    except KeyError as exc:
        raise FileFormatError(f"{path}: EuRoC camera yaml lacks {exc}") from None
    return cam, T_BS


def read_calibration(path: str | Path, right: str | Path | None = None,
                     require_baseline: bool = True) -> StereoCalibration:
    """Read and validate a stereo calibration (see :func:`_read_calibration` for the formats); monocular
    users pass ``require_baseline=False``."""
    try:
        calib = _read_calibration(Path(path), right)
    except (ValueError, TypeError, IndexError, ArithmeticError) as exc:  # numbers of a wrong shape or type
        raise FileFormatError(f"{path}: calibration values unusable ({exc})") from None
    return validate_stereo(calib, str(path), require_baseline=require_baseline)


def _read_calibration(path: str | Path, right: str | Path | None = None) -> StereoCalibration:
    """Read a stereo calibration: a EuRoC cam0 sensor.yaml (+ ``right`` = cam1), a KITTI/ORB-SLAM settings
    yaml (Camera.fx ... Camera.bf, rectified), or a file written by :func:`write_calibration`."""
    path = require_file(path, "calibration file")
    d = _load_yaml(path)
    if "T_BS" in d:
        if right is None:
            sib = path.parent.parent / "cam1" / "sensor.yaml"
            if not sib.is_file():
                raise InputError(f"{path}: a EuRoC calibration needs the right camera's sensor.yaml too")
            right = sib
        left_cam, T_B0 = read_euroc_camera(path)
        right_cam, T_B1 = read_euroc_camera(right)
        if left_cam.size != right_cam.size:
            raise InputError(f"image size mismatch: left {left_cam.size}, right {right_cam.size}")
        return StereoCalibration(left_cam, right_cam, tf.invert(T_B1) @ T_B0)
    if "Camera.fx" in d:
        try:
            K = np.array([[d["Camera.fx"], 0, d["Camera.cx"]], [0, d["Camera.fy"], d["Camera.cy"]], [0, 0, 1.0]])
            dist = [d.get("Camera.k1", 0), d.get("Camera.k2", 0), d.get("Camera.p1", 0), d.get("Camera.p2", 0)]
            size = (int(d.get("Camera.width", 0)), int(d.get("Camera.height", 0)))
            baseline = float(d["Camera.bf"]) / float(d["Camera.fx"])
        except KeyError as exc:
            raise FileFormatError(f"{path}: settings lack {exc}") from None
        cam = PinholeCamera(K, dist, size)
        return StereoCalibration(cam, cam, tf.make_transform(None, [-baseline, 0, 0]), rectified=True)
    if "K1" in d or "M1" in d:  # mapfuse's own, or OpenCV stereo_calib's (M1 D1 M2 D2 R T, no size)
        try:
            size = tuple(int(v) for v in d.get("image_size", (0, 0)))
            left = PinholeCamera(_yaml_matrix(d.get("K1", d.get("M1"))), _yaml_matrix(d["D1"]), size)
            right_c = PinholeCamera(_yaml_matrix(d.get("K2", d.get("M2"))), _yaml_matrix(d["D2"]), size)
            T = tf.make_transform(_yaml_matrix(d["R"]), _yaml_matrix(d["T"]).ravel())
        except KeyError as exc:
            raise FileFormatError(f"{path}: calibration lacks {exc}") from None
        return StereoCalibration(left, right_c, T, rectified=bool(d.get("rectified", False)),
                                 rms_px=d.get("rms_px"))
    raise FileFormatError(f"{path}: not a EuRoC, KITTI/ORB-SLAM or mapfuse calibration file")


def write_calibration(path: str | Path, calib: StereoCalibration) -> None:
    import yaml

    from mapfuse.io.atomic import write_text

    data = {
        "image_size": list(calib.left.size),
        "K1": calib.left.K.tolist(), "D1": calib.left.dist.tolist(),
        "K2": calib.right.K.tolist(), "D2": calib.right.dist.tolist(),
        "R": calib.T_right_left[:3, :3].tolist(), "T": calib.T_right_left[:3, 3].tolist(),
        "rectified": calib.rectified, "rms_px": calib.rms_px, "per_pair_rms_px": calib.per_pair_rms_px,
        "baseline": calib.baseline,
    }
    write_text(path, yaml.safe_dump(data, sort_keys=False))


def calibrate_stereo_chessboard(lefts: list, rights: list, pattern: tuple[int, int] = (9, 6),
                                square: float = 1.0) -> StereoCalibration:
    """Zhang's method: chessboard corners in every pair, mono calibrations, then stereo calibration.
    ``square`` is the board's square size (sets the baseline's unit). Reports RMS per pair and overall."""
    if len(lefts) != len(rights) or not lefts:
        raise InputError(f"need equal, non-zero numbers of left and right images ({len(lefts)} vs {len(rights)})")
    obj = np.zeros((pattern[0] * pattern[1], 3), np.float32)
    obj[:, :2] = np.mgrid[0:pattern[0], 0:pattern[1]].T.reshape(-1, 2) * square
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3)
    objs, pl, pr = [], [], []
    size = None
    for a, b in zip(lefts, rights):
        ia = cv2.imread(str(a), cv2.IMREAD_GRAYSCALE) if not isinstance(a, np.ndarray) else a
        ib = cv2.imread(str(b), cv2.IMREAD_GRAYSCALE) if not isinstance(b, np.ndarray) else b
        if ia is None or ib is None:
            raise FileFormatError(f"cannot read image pair {a}, {b}")
        if ia.shape != ib.shape:
            raise InputError(f"image size mismatch in pair {a}: {ia.shape} vs {ib.shape}")
        if size is None:
            size = ia.shape[::-1]
        elif ia.shape[::-1] != size:
            raise InputError(f"image {a} has size {ia.shape[::-1]}, the others {size}")
        ok_a, ca = cv2.findChessboardCorners(ia, pattern)
        ok_b, cb = cv2.findChessboardCorners(ib, pattern)
        if not (ok_a and ok_b):
            continue
        objs.append(obj)
        pl.append(cv2.cornerSubPix(ia, ca, (11, 11), (-1, -1), crit))
        pr.append(cv2.cornerSubPix(ib, cb, (11, 11), (-1, -1), crit))
    if len(objs) < 3:
        raise InputError(f"the chessboard {pattern} was found in only {len(objs)} pairs; need at least 3")
    _, K1, D1, _, _ = cv2.calibrateCamera(objs, pl, size, None, None)
    _, K2, D2, _, _ = cv2.calibrateCamera(objs, pr, size, None, None)
    out = cv2.stereoCalibrateExtended(objs, pl, pr, K1, D1, K2, D2, size, None, None,
                                      flags=cv2.CALIB_FIX_INTRINSIC + cv2.CALIB_USE_INTRINSIC_GUESS, criteria=crit)
    rms, K1, D1, K2, D2, R, T = out[:7]
    per_view = np.asarray(out[-1], float).reshape(len(objs), -1)  # per pair: left and right RMS
    per_pair = np.sqrt(np.mean(per_view ** 2, axis=1)).tolist()
    return StereoCalibration(PinholeCamera(K1, D1, size), PinholeCamera(K2, D2, size),
                             tf.make_transform(R, T.ravel()), rms_px=float(rms), per_pair_rms_px=per_pair)
