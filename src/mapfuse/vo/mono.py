"""Monocular visual odometry: two-view initialisation (essential vs homography), then PnP tracking against
the triangulated map, new points by triangulation at keyframes, local bundle adjustment. The scale is
that of the first baseline (arbitrary, kept consistent by the map)."""

from __future__ import annotations

from collections.abc import Iterable

import cv2
import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.errors import RegistrationError
from mapfuse.vo.bundle import bundle_adjust
from mapfuse.vo.config import VOConfig
from mapfuse.vo.features import detect_bucketed
from mapfuse.vo.keyframes import Keyframe
from mapfuse.vo.mapstate import Tracks
from mapfuse.vo.tracker import FrameRecord, FrameTracker, VOResult
from mapfuse.vo.twoview import relative_pose

MIN_INIT_POINTS = 100  # triangulated points a two-view initialisation must produce


class MonoVO(FrameTracker):
    def __init__(self, K, config: VOConfig | None = None, image_size=None):
        super().__init__(K, config, image_size)
        self._ref: FrameRecord | None = None
        self._hist: list[tuple[FrameRecord, np.ndarray, np.ndarray]] = []
        self._prev_T_cw: np.ndarray | None = None  # last pose before tracking was lost
        self._prev_step = 1.0

    def _lose(self, rec: FrameRecord) -> None:
        if self.initialized and self.last_T_cw is not None:
            self._prev_T_cw = self.last_T_cw
            self._prev_step = float(np.linalg.norm(self.velocity[:3, 3])) or self._prev_step
        super()._lose(rec)
        self._ref = None

    def _start_reference(self, gray: np.ndarray, rec: FrameRecord) -> None:
        self.tracks = Tracks()
        self.tracks.add(detect_bucketed(gray, self.cfg.features), -1)
        self._ref, self._hist = rec, []

    def _initialize(self, gray: np.ndarray, rec: FrameRecord, extra) -> bool:
        tc = self.cfg.tracking
        if self._ref is None or len(self.tracks) < MIN_INIT_POINTS:
            self._start_reference(gray, rec)
            return False
        flow = np.median(np.linalg.norm(self.tracks.uv - self.tracks.birth_uv, axis=1))
        if flow < tc.init_min_flow_px:
            self._hist.append((rec, self.tracks.ids.copy(), self.tracks.uv.copy()))
            if rec.index - self._ref.index > 3 * tc.init_max_frames:  # a standing camera: keep waiting, fresh
                self._start_reference(gray, rec)
            return False
        try:
            tv = relative_pose(self.tracks.birth_uv, self.tracks.uv, self.K, self.cfg.two_view,
                               self.cfg.triangulation)
            if tv.point_mask.sum() < MIN_INIT_POINTS:
                raise RegistrationError(f"only {int(tv.point_mask.sum())} points triangulated")
        except RegistrationError as exc:
            self._hist.append((rec, self.tracks.ids.copy(), self.tracks.uv.copy()))
            if rec.index - self._ref.index >= tc.init_max_frames:
                self.events.append({"frame": rec.index, "event": "initialisation failed", "reason": str(exc)})
                self._start_reference(gray, rec)
            return False
        self._build_initial_map(gray, rec, tv)
        return True

    def _build_initial_map(self, gray, rec: FrameRecord, tv) -> None:
        reinit = self._prev_T_cw is not None
        T0 = self._prev_T_cw if reinit else np.eye(4)
        scale = self._prev_step * (rec.index - self._ref.index) if reinit else 1.0
        T10 = tv.T_b_a.copy()
        T10[:3, 3] *= scale
        T1 = T10 @ T0
        k0 = len(self.kfs)
        self.kfs.append(Keyframe(self._ref.index, T0.copy(), 0))
        self.kfs.append(Keyframe(rec.index, T1.copy(), 0))
        self._ref.keyframe = rec.keyframe = True
        good = np.flatnonzero(tv.point_mask)
        X = tf.apply(tf.invert(T0), tv.points_a[good] * scale)
        ids = self._add_landmarks(X, gray, self.tracks.uv[good])
        self.tracks.lm[good] = ids
        self.tracks.birth_kf[:] = k0
        self.obs.add(k0, ids, self.tracks.birth_uv[good].astype(float))
        self.obs.add(k0 + 1, ids, self.tracks.uv[good].astype(float))
        self.lms.n_obs[ids] += 2
        sel = (self.obs.kf >= k0)
        lm_ids, pt = np.unique(self.obs.lm[sel], return_inverse=True)
        res = bundle_adjust(np.array([T0, T1]), self.lms.xyz[lm_ids], self.obs.kf[sel] - k0, pt, self.obs.uv[sel],
                            self.K, np.array([True, False]), self.cfg.bundle)
        # the baseline is the gauge of a monocular map: put it back to the chosen length
        T1b = res.poses[1]
        c0, c1 = tf.invert(T0)[:3, 3], tf.invert(T1b)[:3, 3]
        s = scale / max(np.linalg.norm(c1 - c0), 1e-12)
        pts = c0 + (res.points - c0) * s
        T1n = tf.invert(T1b)
        T1n[:3, 3] = c0 + (T1n[:3, 3] - c0) * s
        self.kfs[k0 + 1].T_cw = tf.invert(T1n)
        self.lms.xyz[lm_ids] = pts
        self.kfs[k0].tracked = self.kfs[k0 + 1].tracked = len(ids)
        self._ref.ref_kf, self._ref.T_rel = k0, np.eye(4)
        self._ref.status = "initialized"
        self._pose_history(k0)
        self._unlink_outliers(k0 + 1)
        rec.ref_kf, rec.T_rel = k0 + 1, np.eye(4)
        rec.map_matches = len(ids)
        prev = self._hist[-1][0] if self._hist and self._hist[-1][0].T_rel is not None else self._ref
        T_prev = prev.T_rel @ self.kfs[prev.ref_kf].T_cw
        self.velocity = self.kfs[k0 + 1].T_cw @ tf.invert(T_prev)
        self.last_T_cw = self.kfs[k0 + 1].T_cw
        if reinit:
            self.events.append({"frame": rec.index, "event": "reinitialized", "from_frame": self._ref.index,
                                "scale_from": "previous speed (a monocular restart cannot know the scale)"})
        self.tracks.add(detect_bucketed(gray, self.cfg.features, self.tracks.uv), k0 + 1)
        self._hist = []

    def _pose_history(self, k0: int) -> None:
        """Frames between the two initial keyframes: PnP against the new map with their tracked pixels."""
        lm_of = dict(zip(self.tracks.ids[self.tracks.lm >= 0].tolist(), self.tracks.lm[self.tracks.lm >= 0].tolist()))
        for rec, ids, uv in self._hist:
            sel = np.array([i in lm_of for i in ids.tolist()], bool)
            if sel.sum() < self.cfg.tracking.min_pnp_inliers:
                continue
            obj = self.lms.xyz[[lm_of[i] for i in ids[sel].tolist()]]
            ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, uv[sel].astype(np.float64), self.K, None,
                                                     reprojectionError=self.cfg.tracking.pnp_reprojection_px,
                                                     flags=cv2.SOLVEPNP_EPNP)
            if not ok or inl is None or len(inl) < self.cfg.tracking.min_pnp_inliers:
                continue
            inl = inl.ravel()
            rvec, tvec = cv2.solvePnPRefineLM(obj[inl], uv[sel][inl].astype(np.float64), self.K, None, rvec, tvec)
            T = tf.make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel())
            rec.ref_kf, rec.T_rel = k0, T @ tf.invert(self.kfs[k0].T_cw)
            rec.map_matches = len(inl)
            rec.status = "tracking"

    def _new_points(self, gray, kf, extra) -> None:
        self._triangulate_tracks(gray, kf)


def run_mono(frames: Iterable[tuple[float, np.ndarray]], K: np.ndarray, config: VOConfig | None = None,
             image_size: tuple[int, int] | None = None, progress=None) -> VOResult:
    """Monocular VO over (timestamp, image) pairs; returns every posed frame, keyframes and the map."""
    vo = MonoVO(K, config, image_size)
    for ts, img in frames:
        vo.process(img, ts)
        if progress:
            progress()
    vo.finish()
    return vo.result()
