"""A small ray caster for synthetic camera images: axis-aligned boxes (solid, or a room seen from inside)
with a procedural world-space texture, pinhole cameras, optional horizontal motion blur. Used where no real
image sequence covers a case (the demo's drone camera, a sharp stereo turn); callers say it is synthetic."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numba
import numpy as np

from mapfuse.core.errors import InputError


@dataclass
class Box:
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    inside: bool = False  # a room: rays start inside and hit its walls from within
    brightness: float = 1.0


@dataclass
class Scene:
    boxes: list[Box] = field(default_factory=list)
    texture_scale: float = 0.06  # metres per texture cell at the finest octave
    seed: int = 0


@numba.njit(cache=True)
def _hash3(ix, iy, iz, seed):
    h = (ix * 73856093) ^ (iy * 19349663) ^ (iz * 83492791) ^ (seed * 2654435761)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h ^ (h >> 16)) & 0xFFFF) / 65535.0


@numba.njit(cache=True)
def value_noise(p: np.ndarray, cell: float, seed: int) -> np.ndarray:
    """Trilinearly interpolated lattice noise in [0, 1] at points p (N, 3), lattice spacing ``cell``."""
    out = np.empty(len(p))
    for n in range(len(p)):
        qx, qy, qz = p[n, 0] / cell, p[n, 1] / cell, p[n, 2] / cell
        ix, iy, iz = int(np.floor(qx)), int(np.floor(qy)), int(np.floor(qz))
        fx, fy, fz = qx - ix, qy - iy, qz - iz
        fx, fy, fz = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy), fz * fz * (3 - 2 * fz)  # smoothstep
        acc = 0.0
        for dx in range(2):
            wx = fx if dx else 1 - fx
            for dy in range(2):
                wy = fy if dy else 1 - fy
                for dz in range(2):
                    wz = fz if dz else 1 - fz
                    acc += wx * wy * wz * _hash3(ix + dx, iy + dy, iz + dz, seed)
        out[n] = acc
    return out


def texture(p: np.ndarray, scene: Scene) -> np.ndarray:
    s = scene.texture_scale
    v = 0.5 * value_noise(p, 4 * s, scene.seed) + 0.3 * value_noise(p, 2 * s, scene.seed + 1) + \
        0.2 * value_noise(p, s, scene.seed + 2)
    return np.clip((v - 0.5) * 2.2 + 0.5, 0, 1)


@numba.njit(cache=True)
def _cast(o, d, lo, hi, inside, bright):
    """Nearest hit per ray over all boxes (slab test); inf where a ray hits nothing."""
    n, nb = len(d), len(lo)
    best = np.full(n, np.inf)
    shade = np.ones(n)
    for r in range(n):
        for b in range(nb):
            tmin, tmax = -np.inf, np.inf
            for k in range(3):
                dk = d[r, k] if abs(d[r, k]) > 1e-12 else 1e-12
                t1, t2 = (lo[b, k] - o[k]) / dk, (hi[b, k] - o[k]) / dk
                if t1 > t2:
                    t1, t2 = t2, t1
                tmin, tmax = max(tmin, t1), min(tmax, t2)
            if tmax < max(tmin, 1e-6):
                continue
            t = tmax if inside[b] else (tmin if tmin > 1e-6 else np.inf)
            if t < best[r]:
                best[r], shade[r] = t, bright[b]
    return best, shade


def render(scene: Scene, K: np.ndarray, T_world_cam: np.ndarray, size: tuple[int, int],
           blur_px: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(grey uint8 image, depth along the optical axis, NaN where no surface) for a camera at T_world_cam
    (x right, y down, z forward). ``blur_px`` smears the image horizontally (a fast yaw's motion blur)."""
    if not scene.boxes:
        raise InputError("the scene has no box to render")
    w, h = size
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
    R, o = T_world_cam[:3, :3], T_world_cam[:3, 3]
    d = d_cam @ R.T
    lo = np.array([b.lo for b in scene.boxes], float)
    hi = np.array([b.hi for b in scene.boxes], float)
    inside = np.array([b.inside for b in scene.boxes], bool)
    bright = np.array([b.brightness for b in scene.boxes], float)
    best, shade = _cast(np.asarray(o, float), np.ascontiguousarray(d), lo, hi, inside, bright)
    ok = np.isfinite(best)
    p = o + d[ok] * best[ok, None]
    grey = np.zeros(len(d))
    grey[ok] = texture(p, scene) * shade[ok]
    img = np.clip(grey.reshape(h, w) * 255, 0, 255).astype(np.uint8)
    depth = np.full(len(d), np.nan)
    depth[ok] = best[ok]  # d_cam has z = 1, so the ray parameter is the depth
    if blur_px >= 1:
        n = int(round(blur_px)) | 1
        img = cv2.filter2D(img, -1, np.full((1, n), 1.0 / n))
    return img, depth.reshape(h, w)


def look_at_yaw(position, yaw_rad: float) -> np.ndarray:
    """T_world_cam for a level camera (y down = world -z, world z up) at ``position`` heading ``yaw`` about
    world z (yaw 0: looking along world +x)."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    forward = np.array([c, s, 0.0])
    right = np.array([s, -c, 0.0])
    down = np.array([0, 0, -1.0])
    T = np.eye(4)
    T[:3, :3] = np.column_stack([right, down, forward])
    T[:3, 3] = position
    return T
