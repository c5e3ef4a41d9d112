"""Colour a LiDAR cloud from cameras (digital-twin study, Eq. 1: RGB_n(X) = I_n(K_n P_n X)), with
occlusion handling: in each camera only the nearest points per pixel may take that pixel's colour.

Cameras are pinhole (optionally with OpenCV's radial-tangential distortion) or fisheye (the Kannala-Brandt
model of ``cv2.fisheye``, as the study's four fisheye cameras). Where several cameras see a point, the one that
sees it best gives its colour: ``frontal`` (the ray closest to the optical axis: least distortion and blur),
``closest`` (the shortest range: the finest pixels) or ``first`` (the camera order). Blurred images (variance of
the Laplacian below ``min_sharpness``) are left out, and a mask per camera keeps e.g. the vehicle's hood out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import InputError

CHOICES = ("frontal", "closest", "first")
MODELS = ("pinhole", "fisheye")


@dataclass
class ColorCamera:
    image: np.ndarray  # H x W x 3 RGB (or H x W grey), 0-255
    K: np.ndarray  # 3 x 3
    T_cam_world: np.ndarray  # 4 x 4: world (cloud) points into this camera
    model: str = "pinhole"
    distortion: np.ndarray | None = None  # pinhole: OpenCV k1 k2 p1 p2 [k3 ...]; fisheye: k1 k2 k3 k4
    mask: np.ndarray | None = None  # H x W, non-zero where the image may colour points (zero: hood, mount)


def sharpness(image: np.ndarray) -> float:
    """Variance of the Laplacian of the grey image (Pertuz et al.'s LAP4): low for motion-blurred frames."""
    import cv2

    grey = image if image.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(image, dtype=np.uint8), cv2.COLOR_RGB2GRAY)
    return float(cv2.Laplacian(grey.astype(np.float64), cv2.CV_64F).var())


def project(cam: ColorCamera, points_cam: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N, 2) of points already in the camera frame (in front of it)."""
    import cv2

    if cam.model not in MODELS:
        raise InputError(f"unknown camera model {cam.model!r}; use one of {', '.join(MODELS)}")
    K = np.asarray(cam.K, float)
    if len(points_cam) == 0:
        return np.zeros((0, 2))
    if cam.model == "fisheye":
        D = np.zeros(4) if cam.distortion is None else np.asarray(cam.distortion, float).ravel()
        if D.shape != (4,):
            raise InputError(f"a fisheye camera takes 4 distortion coefficients (k1..k4), got {D.size}")
        uv, _ = cv2.fisheye.projectPoints(points_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D)
        return uv.reshape(-1, 2)
    if cam.distortion is None or not np.any(cam.distortion):
        uvw = points_cam @ K.T
        return uvw[:, :2] / uvw[:, 2:3]
    uv, _ = cv2.projectPoints(points_cam, np.zeros(3), np.zeros(3), K, np.asarray(cam.distortion, float).ravel())
    return uv.reshape(-1, 2)


def colorize_cameras(cloud: PointCloud, cameras: list[ColorCamera], choose: str = "frontal",
                     depth_tolerance: float = 0.05, min_sharpness: float | None = None) -> tuple[PointCloud, np.ndarray, dict]:
    """The coloured cloud, per point the camera that coloured it (-1: none, colour 0) and a report (per camera:
    sharpness, used or left out, points coloured)."""
    if choose not in CHOICES:
        raise InputError(f"unknown camera choice {choose!r}; use one of {', '.join(CHOICES)}")
    if not cameras:
        raise InputError("need at least one camera")
    if not depth_tolerance >= 0:
        raise InputError(f"depth_tolerance must be >= 0, got {depth_tolerance}")
    n = len(cloud)
    colors = np.zeros((n, 3))
    source = np.full(n, -1)
    best = np.full(n, np.inf)  # the chosen camera's score per point (lower is better)
    report = []
    for c, cam in enumerate(cameras):
        img = np.asarray(cam.image)
        if img.ndim not in (2, 3) or img.size == 0:
            raise InputError(f"camera {c}: the image must be H x W or H x W x 3")
        h, w = img.shape[:2]
        if cam.mask is not None and np.asarray(cam.mask).shape[:2] != (h, w):
            raise InputError(f"camera {c}: mask {np.asarray(cam.mask).shape[:2]} and image {(h, w)} differ in size")
        entry = {"camera": c, "sharpness": sharpness(img), "used": True, "coloured": 0}
        report.append(entry)
        if min_sharpness is not None and entry["sharpness"] < min_sharpness:
            entry["used"] = False  # blurred: its colours would smear edges
            continue
        pc = tf.apply(cam.T_cam_world, cloud.points)
        front = np.flatnonzero(pc[:, 2] > 1e-6)
        uv = project(cam, pc[front])
        ok = np.all(np.isfinite(uv), axis=1)
        u = np.floor(uv[:, 0]).astype(np.int64, copy=False)
        v = np.floor(uv[:, 1]).astype(np.int64, copy=False)
        inside = ok & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        if cam.mask is not None:
            inside[inside] = np.asarray(cam.mask)[v[inside], u[inside]] != 0
        idx = front[inside]
        pix = v[inside] * w + u[inside]
        rng = np.linalg.norm(pc[idx], axis=1)
        nearest = np.full(h * w, np.inf)
        np.minimum.at(nearest, pix, rng)  # z-buffer on the range (a fisheye sees sideways)
        seen = rng <= nearest[pix] * (1 + depth_tolerance)
        idx, pix, rng = idx[seen], pix[seen], rng[seen]
        if choose == "first":
            score = np.full(len(idx), float(c))
        elif choose == "closest":
            score = rng
        else:  # frontal: 1 - cos(angle to the optical axis)
            score = 1.0 - pc[idx, 2] / np.maximum(rng, 1e-12)
        take = score < best[idx]
        idx, pix = idx[take], pix[take]
        rgb = img.reshape(h * w, -1)[pix].astype(float)
        colors[idx] = (rgb if rgb.shape[1] == 3 else np.repeat(rgb[:, :1], 3, axis=1)) / 255.0
        best[idx] = score[take]
        source[idx] = c
    for entry in report:
        entry["coloured"] = int(np.sum(source == entry["camera"]))
    out = PointCloud(cloud.points, colors=colors, normals=cloud.normals, intensity=cloud.intensity,
                     labels=cloud.labels, timestamps=cloud.timestamps)
    return out, source, {"cameras": report, "choice": choose, "uncoloured": int(np.sum(source < 0))}


def colorize(cloud: PointCloud, images: list[np.ndarray], Ks: list[np.ndarray], T_cam_worlds: list[np.ndarray],
             depth_tolerance: float = 0.05, choose: str = "first") -> tuple[PointCloud, np.ndarray]:
    """Pinhole cameras given as lists (see :func:`colorize_cameras`): the coloured cloud and, per point, the
    camera index (-1: seen by none, colour 0)."""
    if not (len(images) == len(Ks) == len(T_cam_worlds)) or not images:
        raise InputError("need one K and one T_cam_world per image, and at least one image")
    cams = [ColorCamera(np.asarray(i), np.asarray(K, float), np.asarray(T, float)) for i, K, T in zip(images, Ks, T_cam_worlds)]
    out, source, _ = colorize_cameras(cloud, cams, choose, depth_tolerance)
    return out, source
