"""The frame loop both front ends share: KLT tracking, PnP with RANSAC against the map, keyframe
insertion, new points, local bundle adjustment, and per-frame records. Mono and stereo differ only in
how the map starts and how a keyframe makes new points (``_initialize`` / ``_new_points``)."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import InputError, RegistrationError
from mapfuse.core.trajectory import Trajectory
from mapfuse.vo.bundle import bundle_adjust
from mapfuse.vo.config import VOConfig
from mapfuse.vo.features import detect_bucketed, homography_guess, to_gray, track_klt, track_orb
from mapfuse.vo.keyframes import Keyframe, needs_keyframe, window_start
from mapfuse.vo.mapstate import Landmarks, Observations, Tracks

log = logging.getLogger(__name__)

MIN_TEXTURE_STD = 2.0  # grey-level standard deviation below which a frame is black / textureless


@dataclass
class FrameRecord:
    index: int
    timestamp: float
    tracked_features: int = 0  # tracks that survived KLT into this frame (before any new detection)
    map_matches: int = 0  # PnP inliers (features tracked against the map)
    keyframe: bool = False
    reprojection_px: float = float("nan")
    time_s: float = 0.0
    status: str = "tracking"  # initializing | initialized | tracking | lost | reinitialized
    ref_kf: int = -1
    T_rel: np.ndarray | None = field(default=None, repr=False)  # T_frame_refkf (camera <- ref keyframe camera)


@dataclass
class VOResult:
    trajectory: Trajectory  # T_world_camera per posed frame (world = first keyframe's camera)
    keyframes: Trajectory
    map: PointCloud  # colour = grey level, labels = how many keyframes observed the point
    frames: list[FrameRecord]
    events: list[dict]
    posed: np.ndarray  # frame indices in the trajectory
    trajectory_vo: Trajectory | None = None  # with corner recovery: the uncorrected VO trajectory
    scale_consistency: dict | None = None  # per keyframe: map depths against the poses' baseline (see FrameTracker)

    def metrics(self) -> dict:
        fr = self.frames
        times = np.array([f.time_s for f in fr])
        return {
            "frames": len(fr),
            "posed_frames": int(len(self.posed)),
            "keyframes": int(sum(f.keyframe for f in fr)),
            "map_points": int(len(self.map)),
            "per_frame": {
                "timestamp": [f.timestamp for f in fr],
                "tracked_features": [f.tracked_features for f in fr],
                "map_matches": [f.map_matches for f in fr],
                "keyframe": [f.keyframe for f in fr],
                "reprojection_px": [None if not np.isfinite(f.reprojection_px) else f.reprojection_px for f in fr],
                "time_s": [f.time_s for f in fr],
                "status": [f.status for f in fr],
            },
            "mean_time_per_frame_s": float(times.mean()) if len(times) else 0.0,
            "fps": float(len(times) / max(times.sum(), 1e-9)),
            "events": self.events,
            **({"scale_consistency": self.scale_consistency} if self.scale_consistency is not None else {}),
        }


class FrameTracker:
    def __init__(self, K: np.ndarray, config: VOConfig | None = None, image_size: tuple[int, int] | None = None):
        self.K = np.asarray(K, float)
        self.cfg = config or VOConfig()
        self.image_size = image_size
        self.lms = Landmarks()
        self.tracks = Tracks()
        self.obs = Observations()
        self.kfs: list[Keyframe] = []
        self.frames: list[FrameRecord] = []
        self.events: list[dict] = []
        self.prev_gray: np.ndarray | None = None
        self.initialized = False
        self.velocity = np.eye(4)  # T_cur_prev of the last step (constant-velocity prior for PnP)
        self.last_T_cw: np.ndarray | None = None

    # -- hooks ---------------------------------------------------------------------------------------
    def _initialize(self, gray: np.ndarray, rec: FrameRecord, extra) -> bool:
        raise NotImplementedError

    def _new_points(self, gray: np.ndarray, kf: int, extra) -> None:
        raise NotImplementedError

    # -- the loop ------------------------------------------------------------------------------------
    def process(self, image: np.ndarray, timestamp: float, extra=None) -> FrameRecord:
        t0 = time.perf_counter()
        gray = to_gray(image)
        if self.image_size is not None and (gray.shape[1], gray.shape[0]) != tuple(self.image_size):
            raise InputError(f"frame {len(self.frames)} is {gray.shape[1]}x{gray.shape[0]} but the calibration is "
                             f"for {self.image_size[0]}x{self.image_size[1]}")
        if self.frames and gray.shape != self.prev_gray.shape:
            raise InputError(f"frame {len(self.frames)} is {gray.shape[1]}x{gray.shape[0]}, the previous ones "
                             f"{self.prev_gray.shape[1]}x{self.prev_gray.shape[0]}")
        rec = FrameRecord(len(self.frames), float(timestamp))
        self.frames.append(rec)
        if float(cv2.meanStdDev(gray)[1][0, 0]) < MIN_TEXTURE_STD:
            rec.status = "lost"
            self.events.append({"frame": rec.index, "event": "textureless or black frame: no features"})
            self._lose(rec)
            self.prev_gray = gray
            rec.time_s = time.perf_counter() - t0
            return rec
        if self.prev_gray is not None and len(self.tracks):
            check = None if not (self.initialized and self.cfg.features.fb_map_tracks_skip) else self.tracks.lm < 0
            if self.cfg.features.detector == "orb":
                precise = self.tracks.lm >= 0 if self.initialized and self.last_T_cw is not None else None
                uv, ok, self.tracks.desc = track_orb(gray, self.tracks.uv, self.tracks.desc, self.cfg.features,
                                                     self._predict(gray), precise)
            else:
                uv, ok = track_klt(self.prev_gray, gray, self.tracks.uv, self.cfg.features, self._predict(gray),
                                   check)
            self.tracks.uv = uv.astype(np.float32)
            self.tracks.keep(ok)
        rec.tracked_features = len(self.tracks)
        if not self.initialized:
            rec.status = "initializing"
            if self._initialize(gray, rec, extra):
                self.initialized = True
                rec.status = "initialized" if not self.events or self.events[-1].get("event") != "lost" \
                    else "reinitialized"
        else:
            self._track(gray, rec, extra)
        self.prev_gray = gray
        rec.time_s = time.perf_counter() - t0
        return rec

    def _predict(self, gray: np.ndarray) -> np.ndarray | None:
        """Expected pixels of the live tracks in the new frame: map points projected with the constant-
        velocity pose, the others moved by the predicted rotation's homography K R K^-1; before the map
        exists, a homography fitted to a few wide-window tracks."""
        if not self.initialized or self.last_T_cw is None:
            return homography_guess(self.prev_gray, gray, self.tracks.uv, self.cfg.features)
        Kinv = np.linalg.inv(self.K)
        H = self.K @ self.velocity[:3, :3] @ Kinv
        guess = cv2.perspectiveTransform(self.tracks.uv.reshape(-1, 1, 2).astype(np.float32), H).reshape(-1, 2)
        has = np.flatnonzero(self.tracks.lm >= 0)
        if len(has):
            T = self.velocity @ self.last_T_cw
            Pc = self.lms.xyz[self.tracks.lm[has]] @ T[:3, :3].T + T[:3, 3]
            front = Pc[:, 2] > 1e-6
            z = np.where(front, Pc[:, 2], 1.0)
            uv = Pc[:, :2] / z[:, None] * [self.K[0, 0], self.K[1, 1]] + [self.K[0, 2], self.K[1, 2]]
            guess[has[front]] = uv[front]
        return guess

    def _lose(self, rec: FrameRecord) -> None:
        if self.initialized:
            self.events.append({"frame": rec.index, "event": "lost", "reason": "too few map matches"})
        self.initialized = False
        self.tracks = Tracks()

    def _track(self, gray: np.ndarray, rec: FrameRecord, extra) -> None:
        tc = self.cfg.tracking
        has = np.flatnonzero(self.tracks.lm >= 0)
        if len(has) < tc.min_pnp_inliers:
            rec.status = "lost"
            self._lose(rec)
            return
        obj = self.lms.xyz[self.tracks.lm[has]]
        img = self.tracks.uv[has].astype(np.float64)
        guess = self.velocity @ self.last_T_cw
        rvec, _ = cv2.Rodrigues(guess[:3, :3])
        tvec = guess[:3, 3].reshape(3, 1).copy()
        ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, self.K, None, rvec.copy(), tvec, useExtrinsicGuess=True,
                                                 iterationsCount=tc.pnp_iterations,
                                                 reprojectionError=tc.pnp_reprojection_px, confidence=0.999,
                                                 flags=cv2.SOLVEPNP_ITERATIVE)
        n_in = 0 if inl is None else len(inl)
        if not ok or n_in < tc.min_pnp_inliers:
            rec.status = "lost"
            self._lose(rec)
            return
        inl = inl.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], self.K, None, rvec, tvec)
        T_cw = tf.make_transform(cv2.Rodrigues(rvec)[0], tvec.ravel())
        # tracks that disagree with the pose lose their landmark (they drifted or hit a moving object)
        proj, _ = cv2.projectPoints(obj, rvec, tvec, self.K, None)
        err = np.linalg.norm(proj.reshape(-1, 2) - img, axis=1)
        bad = has[err > tc.pnp_reprojection_px]
        keep = np.ones(len(self.tracks), bool)
        keep[bad] = False
        self.tracks.keep(keep)
        good = err <= tc.pnp_reprojection_px
        rec.map_matches = int(good.sum())
        rec.reprojection_px = float(np.sqrt(np.mean(err[good] ** 2))) if good.any() else float("nan")
        self._set_pose(rec, T_cw)
        kf = self.kfs[-1]
        if needs_keyframe(rec.index - kf.frame, rec.map_matches, kf.tracked, self.cfg.keyframes) or \
                rec.map_matches < 2 * self.cfg.keyframes.min_tracked:
            self._insert_keyframe(gray, rec, T_cw, extra)

    def _set_pose(self, rec: FrameRecord, T_cw: np.ndarray) -> None:
        if self.last_T_cw is not None and rec.status != "initialized":
            self.velocity = T_cw @ tf.invert(self.last_T_cw)
        self.last_T_cw = T_cw
        kf = len(self.kfs) - 1
        rec.ref_kf = kf
        rec.T_rel = T_cw @ tf.invert(self.kfs[kf].T_cw)

    def _insert_keyframe(self, gray: np.ndarray, rec: FrameRecord, T_cw: np.ndarray, extra) -> int:
        with_lm = self.tracks.lm >= 0
        k = len(self.kfs)
        self.kfs.append(Keyframe(rec.index, T_cw.copy(), int(with_lm.sum())))
        rec.keyframe = True
        lm_ids = self.tracks.lm[with_lm]
        self.obs.add(k, lm_ids, self.tracks.uv[with_lm].astype(float))
        self.lms.n_obs[lm_ids] += 1
        self._new_points(gray, k, extra)
        if k % max(1, self.cfg.bundle.every) == 0:
            self._local_bundle(k)
        T_new = self.kfs[k].T_cw
        rec.ref_kf, rec.T_rel = k, np.eye(4)
        self.last_T_cw = T_new
        self.kfs[k].tracked = int((self.tracks.lm >= 0).sum())
        fresh = detect_bucketed(gray, self.cfg.features, self.tracks.uv)
        self.tracks.add(fresh, k)
        return k

    def _triangulate_tracks(self, gray: np.ndarray, kf: int) -> None:
        """Mono new points: tracks without a landmark, born at an earlier keyframe, triangulated between
        their birth keyframe and this one when parallax and reprojection allow; those near the side borders
        only while the map is thin (``_border_selection``)."""
        from mapfuse.vo.twoview import triangulate

        cand = np.flatnonzero((self.tracks.lm < 0) & (self.tracks.birth_kf < kf))
        if not len(cand):
            return
        T_b = self.kfs[kf].T_cw
        c_b = -T_b[:3, :3].T @ T_b[:3, 3]
        found = []  # (birth keyframe, track indices, points, parallax in degrees) per birth keyframe
        for birth in np.unique(self.tracks.birth_kf[cand]):  # one batch per birth keyframe (a handful)
            sel = cand[self.tracks.birth_kf[cand] == birth]
            T_a = self.kfs[birth].T_cw
            X, ok = triangulate(self.K, T_a, T_b, self.tracks.birth_uv[sel].astype(float),
                                self.tracks.uv[sel].astype(float), self.cfg.triangulation)
            if ok.any():
                ra, rb = X[ok] + T_a[:3, :3].T @ T_a[:3, 3], X[ok] - c_b
                norms = np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1)
                cos = np.sum(ra * rb, axis=1) / np.maximum(norms, 1e-12)
                found.append((int(birth), sel[ok], X[ok], np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))))
        if not found:
            return
        sel_all = np.concatenate([f[1] for f in found])
        keep = self._border_selection(self.tracks.birth_uv[sel_all], self.tracks.uv[sel_all],
                                      np.concatenate([f[3] for f in found]))
        start = 0
        for birth, sel, X, _ in found:
            mine = keep[start:start + len(sel)]
            start += len(sel)
            if not mine.any():
                continue
            sel, X = sel[mine], X[mine]
            ids = self._add_landmarks(X, gray, self.tracks.uv[sel])
            self.tracks.lm[sel] = ids
            self.obs.add(birth, ids, self.tracks.birth_uv[sel].astype(float))
            self.obs.add(kf, ids, self.tracks.uv[sel].astype(float))
            self.lms.n_obs[ids] += 2

    def _border_selection(self, uv_birth: np.ndarray, uv: np.ndarray, parallax_deg: np.ndarray) -> np.ndarray:
        """Which new points to make: those whose rays lie within ``max_bearing_deg`` of the optical axis in
        both keyframes; the others (near the image's side borders, where the scale grows in the turns) only
        while the frame has fewer than ``map_tracks_target`` tracks with a landmark, largest parallax first."""
        tc = self.cfg.triangulation
        keep = self._within_bearing(uv_birth) & self._within_bearing(uv)
        room = tc.map_tracks_target - int((self.tracks.lm >= 0).sum()) - int(keep.sum())
        if room > 0:
            out = np.flatnonzero(~keep)
            keep[out[np.argsort(-parallax_deg[out])[:room]]] = True
        return keep

    def _within_bearing(self, uv: np.ndarray) -> np.ndarray:
        """Pixels whose ray is within ``max_bearing_deg`` of the optical axis."""
        x = (uv - self.K[:2, 2]) / np.diag(self.K)[:2]
        return np.sum(x * x, axis=1) < np.tan(np.radians(self.cfg.triangulation.max_bearing_deg)) ** 2

    def _add_landmarks(self, X: np.ndarray, gray: np.ndarray, uv: np.ndarray) -> np.ndarray:
        px = np.clip(np.round(uv).astype(int), 0, [gray.shape[1] - 1, gray.shape[0] - 1])
        return self.lms.add(X, gray[px[:, 1], px[:, 0]].astype(float) / 255.0)

    def _local_bundle(self, k: int, w0: int | None = None, fixed_count: int | None = None) -> None:
        bc = self.cfg.bundle
        w0 = window_start(len(self.kfs), bc.window) if w0 is None else w0
        in_win = self.obs.kf >= w0
        if not in_win.any():
            return
        lm_win = self.obs.lm[in_win]
        counts = np.bincount(lm_win, minlength=len(self.lms))
        use = in_win & (counts[self.obs.lm] >= 2) & self.lms.alive[self.obs.lm]
        if use.sum() < 10:
            return
        lm_ids, pt = np.unique(self.obs.lm[use], return_inverse=True)
        kf_ids = np.arange(w0, len(self.kfs))
        cam = self.obs.kf[use] - w0
        poses = np.array([self.kfs[i].T_cw for i in kf_ids])
        fixed = np.zeros(len(kf_ids), bool)
        fixed[:min(self._fixed_count() if fixed_count is None else fixed_count, len(kf_ids))] = True
        res = bundle_adjust(poses, self.lms.xyz[lm_ids], cam, pt, self.obs.uv[use], self.K, fixed, bc)
        for i, c in enumerate(kf_ids):
            self.kfs[c].T_cw = res.poses[i]
        self.lms.xyz[lm_ids] = res.points
        bad_obs = np.flatnonzero(use)[res.errors_px > bc.max_error_px]
        if len(bad_obs):
            self.obs.drop(np.isin(np.arange(len(self.obs.kf)), bad_obs))
        self._unlink_outliers(k)

    def _fixed_count(self) -> int:
        return self.cfg.bundle.fixed

    def _unlink_outliers(self, k: int) -> None:
        """Live tracks whose landmark now reprojects badly in the current keyframe lose the link."""
        has = np.flatnonzero(self.tracks.lm >= 0)
        if not len(has):
            return
        T = self.kfs[k].T_cw
        Pc = self.lms.xyz[self.tracks.lm[has]] @ T[:3, :3].T + T[:3, 3]
        z = np.where(Pc[:, 2] > 1e-9, Pc[:, 2], 1e-9)
        uv = Pc[:, :2] / z[:, None] * [self.K[0, 0], self.K[1, 1]] + [self.K[0, 2], self.K[1, 2]]
        err = np.linalg.norm(uv - self.tracks.uv[has], axis=1)
        bad = (err > self.cfg.bundle.max_error_px) | (Pc[:, 2] <= 0)
        self.tracks.lm[has[bad]] = -1

    # -- results -------------------------------------------------------------------------------------
    def finish(self) -> None:
        """A last adjustment over every keyframe (the first held fixed), ORB-SLAM's full BA."""
        if self.cfg.bundle.final_global and len(self.kfs) > 2:
            self._local_bundle(len(self.kfs) - 1, w0=0, fixed_count=self._fixed_count_global())

    def _fixed_count_global(self) -> int:
        return 1

    def result(self) -> VOResult:
        if not self.kfs:
            raise RegistrationError("visual odometry never initialised: no two frames with enough parallax and "
                                    "matched features")
        posed = [f for f in self.frames if f.ref_kf >= 0]
        poses = np.array([tf.invert(f.T_rel @ self.kfs[f.ref_kf].T_cw) for f in posed])
        traj = Trajectory(np.array([f.timestamp for f in posed]), poses)
        kf_traj = Trajectory(np.array([self.frames[k.frame].timestamp for k in self.kfs]),
                             np.array([tf.invert(k.T_cw) for k in self.kfs]))
        seen = self.lms.alive & (self.lms.n_obs >= 2)
        col = np.repeat(self.lms.color[seen][:, None], 3, axis=1)
        cloud = PointCloud(self.lms.xyz[seen], colors=col, labels=self.lms.n_obs[seen])  # labels: observation count
        return VOResult(traj, kf_traj, cloud, self.frames, self.events, np.array([f.index for f in posed], int),
                        scale_consistency=self._scale_consistency())

    def _scale_consistency(self) -> dict:
        """Per keyframe k, how well the map's scale agrees with the poses': the points that keyframe k and
        keyframe j = k - ``scale_check_keyframes`` both observe are triangulated again from their two pixels
        with the final poses' rotation and a unit baseline; the median ratio of their map depths in j to
        those depths is the baseline the map implies, divided by the poses' baseline |c_k - c_j| it is 1 for
        a consistent map. Its log drifts where the points carry one scale and the trajectory another (a
        monocular map's scale is otherwise unobservable without a reference). Keyframes with fewer than
        ``scale_check_min_points`` shared points get null."""
        from mapfuse.vo.twoview import triangulate

        bc = self.cfg.bundle
        n, span = len(self.kfs), bc.scale_check_keyframes
        alive = self.lms.alive[self.obs.lm] if len(self.obs.lm) else np.zeros(0, bool)
        log_ratio: list[float | None] = [None] * n
        points = [0] * n
        for k in range(span, n):
            j = k - span
            in_j, in_k = (self.obs.kf == j) & alive, (self.obs.kf == k) & alive
            common, ij, ik = np.intersect1d(self.obs.lm[in_j], self.obs.lm[in_k], return_indices=True)
            if len(common) < bc.scale_check_min_points:
                continue
            T_j, T_k = self.kfs[j].T_cw, self.kfs[k].T_cw
            T_kj = T_k @ tf.invert(T_j)
            base = float(np.linalg.norm(T_kj[:3, 3]))
            if base < 1e-9:
                continue
            T_unit = T_kj.copy()
            T_unit[:3, 3] /= base
            X, ok = triangulate(self.K, np.eye(4), T_unit, self.obs.uv[in_j][ij], self.obs.uv[in_k][ik],
                                self.cfg.triangulation)
            z_map = (self.lms.xyz[common] @ T_j[:3, :3].T + T_j[:3, 3])[:, 2]
            ok &= z_map > 0
            if ok.sum() < bc.scale_check_min_points:
                continue
            log_ratio[k] = float(np.log(np.median(z_map[ok] / X[ok, 2]) / base))
            points[k] = int(ok.sum())
        vals = np.abs([v for v in log_ratio if v is not None])
        return {"keyframe_frames": [kf.frame for kf in self.kfs], "span_keyframes": span,
                "log_ratio": log_ratio, "points": points, "checked_keyframes": int(len(vals)),
                "median_abs_log_ratio": float(np.median(vals)) if len(vals) else None,
                "max_abs_log_ratio": float(vals.max()) if len(vals) else None}
