"""Image features spread uniformly over the image: bucketed Shi-Tomasi corners tracked by pyramidal KLT
(the sequence front end), and bucketed ORB with Hamming matching, ratio and mutual checks (image pairs)."""

from __future__ import annotations

import cv2
import numpy as np

from mapfuse.core.errors import InputError
from mapfuse.vo.config import FeatureConfig


def to_gray(img: np.ndarray) -> np.ndarray:
    if img is None or img.size == 0:
        raise InputError("empty image")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return img


def cell_index(pts: np.ndarray, shape: tuple[int, int], cfg: FeatureConfig) -> np.ndarray:
    h, w = shape[:2]
    cx = np.clip((pts[:, 0] * cfg.grid_cols / w).astype(int), 0, cfg.grid_cols - 1)
    cy = np.clip((pts[:, 1] * cfg.grid_rows / h).astype(int), 0, cfg.grid_rows - 1)
    return cy * cfg.grid_cols + cx


def cap_per_cell(cells: np.ndarray, ranked: np.ndarray, quota: np.ndarray) -> np.ndarray:
    """Keep, in ``ranked`` order (best first), at most ``quota[cell]`` candidates per cell; returns indices."""
    order = np.argsort(cells[ranked], kind="stable")
    sorted_cells = cells[ranked][order]
    starts = np.searchsorted(sorted_cells, sorted_cells, side="left")
    rank_in_cell = np.arange(len(sorted_cells)) - starts
    keep = rank_in_cell < quota[sorted_cells]
    return np.sort(ranked[order[keep]])


def detect_bucketed(gray: np.ndarray, cfg: FeatureConfig, existing: np.ndarray | None = None,
                    target: int | None = None):
    """New corners (N, 2) float32, at most ``target`` minus the existing ones, spread evenly over the grid
    cells, none closer than the minimum distance to an existing track. With ``cfg.detector == "orb"``:
    ORB keypoints ranked by response instead, returned as (pixels, descriptors)."""
    if cfg.detector == "orb":
        return _detect_orb_bucketed(gray, cfg, existing, target)
    target = cfg.max_features if target is None else target
    n_cells = cfg.grid_cols * cfg.grid_rows
    per_cell = int(np.ceil(target / n_cells))
    mask = np.full(gray.shape[:2], 255, np.uint8)
    existing = np.empty((0, 2), np.float32) if existing is None else np.asarray(existing, np.float32)
    for x, y in np.round(existing).astype(int):  # one circle per live track (hundreds), not per pixel
        cv2.circle(mask, (int(x), int(y)), cfg.min_distance_px, 0, -1)
    need = target - len(existing)
    if need <= 0:
        return np.empty((0, 2), np.float32)
    cand = cv2.goodFeaturesToTrack(gray, maxCorners=4 * target, qualityLevel=cfg.quality_level,
                                   minDistance=cfg.min_distance_px, mask=mask, blockSize=3)
    if cand is None:
        return np.empty((0, 2), np.float32)
    cand = cand.reshape(-1, 2)
    cells = cell_index(cand, gray.shape, cfg)
    have = np.bincount(cell_index(existing, gray.shape, cfg), minlength=n_cells) if len(existing) else \
        np.zeros(n_cells, int)
    quota = np.maximum(per_cell - have, 0)
    keep = cap_per_cell(cells, np.arange(len(cand)), quota)  # goodFeaturesToTrack returns best first
    return cand[keep[:need]].astype(np.float32)


