"""A 2D map's self-consistency without ground truth: how many scan points land where other scans saw through.

Every ray of a scan clears the cells between the laser and (a margin short of) its endpoint. On a consistent
map a wall is hit by every scan that sees it and crossed by none; when part of the map is misplaced (a wrong
loop, odometry lost in a stretch) its walls lie across space that the rest of the map saw as free. The
conflict fraction is the share of scan endpoints whose cell was crossed by more rays than hit it (and by at
least ``min_free_rays``); the worst window of consecutive scans catches a broken stretch that the whole-log
mean dilutes. Rays are used only as long as the log's beams stay narrow (``max_ray_footprint_cells`` cells
wide at the log's own beam step): a beam returns the nearest thing in its footprint, so a long ray's centre
line claims free space that its edge may have hit.
"""

from __future__ import annotations

import numpy as np

from mapfuse.mapping.planar.config import MapQualityConfig


def _grid_keys(xy: np.ndarray, lo: np.ndarray, cell: float, ny: int) -> np.ndarray:
    ij = np.floor((xy - lo) / cell).astype(np.int64)
    return ij[:, 0] * ny + ij[:, 1]


def _free_samples(origins: np.ndarray, ends: np.ndarray, step: float, margin: float) -> np.ndarray:
    """Points every ``step`` along each ray (origin -> end), stopping ``margin`` short of the end."""
    d = ends - origins
    length = np.hypot(d[:, 0], d[:, 1])
    count = np.maximum(np.floor((length - margin) / step).astype(np.int64), 0)
    total = int(count.sum())
    if total == 0:
        return np.empty((0, 2)), np.empty(0, dtype=np.int64)
    ray = np.repeat(np.arange(len(ends)), count)
    first = np.repeat(np.cumsum(count) - count, count)
    t = (np.arange(total) - first + 0.5) * step / np.maximum(length[ray], 1e-9)
    return origins[ray] + t[:, None] * d[ray], ray


def _dilated_keys(xy: np.ndarray, lo: np.ndarray, cell: float, ny: int, r: int) -> np.ndarray:
    """The keys of the (2r + 1)^2 cells around each point, point-major."""
    ij = np.floor((xy - lo) / cell).astype(np.int64)
    off = np.arange(-r, r + 1)
    di, dj = (a.ravel() for a in np.meshgrid(off, off, indexing="ij"))
    return ((ij[:, 0:1] + di) * ny + (ij[:, 1:2] + dj)).ravel()


def max_ray_length(cfg: MapQualityConfig, beam_step_rad: float | None) -> float:
    """The longest ray the check uses: ``max_ray_m``, or shorter where a beam ``beam_step_rad`` wide spans
    more than ``max_ray_footprint_cells`` cells."""
    if not beam_step_rad or beam_step_rad <= 0:
        return cfg.max_ray_m
    return float(min(cfg.max_ray_m, cfg.max_ray_footprint_cells * cfg.cell_m / beam_step_rad))


