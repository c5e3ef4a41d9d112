"""Colour a LiDAR cloud from cameras (digital-twin study, Eq. 1: RGB_n(X) = I_n(K_n P_n X)), with
occlusion handling: in each camera only the nearest point per pixel takes that pixel's colour."""

from __future__ import annotations

import numpy as np

from mapfuse import transforms as tf
from mapfuse.cloud import PointCloud
from mapfuse.errors import InputError


def colorize(cloud: PointCloud, images: list[np.ndarray], Ks: list[np.ndarray], T_cam_worlds: list[np.ndarray],
             depth_tolerance: float = 0.05) -> tuple[PointCloud, np.ndarray]:
    """Colours (RGB images in [0, 255]) from the first camera that sees each point unoccluded.

    A point counts as seen when it projects inside the image in front of the camera and its depth is
    within ``depth_tolerance`` (relative) of the nearest depth that lands in the same pixel.
    Returns the coloured cloud and, per point, the camera index (-1: seen by none, colour 0)."""
    if not (len(images) == len(Ks) == len(T_cam_worlds)) or not images:
        raise InputError("need one K and one T_cam_world per image, and at least one image")
    n = len(cloud)
    colors = np.zeros((n, 3))
    source = np.full(n, -1)
    for cam, (img, K, T) in enumerate(zip(images, Ks, T_cam_worlds)):
        h, w = img.shape[:2]
        pc = tf.apply(T, cloud.points)
        z = pc[:, 2]
        front = z > 1e-6
        uv = (pc[front] @ np.asarray(K, float).T)
        u = np.floor(uv[:, 0] / uv[:, 2]).astype(np.int64)
        v = np.floor(uv[:, 1] / uv[:, 2]).astype(np.int64)
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        idx = np.nonzero(front)[0][inside]
        pix = v[inside] * w + u[inside]
        zz = z[idx]
        nearest = np.full(h * w, np.inf)
        np.minimum.at(nearest, pix, zz)  # z-buffer
        visible = zz <= nearest[pix] * (1 + depth_tolerance)
        take = idx[visible] [source[idx[visible]] < 0]
        pix_take = pix[visible][source[idx[visible]] < 0]
        rgb = img.reshape(-1, img.shape[2] if img.ndim == 3 else 1)[pix_take].astype(float)
        colors[take] = (rgb if rgb.shape[1] == 3 else np.repeat(rgb, 3, axis=1)) / 255.0
        source[take] = cam
    out = PointCloud(cloud.points, colors=colors, normals=cloud.normals, intensity=cloud.intensity,
                     labels=cloud.labels, timestamps=cloud.timestamps)
    return out, source