def track_klt(prev: np.ndarray, cur: np.ndarray, pts: np.ndarray, cfg: FeatureConfig,
              guess: np.ndarray | None = None, check: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Track ``pts`` from ``prev`` into ``cur``: (new points, ok mask) with a forward-backward check on the
    points ``check`` selects (all by default; tracks that PnP will vet anyway can skip it)."""
    if len(pts) == 0:
        return np.empty((0, 2), np.float32), np.zeros(0, bool)
    p0 = np.ascontiguousarray(pts, np.float32).reshape(-1, 1, 2)
    if guess is not None:
        h, w = cur.shape[:2]
        guess = np.clip(np.asarray(guess, np.float32), 0, [w - 1, h - 1])
    params = dict(winSize=(cfg.klt_window, cfg.klt_window), maxLevel=cfg.klt_levels,
                  criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))
    if guess is not None:
        p1 = np.ascontiguousarray(guess, np.float32).reshape(-1, 1, 2).copy()
        p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p0, p1, flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **params)
    else:
        p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p0, None, **params)
    sel = np.arange(len(p0)) if check is None else np.flatnonzero(check)
    fb_ok = np.ones(len(p0), bool)
    if len(sel):
        back, st2, _ = cv2.calcOpticalFlowPyrLK(cur, prev, np.ascontiguousarray(p1[sel]), p0[sel].copy(),
                                                flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **params)
        fb = np.linalg.norm((back - p0[sel]).reshape(-1, 2), axis=1)
        fb_ok[sel] = (st2.ravel() == 1) & (fb < cfg.fb_max_px)
    p1 = p1.reshape(-1, 2)
    h, w = cur.shape[:2]
    inside = (p1[:, 0] >= 0) & (p1[:, 0] < w - 1) & (p1[:, 1] >= 0) & (p1[:, 1] < h - 1)
    ok = (st.ravel() == 1) & fb_ok & inside
    if cfg.klt_subpix and ok.any():
        p1[ok] = _subpix(cur, p1[ok], cfg, force=True)
    return p1, ok


def homography_guess(prev: np.ndarray, cur: np.ndarray, pts: np.ndarray, cfg: FeatureConfig) -> np.ndarray | None:
    """Where ``pts`` should land in ``cur`` when no motion is known: a few strong points tracked with a
    wide window and a deep pyramid, a RANSAC homography through them (it carries the rotation flow, the
    bulk of a turn's motion) applied to all. None when too few points track."""
    if len(pts) < 8:
        return None
    idx = np.linspace(0, len(pts) - 1, min(len(pts), cfg.guess_points)).astype(int)
    p0 = np.ascontiguousarray(pts[idx], np.float32).reshape(-1, 1, 2)
    params = dict(winSize=(cfg.guess_window, cfg.guess_window), maxLevel=cfg.guess_levels,
                  criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))
    p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p0, None, **params)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(cur, prev, p1, p0.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **params)
    ok = (st.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm((back - p0).reshape(-1, 2), axis=1) < 2 * cfg.fb_max_px)
    if ok.sum() < 8:
        return None
    H, _ = cv2.findHomography(p0.reshape(-1, 2)[ok], p1.reshape(-1, 2)[ok], cv2.RANSAC, 8.0)
    if H is None:
        return None
    return cv2.perspectiveTransform(np.ascontiguousarray(pts, np.float32).reshape(-1, 1, 2), H).reshape(-1, 2)


def orb_bucketed(gray: np.ndarray, cfg: FeatureConfig) -> tuple[np.ndarray, np.ndarray]:
    """ORB keypoints capped per grid cell by response (uniform spread), with their descriptors."""
    orb = cv2.ORB_create(nfeatures=3 * cfg.orb_features, fastThreshold=7)
    kps = orb.detect(gray, None)
    if not kps:
        raise InputError("no ORB feature found: the image is textureless or black")
    pts = np.array([k.pt for k in kps], np.float32)
    resp = np.array([k.response for k in kps])
    cells = cell_index(pts, gray.shape, cfg)
    per_cell = int(np.ceil(cfg.orb_features / (cfg.grid_cols * cfg.grid_rows)))
    keep = cap_per_cell(cells, np.argsort(-resp, kind="stable"), np.full(cfg.grid_cols * cfg.grid_rows, per_cell))
    kps, desc = orb.compute(gray, [kps[i] for i in keep])
    if desc is None or len(kps) < 8:
        raise InputError("too few ORB features: the image is textureless or black")
    return np.array([k.pt for k in kps], np.float32), desc


