"""Trajectory metrics: ATE (translation and rotation), RPE, registration errors, the panoramic-camera
thesis's accuracy / trueness / repeatability over repeated runs, and the windowed distance to a ground-truth
spline."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline

from mapfuse.core import transforms as tf
from mapfuse.core.errors import AssociationError, InputError
from mapfuse.core.trajectory import Trajectory
from mapfuse.eval.alignment import alignment_transform
from mapfuse.eval.association import associate, interpolate_poses
from mapfuse.io.jsonable import jsonable


def error_stats(errors: np.ndarray, suffix: str = "_m") -> dict[str, float]:
    """rmse, mean, median, std, min, max and MAE (mean absolute error) of error magnitudes."""
    e = np.abs(np.asarray(errors, float))
    if len(e) == 0:
        raise InputError("no errors to summarise")
    return {
        f"rmse{suffix}": float(np.sqrt(np.mean(e * e))),
        f"mean{suffix}": float(e.mean()),
        f"median{suffix}": float(np.median(e)),
        f"std{suffix}": float(e.std()),
        f"min{suffix}": float(e.min()),
        f"max{suffix}": float(e.max()),
        f"mae{suffix}": float(e.mean()),
        "count": int(len(e)),
    }


@dataclass
class ATEResult:
    """Absolute trajectory error after alignment. ``alignment`` is T_reference_estimate (4x4 similarity)."""

    translation: dict[str, float]
    rotation: dict[str, float]
    horizontal: dict[str, float]
    alignment: np.ndarray
    scale: float
    matched_poses: int
    time_overlap_s: float
    align_mode: str
    association: str
    errors_m: np.ndarray = field(repr=False)
    errors_deg: np.ndarray = field(repr=False)
    timestamps: np.ndarray = field(repr=False)
    reference_xyz: np.ndarray = field(repr=False)
    estimate_xyz: np.ndarray = field(repr=False)

    @property
    def rmse_m(self) -> float:
        return self.translation["rmse_m"]

    def to_dict(self) -> dict:
        return jsonable({
            "ate": self.translation,
            "ate_rotation": self.rotation,
            "ate_horizontal": self.horizontal,
            "alignment": self.alignment,
            "align": self.align_mode,
            "scale": self.scale,
            "association": self.association,
            "matched_poses": self.matched_poses,
            "time_overlap_s": self.time_overlap_s,
        })


def ate(reference: Trajectory, estimate: Trajectory, align: str = "se3", assoc: str = "time",
        max_dt: float = 0.01, align_first_n: int | None = None, offset: float = 0.0) -> ATEResult:
    """Absolute trajectory error of ``estimate`` against ``reference`` (evo's APE on the translation part,
    plus rotation angles and the horizontal (x, y) components)."""
    a = associate(reference, estimate, assoc, max_dt, offset)
    ref_xyz, est_xyz = a.reference.positions, a.estimate.positions
    T = alignment_transform(ref_xyz, est_xyz, align, align_first_n)
    aligned = a.estimate.transformed(T)
    diff = ref_xyz - aligned.positions
    e = np.linalg.norm(diff, axis=1)
    e_xy = np.linalg.norm(diff[:, :2], axis=1)
    dR = np.einsum("nij,nkj->nik", a.reference.rotations, aligned.rotations)
    ang = np.degrees(np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    return ATEResult(
        translation=error_stats(e), rotation=error_stats(ang, "_deg"), horizontal=error_stats(e_xy),
        alignment=T, scale=tf.sim3_decompose(T)[0], matched_poses=a.matched, time_overlap_s=a.time_overlap_s,
        align_mode=align, association=assoc, errors_m=e, errors_deg=ang, timestamps=a.reference.timestamps,
        reference_xyz=ref_xyz, estimate_xyz=aligned.positions,
    )


def rpe(reference: Trajectory, estimate: Trajectory, delta: float = 1, unit: str = "frames", assoc: str = "time",
        max_dt: float = 0.01, align: str = "none") -> dict:
    """Relative pose error over ``delta`` frames (or metres of reference path): translation and rotation."""
    a = associate(reference, estimate, assoc, max_dt)
    ref, est = a.reference, a.estimate
    if align != "none":
        est = est.transformed(alignment_transform(ref.positions, est.positions, align))
    n = len(ref)
    if unit == "frames":
        d = int(delta)
        if d < 1 or d >= n:
            raise InputError(f"RPE delta {delta} frames needs 1 <= delta < {n}")
        i = np.arange(n - d)
        j = i + d
    elif unit == "m":
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ref.positions, axis=0), axis=1))])
        j = np.searchsorted(s, s + float(delta))
        i = np.nonzero(j < n)[0]
        j = j[i]
        if len(i) == 0:
            raise InputError(f"reference path ({s[-1]:.2f} m) is shorter than the RPE delta {delta} m")
    else:
        raise InputError(f"unknown RPE unit {unit!r}; use frames or m")
    inv = np.linalg.inv
    Q = inv(ref.poses[i]) @ ref.poses[j]
    P = inv(est.poses[i]) @ est.poses[j]
    E = inv(Q) @ P
    t_err = np.linalg.norm(E[:, :3, 3], axis=1)
    r_err = np.degrees(np.arccos(np.clip((np.trace(E[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)))
    return {"delta": delta, "unit": unit, "translation": error_stats(t_err), "rotation": error_stats(r_err, "_deg")}


def registration_errors(T_est: np.ndarray, T_true: np.ndarray) -> dict[str, float]:
    """err_r (deg, acos((trace(R R*^-1) - 1) / 2)), err_t (|t - t*|) and relative scale error."""
    e = tf.transform_errors(T_est, T_true)
    return {"err_r_deg": e["rotation_error_deg"], "err_t": e["translation_error"], "scale_error": e["scale_error"]}


def repeated_runs(reference: Trajectory, runs: list[Trajectory], align: str = "se3", max_dt: float = 0.01,
                  grid_dt: float | None = None) -> dict:
    """Accuracy per run, trueness (error of the mean of the runs) and repeatability (best vs worst spread).

    Each run is aligned to the reference on its own, then all runs are interpolated at the first run's
    stamps (those every run covers within its own sample spacing) so that their positions can be averaged.
    """
    if len(runs) < 2:
        raise InputError("trueness and repeatability need at least 2 runs")
    results = [ate(reference, r, align=align, assoc="time", max_dt=max_dt) for r in runs]
    aligned = [r.transformed(res.alignment) for r, res in zip(runs, results)]
    lo = max(a.timestamps[0] for a in aligned)
    hi = min(a.timestamps[-1] for a in aligned)
    # evaluate where the runs really have estimates: the first run's stamps inside the common span
    stamps = aligned[0].timestamps[(aligned[0].timestamps >= lo) & (aligned[0].timestamps <= hi)]
    if grid_dt:
        stamps = stamps[np.unique(np.floor((stamps - stamps[0]) / grid_dt), return_index=True)[1]]
    if len(stamps) < 3:
        raise AssociationError("the runs share no common time span")
    # interpolate a run only across its ordinary sample spacing, never across a gap in it
    gaps = [max(1.5 * float(np.median(np.diff(a.timestamps))) if len(a) > 1 else 0.0, max_dt) for a in aligned]
    pos = []
    mask = np.ones(len(stamps), bool)
    for a, gap in zip(aligned, gaps):
        poses, inside = interpolate_poses(a, stamps, max_gap=gap)
        full = np.full((len(stamps), 3), np.nan)
        full[inside] = poses[:, :3, 3]
        pos.append(full)
        mask &= inside
    gt_poses, covered = interpolate_poses(reference, stamps, max_gap=max(max_dt, 1.5 * float(np.median(np.diff(
        reference.timestamps)))))
    mask &= covered
    pos = np.array(pos)[:, mask]
    gt_poses = gt_poses[mask[covered]]
    gt = gt_poses[:, :3, 3]
    per_run_err = np.linalg.norm(pos - gt[None], axis=2)  # runs x stamps
    trueness = np.linalg.norm(pos.mean(axis=0) - gt, axis=1)
    spread = per_run_err.max(axis=0) - per_run_err.min(axis=0)
    run_rmse = [r.rmse_m for r in results]
    return jsonable({
        "runs": len(runs),
        "common_stamps": int(mask.sum()),
        "accuracy": [r.translation for r in results],
        "trueness": error_stats(trueness),
        "repeatability": error_stats(spread),
        "best_run_rmse_m": float(min(run_rmse)),
        "worst_run_rmse_m": float(max(run_rmse)),
        "repeatability_best_worst_m": float(max(run_rmse) - min(run_rmse)),
        # the panoramic-camera thesis's Tables 5.2-5.3: per sample the largest, mean and smallest error over the
        # runs, each averaged over the samples (its Table 5.4's mean repeatability is max - min)
        "per_sample": {"max_m": float(per_run_err.max(axis=0).mean()), "mean_m": float(per_run_err.mean()),
                       "min_m": float(per_run_err.min(axis=0).mean())},
    })


SPLINE_CHUNK_BYTES = 64 << 20  # working memory of one spline-distance block


def spline_distance(reference: Trajectory, estimate: Trajectory, window_s: float = 1.0, samples_per_s: float = 200.0,
                    offset: float = 0.0) -> dict:
    """Distance of each estimate position to a cubic spline through the reference, for unsynchronised
    systems. The search is limited to +- ``window_s`` around the estimate's own stamp so that a loop in
    the path cannot match the wrong pass; estimates outside the reference span are ignored."""
    reference.check_monotonic()
    ref = reference.without_duplicate_stamps()
    if len(ref) < 4:
        raise InputError("a spline needs at least 4 reference poses")
    spline = CubicSpline(ref.timestamps, ref.positions, axis=0)
    step = 1.0 / samples_per_s
    dense_t = np.arange(ref.timestamps[0], ref.timestamps[-1] + step / 2, step)
    dense = spline(dense_t)
    t = estimate.timestamps + offset
    inside = (t >= ref.timestamps[0] - window_s) & (t <= ref.timestamps[-1] + window_s)
    if not inside.any():
        raise AssociationError("no estimate pose lies within the reference time span")
    t, xyz = t[inside], estimate.positions[inside]
    w = int(np.ceil(2 * window_s / step)) + 1
    start = np.clip(np.searchsorted(dense_t, t - window_s), 0, max(len(dense_t) - w, 0))
    # chunked: one (poses x window x 3) block for 1e6 poses would be 9 GB; this bounds it to ~chunk_bytes
    chunk = max(1, SPLINE_CHUNK_BYTES // (w * 3 * 8 * 3))
    best = np.empty(len(t))
    offsets = np.arange(w)[None, :]
    for i in range(0, len(t), chunk):
        idx = np.minimum(start[i:i + chunk, None] + offsets, len(dense_t) - 1)
        diff = dense[idx] - xyz[i:i + chunk, None, :]
        best[i:i + chunk] = np.sqrt(np.einsum("nwk,nwk->nw", diff, diff).min(axis=1))
    return jsonable({"distance": error_stats(best), "evaluated": int(len(best)), "ignored": int((~inside).sum()),
                      "window_s": window_s})