def map_conflicts(scans: list[tuple[np.ndarray, np.ndarray]], cfg: MapQualityConfig,
                  max_ray_m: float | None = None) -> dict:
    """The conflict statistics of world-frame scans, each (origin (2,), endpoints (M, 2)); rays and
    endpoints beyond ``max_ray_m`` (default: the config's) are left out."""
    max_ray = cfg.max_ray_m if max_ray_m is None else max_ray_m
    kept = []
    for origin, pts in scans:
        r = np.hypot(*(pts - origin).T)
        kept.append((origin, pts[r < max_ray]))
    ends = [p for _, p in kept]
    allp = np.vstack(ends + [o[None] for o, _ in kept])
    lo = allp.min(axis=0) - 1.0 - cfg.own_wall_cells * cfg.cell_m
    shape = np.floor((allp.max(axis=0) + 1.0 - lo) / cfg.cell_m).astype(np.int64) + 1
    ncell = int(shape[0] * shape[1])
    hits = np.zeros(ncell, dtype=np.int32)
    free = np.zeros(ncell, dtype=np.int32)
    chunk = 100  # scans per pass: bounds the ray samples held at once
    for a in range(0, len(kept), chunk):
        part = kept[a:a + chunk]
        e = np.vstack([p for _, p in part])
        counts = [len(p) for _, p in part]
        o = np.repeat(np.vstack([q for q, _ in part]), counts, axis=0)
        owner = np.repeat(np.arange(len(part)), counts)
        samples, ray = _free_samples(o, e, cfg.cell_m, cfg.ray_margin_m)
        keys = _grid_keys(samples, lo, cfg.cell_m, shape[1])
        # a ray grazing the scan's own wall crosses that wall's cells before it ends: samples next to the
        # scan's own endpoints are not evidence of free space
        own = _dilated_keys(e, lo, cfg.cell_m, shape[1], cfg.own_wall_cells) + owner.repeat(
            (2 * cfg.own_wall_cells + 1) ** 2) * ncell
        clear = ~np.isin(keys + owner[ray] * ncell, own)
        free += np.bincount(keys[clear], minlength=ncell).astype(np.int32)
        hits += np.bincount(_grid_keys(e, lo, cfg.cell_m, shape[1]), minlength=ncell).astype(np.int32)
    per_scan = np.zeros(len(kept))
    total_pts = total_bad = 0
    for k, p in enumerate(ends):
        key = _grid_keys(p, lo, cfg.cell_m, shape[1])
        bad = (free[key] >= cfg.min_free_rays) & (free[key] > cfg.free_to_hit_ratio * hits[key])
        per_scan[k] = bad.mean() if len(p) else 0.0
        total_pts += len(p)
        total_bad += int(bad.sum())
    w = min(cfg.window_scans, len(per_scan))
    windows = np.convolve(per_scan, np.ones(w) / w, mode="valid") if w else np.zeros(1)
    worst = int(np.argmax(windows))
    fraction = total_bad / max(total_pts, 1)
    return {"cell_m": cfg.cell_m, "max_ray_m": round(max_ray, 3), "scans_checked": len(kept), "points": int(total_pts),
            "conflict_fraction": round(float(fraction), 5),
            "worst_window_conflict_fraction": round(float(windows[worst]), 5), "worst_window_first_scan": worst,
            "per_scan": per_scan}


def beam_step(log_) -> float | None:
    """The log's angle between beams [rad] (the median over its scans), None when it has fewer than two."""
    if log_.angle_step is not None:
        return float(np.median(np.abs(log_.angle_step)))
    a = log_.beam_angles
    return float(a[1] - a[0]) if len(a) > 1 else None


def map_quality_2d(log_, poses: np.ndarray, scan_ids: np.ndarray, cfg: MapQualityConfig, min_range: float,
                   max_range: float) -> dict:
    """The conflict statistics of the log's scans ``scan_ids`` placed at ``poses`` (robot poses, (N, 3)), with
    the verdict (``poor``) and the warning line when the map is poor."""
    ids = np.asarray(scan_ids)
    if len(ids) > cfg.max_scans:
        ids = ids[np.linspace(0, len(ids) - 1, cfg.max_scans).round().astype(int)]
    scans = []
    for i in ids:
        c, s = np.cos(poses[i, 2]), np.sin(poses[i, 2])
        R = np.array([[c, s], [-s, c]])
        pts = log_.points(int(i), min_range, max_range)
        scans.append((log_.sensor_origin(int(i)) @ R + poses[i, :2], pts @ R + poses[i, :2]))
    out = map_conflicts(scans, cfg, max_ray_length(cfg, beam_step(log_)))
    per_scan = out.pop("per_scan")
    first = out.pop("worst_window_first_scan")
    out["worst_window_scans"] = [int(ids[first]), int(ids[min(first + cfg.window_scans, len(ids)) - 1])]
    out["worst_scan_conflict_fraction"] = round(float(per_scan.max()), 5)
    poor = (out["conflict_fraction"] > cfg.max_conflict_fraction
            or out["worst_window_conflict_fraction"] > cfg.max_window_conflict_fraction)
    out["limits"] = {"conflict_fraction": cfg.max_conflict_fraction,
                     "worst_window_conflict_fraction": cfg.max_window_conflict_fraction}
    out["poor"] = bool(poor)
    if poor:
        out["warning"] = (f"map looks broken: {100 * out['conflict_fraction']:.1f}% of the scan points (worst stretch, "
                          f"scans {out['worst_window_scans'][0]}-{out['worst_window_scans'][1]}: "
                          f"{100 * out['worst_window_conflict_fraction']:.1f}%) lie where other scans saw free space")
    return out