def refine_matches_klt(gray_a: np.ndarray, gray_b: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray,
                       cfg: FeatureConfig) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel positions in b for matched ORB keypoints: KLT from a's keypoint, started at the matched
    keypoint in b. ORB positions are quantised by the pyramid level they were found on (up to a few px at
    the coarse levels), which is the dominant error of a two-view fit. Returns (refined uv_b, ok mask):
    a match is kept when KLT converges, returns to a's keypoint (forward-backward) and stays near the
    descriptor match (no jump to a neighbouring structure)."""
    if len(uv_a) == 0:
        return np.empty((0, 2)), np.zeros(0, bool)
    win = cfg.refine_window
    params = dict(winSize=(win, win), maxLevel=cfg.refine_levels,
                  criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 0.001))
    p0 = np.ascontiguousarray(uv_a, np.float32).reshape(-1, 1, 2)
    p1 = np.ascontiguousarray(uv_b, np.float32).reshape(-1, 1, 2).copy()
    q, st, _ = cv2.calcOpticalFlowPyrLK(gray_a, gray_b, p0, p1, flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **params)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(gray_b, gray_a, q, p0.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                                            **params)
    q = q.reshape(-1, 2).astype(np.float64)
    fb = np.linalg.norm(back.reshape(-1, 2) - p0.reshape(-1, 2), axis=1)
    ok = (st.ravel() == 1) & (st2.ravel() == 1) & (fb < cfg.refine_fb_px)
    ok &= np.linalg.norm(q - np.asarray(uv_b, np.float64), axis=1) < cfg.refine_max_shift_px
    return q, ok


def match_hamming(desc_a: np.ndarray, desc_b: np.ndarray, ratio: float) -> np.ndarray:
    """(M, 2) index pairs that pass Lowe's ratio test and are mutual nearest neighbours."""
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)
    fwd = bf.knnMatch(desc_a, desc_b, k=2)
    bwd = bf.match(desc_b, desc_a)
    best_back = np.full(len(desc_b), -1)
    best_back[[m.queryIdx for m in bwd]] = [m.trainIdx for m in bwd]
    pairs = [(m[0].queryIdx, m[0].trainIdx) for m in fwd
             if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    pairs = np.array(pairs, int).reshape(-1, 2)
    return pairs[best_back[pairs[:, 1]] == pairs[:, 0]] if len(pairs) else pairs


_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], np.uint8)


def _orb_detect(gray: np.ndarray, cfg: FeatureConfig, mask: np.ndarray | None = None):
    orb = cv2.ORB_create(nfeatures=cfg.orb_detect_factor * cfg.max_features, fastThreshold=cfg.orb_fast_threshold)
    kps, desc = orb.detectAndCompute(gray, mask)
    if desc is None or not kps:
        return [], np.empty((0, 2), np.float32), np.empty((0, 32), np.uint8)
    return kps, np.array([k.pt for k in kps], np.float32), desc


def _subpix(gray: np.ndarray, pts: np.ndarray, cfg: FeatureConfig, force: bool = False) -> np.ndarray:
    """cornerSubPix positions; a point that moves more than 1.5 px (no corner there) keeps its own."""
    if not (cfg.orb_subpix or force) or not len(pts):
        return pts
    q = cv2.cornerSubPix(gray, np.ascontiguousarray(pts, np.float32).reshape(-1, 1, 2).copy(), (3, 3), (-1, -1),
                         (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.01)).reshape(-1, 2)
    far = np.linalg.norm(q - pts, axis=1) > 1.5
    q[far] = pts[far]
    return q


