"""Scan Context (Kim and Kim, IROS 2018): a polar height descriptor for 3D place recognition.

The scan's surroundings are cut into rings (range) x sectors (azimuth); each bin keeps the highest
point above the scan's lowest. A yaw rotation of the sensor is a column shift, so the distance is the
minimum over shifts of the mean column cosine distance, and the best shift is the yaw between the
two scans. The ring key (occupancy per ring) is rotation invariant and pre-selects candidates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class ScanContextConfig:
    rings: int = 20
    sectors: int = 60  # 6 deg each
    max_range: float = 80.0  # m, as Kim and Kim's Scan Context paper for outdoor LiDAR
    min_points: int = 100


@dataclass
class ScanContext:
    descriptor: np.ndarray  # (rings, sectors) max height above the scan's lowest point; 0 = empty bin
    ring_key: np.ndarray  # (rings,) fraction of occupied sectors per ring


def scan_context(points: np.ndarray, cfg: ScanContextConfig | None = None) -> ScanContext:
    """Descriptor of a scan given in its sensor frame (z up)."""
    cfg = cfg or ScanContextConfig()
    from mapfuse.core.errors import InputError

    pts = np.asarray(points, dtype=float)
    if len(pts) < cfg.min_points:
        raise InputError(f"scan context needs at least {cfg.min_points} points, got {len(pts)}")
    r = np.hypot(pts[:, 0], pts[:, 1])
    keep = (r < cfg.max_range) & (r > 0)
    r, pts = r[keep], pts[keep]
    ring = np.minimum((r / cfg.max_range * cfg.rings).astype(int), cfg.rings - 1)
    ang = np.arctan2(pts[:, 1], pts[:, 0]) % (2 * np.pi)
    sector = np.minimum((ang / (2 * np.pi) * cfg.sectors).astype(int), cfg.sectors - 1)
    h = pts[:, 2] - pts[:, 2].min() + 1e-3  # > 0 so an occupied bin is never 0
    desc = np.zeros((cfg.rings, cfg.sectors))
    np.maximum.at(desc, (ring, sector), h)
    return ScanContext(desc, (desc > 0).mean(axis=1))


def scan_context_distance(a: ScanContext, b: ScanContext) -> tuple[float, int]:
    """(distance in [0, 1], shift): b's columns rolled by ``shift`` sectors best match a.

    A shift of k sectors means b's sensor is yawed by k * 360 / sectors deg relative to a's (a cloud
    rotated by +phi is seen from a sensor yawed by -phi).
    """
    A, B = a.descriptor, b.descriptor
    n = A.shape[1]
    idx = (np.arange(n)[None, :] - np.arange(n)[:, None]) % n  # row s: b rolled by s
    Bs = B[:, idx].transpose(1, 0, 2)  # (shifts, rings, sectors)
    na = np.linalg.norm(A, axis=0)  # per column
    nb = np.linalg.norm(Bs, axis=1)  # (shifts, sectors)
    dot = np.einsum("rc,src->sc", A, Bs)
    valid = (na[None, :] > 0) & (nb > 0)
    sim = np.where(valid, dot / np.maximum(na[None, :] * nb, 1e-12), 0.0)
    count = valid.sum(axis=1)
    dist = np.where(count > 0, 1.0 - sim.sum(axis=1) / np.maximum(count, 1), 1.0)
    s = int(np.argmin(dist))
    return float(dist[s]), s


def shift_to_yaw(shift: int, sectors: int) -> float:
    """Yaw (rad) of scan b's sensor in scan a's frame, from the best column shift of b."""
    yaw = shift * 2 * np.pi / sectors
    return float((yaw + np.pi) % (2 * np.pi) - np.pi)
