"""Stereo visual odometry: the map starts from the first rectified pair and every keyframe adds points whose
depth comes from the existing SGBM front end (Z = f B / d), so the trajectory is metric. Tracking, keyframes
and bundle adjustment are the shared frame loop's; poses are reported for the (unrectified) left camera."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import replace

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.errors import InputError
from mapfuse.core.trajectory import Trajectory
from mapfuse.sensors.calibration import StereoCalibration
from mapfuse.sensors.stereo import SGBMConfig, disparity_band, rectify_pair, sgbm_disparity
from mapfuse.vo.config import VOConfig
from mapfuse.vo.features import detect_bucketed
from mapfuse.vo.keyframes import Keyframe
from mapfuse.vo.tracker import FrameRecord, FrameTracker, VOResult

MIN_STEREO_POINTS = 50


class StereoVO(FrameTracker):
    def __init__(self, calib: StereoCalibration, config: VOConfig | None = None, sgbm: SGBMConfig | None = None):
        self.calib = calib
        self.sgbm = sgbm or SGBMConfig()
        self._rect_K: np.ndarray | None = None
        self.R1 = np.eye(3)
        self.last_disparity: np.ndarray | None = None
        super().__init__(np.eye(3), config, None)
        self._restart_pose: np.ndarray | None = None

    def rectify(self, left: np.ndarray, right: np.ndarray):
        l_r, r_r, Q, P1, R1 = rectify_pair(left, right, self.calib, return_rotation=True)
        if self._rect_K is None:
            self._rect_K = P1[:3, :3].copy()
            self.K = self._rect_K
            self.R1 = R1
            self.baseline = 1.0 / abs(Q[3, 2])
        return l_r, r_r

    def process_pair(self, left: np.ndarray, right: np.ndarray, timestamp: float) -> FrameRecord:
        l_r, r_r = self.rectify(left, right)
        return self.process(l_r, timestamp, extra=r_r)

    def _disparity(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        sc = self.cfg.stereo
        d0, nd = disparity_band(self.K[0, 0], self.baseline, None, sc.max_depth_m, self.sgbm.num_disparities)
        from mapfuse.vo.features import to_gray

        disp = sgbm_disparity(to_gray(left), to_gray(right), replace(self.sgbm, min_disparity=d0, num_disparities=nd))
        self.last_disparity = disp
        return disp

    def _stereo_points(self, gray, right, idx: np.ndarray, T_cw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points for the tracks ``idx`` that have a valid disparity at their pixel."""
        disp = self._disparity(gray, right)
        uv = self.tracks.uv[idx]
        px = np.clip(np.round(uv).astype(int), 0, [gray.shape[1] - 1, gray.shape[0] - 1])
        d = disp[px[:, 1], px[:, 0]]
        ok = np.isfinite(d) & (d >= self.cfg.stereo.min_disparity_px)
        f, cx, cy = self.K[0, 0], self.K[0, 2], self.K[1, 2]
        z = f * self.baseline / np.where(ok, d, 1.0)
        ok &= z <= self.cfg.stereo.max_depth_m
        Xc = np.column_stack([(uv[:, 0] - cx) * z / f, (uv[:, 1] - cy) * z / self.K[1, 1], z])
        return tf.apply(tf.invert(T_cw), Xc[ok]), idx[ok]

    def _initialize(self, gray, rec: FrameRecord, right) -> bool:
        T0 = self._restart_pose if self._restart_pose is not None else np.eye(4)
        self.tracks = type(self.tracks)()
        self.tracks.add(detect_bucketed(gray, self.cfg.features), len(self.kfs))
        X, idx = self._stereo_points(gray, right, np.arange(len(self.tracks)), T0)
        if len(idx) < MIN_STEREO_POINTS:
            self.events.append({"frame": rec.index, "event": "stereo initialisation failed",
                                "reason": f"only {len(idx)} features with a valid disparity"})
            return False
        k = len(self.kfs)
        self.kfs.append(Keyframe(rec.index, T0.copy(), len(idx)))
        rec.keyframe = True
        ids = self._add_landmarks(X, gray, self.tracks.uv[idx])
        self.tracks.lm[idx] = ids
        self.obs.add(k, ids, self.tracks.uv[idx].astype(float))
        self.lms.n_obs[ids] += 1
        rec.ref_kf, rec.T_rel, rec.map_matches = k, np.eye(4), len(idx)
        if self._restart_pose is not None:
            self.events.append({"frame": rec.index, "event": "reinitialized", "from": "stereo pair (metric)"})
        self.last_T_cw = T0
        self.velocity = np.eye(4)
        return True

    def _lose(self, rec: FrameRecord) -> None:
        if self.initialized and self.last_T_cw is not None:
            self._restart_pose = self.last_T_cw.copy()
        super()._lose(rec)

    def _new_points(self, gray, kf, right) -> None:
        cand = np.flatnonzero(self.tracks.lm < 0)
        if len(cand):
            X, idx = self._stereo_points(gray, right, cand, self.kfs[kf].T_cw)
            if len(idx):
                ids = self._add_landmarks(X, gray, self.tracks.uv[idx])
                self.tracks.lm[idx] = ids
                self.obs.add(kf, ids, self.tracks.uv[idx].astype(float))
                self.lms.n_obs[ids] += 1

    def _insert_keyframe(self, gray, rec, T_cw, extra) -> int:
        k = super()._insert_keyframe(gray, rec, T_cw, extra)
        # the fresh detections get their depth now, so the next frames can already track them in 3-D
        self._new_points(gray, k, extra)
        return k

    def result(self) -> VOResult:
        res = super().result()
        S = tf.make_transform(self.R1)  # T_rect_left: rectified camera <- original left camera
        Si = tf.invert(S)

        def to_left(traj: Trajectory) -> Trajectory:
            return Trajectory(traj.timestamps, Si @ traj.poses @ S)

        res.trajectory, res.keyframes = to_left(res.trajectory), to_left(res.keyframes)
        res.map = res.map.transformed(Si)
        return res


def run_stereo(pairs: Iterable[tuple[float, np.ndarray, np.ndarray]], calib: StereoCalibration,
               config: VOConfig | None = None, progress=None) -> VOResult:
    """Stereo VO over (timestamp, left, right) triples."""
    vo = StereoVO(calib, config)
    n = 0
    for ts, left, right in pairs:
        if left.shape[:2] != right.shape[:2]:
            raise InputError(f"frame {n}: left image {left.shape[1]}x{left.shape[0]}, right "
                             f"{right.shape[1]}x{right.shape[0]}")
        vo.process_pair(left, right, ts)
        n += 1
        if progress:
            progress()
    vo.finish()
    return vo.result()