def _detect_orb_bucketed(gray: np.ndarray, cfg: FeatureConfig, existing: np.ndarray | None, target: int | None):
    target = cfg.max_features if target is None else target
    existing = np.empty((0, 2), np.float32) if existing is None else np.asarray(existing, np.float32)
    empty = (np.empty((0, 2), np.float32), np.empty((0, 32), np.uint8))
    need = target - len(existing)
    if need <= 0:
        return empty
    mask = np.full(gray.shape[:2], 255, np.uint8)
    for x, y in np.round(existing).astype(int):
        cv2.circle(mask, (int(x), int(y)), cfg.min_distance_px, 0, -1)
    kps, pts, desc = _orb_detect(gray, cfg, mask)
    if not len(pts):
        return empty
    n_cells = cfg.grid_cols * cfg.grid_rows
    have = np.bincount(cell_index(existing, gray.shape, cfg), minlength=n_cells) if len(existing) else \
        np.zeros(n_cells, int)
    quota = np.maximum(int(np.ceil(target / n_cells)) - have, 0)
    resp = np.array([k.response for k in kps])
    keep = cap_per_cell(cell_index(pts, gray.shape, cfg), np.argsort(-resp, kind="stable"), quota)
    keep = keep[np.argsort(-resp[keep], kind="stable")][:need]
    return _subpix(gray, pts[keep], cfg).astype(np.float32), desc[keep]


def track_orb(cur: np.ndarray, pts: np.ndarray, desc: np.ndarray, cfg: FeatureConfig,
              guess: np.ndarray | None = None, precise: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ORB tracking: each track's last descriptor matched to the ORB keypoints of ``cur`` within
    ``orb_search_px`` of its predicted pixel where ``precise`` marks the prediction as precise (a map point
    projected with the motion model), else within ``orb_search_wide_px`` (a rotation-only or homography
    guess misses the translation's flow, tens of px near the road in forward motion):
    the nearest in Hamming distance, below ``orb_max_hamming``, passing the ratio test against the
    second nearest and the nearest of its keypoint's candidates (one track per keypoint). Returns
    (new pixels, ok mask, the descriptors of the matched keypoints)."""
    from scipy.spatial import cKDTree

    n = len(pts)
    out = np.asarray(pts, np.float32).copy()
    ok = np.zeros(n, bool)
    new_desc = np.asarray(desc).copy()
    if n == 0:
        return out, ok, new_desc
    _, kp, kd = _orb_detect(cur, cfg)
    if not len(kp):
        return out, ok, new_desc
    center = np.asarray(pts if guess is None else guess, np.float64)
    radius = np.full(n, cfg.orb_search_wide_px)
    if guess is not None and precise is not None:
        radius[np.asarray(precise, bool)] = cfg.orb_search_px
    cand = cKDTree(kp).query_ball_point(center, radius)
    ti = np.repeat(np.arange(n), [len(c) for c in cand])
    if not len(ti):
        return out, ok, new_desc
    ki = np.concatenate([np.asarray(c, int) for c in cand])
    dist = _POPCOUNT[desc[ti] ^ kd[ki]].sum(axis=1).astype(int)
    order = np.lexsort((dist, ti))  # per track, nearest first
    ti, ki, dist = ti[order], ki[order], dist[order]
    first = np.r_[True, ti[1:] != ti[:-1]]
    second = np.full(n, 1 << 20)
    has_second = np.r_[first[1:] == False, False] & first  # noqa: E712 (numpy mask)
    second[ti[has_second]] = dist[np.flatnonzero(has_second) + 1]
    bt, bk, bd = ti[first], ki[first], dist[first]
    good = (bd <= cfg.orb_max_hamming) & (bd < cfg.orb_ratio * second[bt])
    bt, bk, bd = bt[good], bk[good], bd[good]
    o = np.lexsort((bd, bk))  # one track per keypoint: the nearest
    uniq = np.r_[True, bk[o][1:] != bk[o][:-1]]
    bt, bk = bt[o][uniq], bk[o][uniq]
    out[bt] = _subpix(cur, kp[bk], cfg)
    ok[bt] = True
    new_desc[bt] = kd[bk]
    return out, ok, new_desc
