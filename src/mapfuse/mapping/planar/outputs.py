"""The results folder of `mapfuse map`: trajectory, map, pose graph, loops, metrics, report, config."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mapfuse.core.cloud import PointCloud
from mapfuse.core.se2 import planar_to_se3
from mapfuse.core.trajectory import Trajectory
from mapfuse.io.clouds import write_cloud
from mapfuse.io.trajectories import write_trajectory
from mapfuse.mapping.metrics import loop_counts, time_stats, write_json, write_metrics_and_config
from mapfuse.mapping.posegraph import write_g2o


def _placed(result, members) -> np.ndarray:
    out = []
    for k in members:
        p = result.odometry.scan_points[k]
        x, y, a = result.poses[k]
        c, s = np.cos(a), np.sin(a)
        out.append(np.column_stack([c * p[:, 0] - s * p[:, 1] + x, s * p[:, 0] + c * p[:, 1] + y]))
    return np.vstack(out) if out else np.empty((0, 2))


def map_cloud_2d(result, voxel: float, chunk_keyframes: int = 500) -> PointCloud:
    """The keyframe scans placed by the final poses, voxelised (the mean per voxel, as voxel_grid), in the
    z = 0 plane. Built ``chunk_keyframes`` at a time with per-voxel sums, so the peak memory is the
    voxelised map plus one chunk, not every keyframe's points at once (Intel: 7,000 keyframes)."""
    kfs = np.asarray(result.odometry.keyframes)
    chunks = [kfs[i:i + chunk_keyframes] for i in range(0, len(kfs), chunk_keyframes)]
    if not chunks:
        return PointCloud(np.empty((0, 3)))
    lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
    for ch in chunks:  # the grid's corner as voxel_grid puts it: min - voxel / 2
        p = _placed(result, ch)
        if len(p):
            lo, hi = np.minimum(lo, p.min(axis=0)), np.maximum(hi, p.max(axis=0))
    if not np.all(np.isfinite(lo)):
        return PointCloud(np.empty((0, 3)))
    lo = lo - voxel / 2.0
    ny = int(np.floor((hi[1] - lo[1]) / voxel)) + 1
    keys, sums, counts = np.empty(0, np.int64), np.empty((0, 2)), np.empty(0)
    for ch in chunks:
        p = _placed(result, ch)
        ij = np.floor((p - lo) / voxel).astype(np.int64)
        k = np.concatenate([keys, ij[:, 0] * ny + ij[:, 1]])
        w = np.concatenate([counts, np.ones(len(p))])
        v = np.vstack([sums, p])
        keys, inv = np.unique(k, return_inverse=True)
        inv = inv.ravel()
        sums = np.column_stack([np.bincount(inv, weights=v[:, j], minlength=len(keys)) for j in range(2)])
        counts = np.bincount(inv, weights=w, minlength=len(keys))
    xy = sums / counts[:, None]
    return PointCloud(np.column_stack([xy, np.zeros(len(xy))]))


def metrics_2d(result, log_) -> dict:
    odo = result.odometry
    loops = result.loops
    opt = result.optimization
    return {
        "scans": len(result.stamps),
        "keyframes": int(len(odo.keyframes)),
        "time_per_scan": time_stats(odo.times_s),
        "time_s": result.timings_s,
        "loops": {**loop_counts(loops),
                  "refused_inconsistent": sum(c.reason.startswith("inconsistent") for c in loops),
                  "removed_after_optimisation": getattr(result, "loops_removed_after_optimisation", 0)},
        "map_quality": result.quality,
        "optimisation": opt.summary() if opt is not None else None,
        "events": {**odo.events, "corrupt_log_lines": len(log_.skipped_lines),
                   "stamp_backsteps": log_.stamp_backsteps},
        "laser": {"message": log_.kind, "beams": log_.beams,
                  "offset_from_robot": (None if log_.laser_offset is None
                                        else [round(float(v), 4) for v in np.median(log_.laser_offset, axis=0)])},
        "max_local_map_points": odo.max_map_points,
        "keyframe_scans_mb": odo.scan_points.nbytes / 2 ** 20 if hasattr(odo.scan_points, "nbytes") else None,
    }


def write_results_2d(outdir: Path, result, log_, config: dict, map_format: str = "ply",
                     extra_metrics: dict | None = None) -> dict:
    outdir.mkdir(parents=True, exist_ok=True)
    traj = Trajectory(result.stamps, planar_to_se3(result.poses))
    write_trajectory(outdir / "trajectory.tum", traj, "tum")
    write_trajectory(outdir / "trajectory.kitti", traj, "kitti")
    write_trajectory(outdir / "trajectory_odometry.tum", Trajectory(result.stamps, planar_to_se3(result.odometry_poses)),
                     "tum")
    cloud = map_cloud_2d(result, config.get("map_voxel", 0.05))
    write_cloud(outdir / f"map.{map_format}", cloud)
    write_g2o(outdir / "posegraph.g2o", result.graph)
    write_json(outdir / "loops.json", {"loops": [c.to_dict() for c in result.loops]})
    metrics = write_metrics_and_config(outdir, metrics_2d(result, log_), extra_metrics, config)
    report_2d(outdir, result, cloud, metrics)
    return metrics


def report_2d(outdir: Path, result, cloud: PointCloud, metrics: dict) -> None:
    from mapfuse.eval.report import _set_top_view_aspect, _thin, html_page, plt

    # poses and map are in the log's metric world frame; legends sit outside the axes so no path is hidden
    fig, ax = plt.subplots(figsize=(9, 6.5))
    ax.plot(result.odometry_poses[:, 0], result.odometry_poses[:, 1], lw=1, color="tab:orange", label="odometry only")
    ax.plot(result.poses[:, 0], result.poses[:, 1], lw=1.2, color="tab:blue", label="after loop closure")
    loops = [c for c in result.loops if c.accepted]
    for k, c in enumerate(loops):
        a, b = result.poses[c.candidate], result.poses[c.query]
        ax.plot([a[0], b[0]], [a[1], b[1]], "r-", lw=0.5, label=f"loop closures ({len(loops)})" if k == 0 else None)
    note = _set_top_view_aspect(ax, np.vstack([result.odometry_poses[:, :2], result.poses[:, :2]]))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("trajectory before / after loop closure" + note)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(outdir / "trajectory.png", dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(9, 7))
    p = _thin(cloud.points, 200000)
    ax.scatter(p[:, 0], p[:, 1], s=0.05, c="k", rasterized=True, label=f"map points ({len(cloud):,})")
    ax.plot(result.poses[:, 0], result.poses[:, 1], lw=0.8, color="tab:blue", alpha=0.7, label="trajectory")
    note = _set_top_view_aspect(ax, p[:, :2])
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("map (top view)" + note)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False, markerscale=40)
    fig.tight_layout()
    fig.savefig(outdir / "map_top_view.png", dpi=130)
    plt.close(fig)
    tables = {"summary": {k: v for k, v in metrics.items() if not isinstance(v, dict)},
              "time per scan [ms]": metrics["time_per_scan"], "loops": metrics["loops"],
              "events": metrics["events"]}
    if metrics.get("optimisation"):
        tables["optimisation"] = metrics["optimisation"]
    if metrics.get("map_quality"):
        tables["map quality (no ground truth)"] = {k: v for k, v in metrics["map_quality"].items()
                                                   if not isinstance(v, (dict, list))}
    if metrics.get("relations"):
        for name, r in metrics["relations"].items():
            tables[f"relations: {name}"] = {**r["translation"], **r["rotation"]}
    html_page(outdir / "report.html", "mapfuse map report", tables, ["trajectory.png", "map_top_view.png"],
              headline=_headline_2d(metrics))


def _headline_2d(metrics: dict) -> list[str]:
    """What a reader wants first: how much was mapped, how many loops held, and the error where measured."""
    loops = metrics["loops"]
    lines = [f"{metrics['scans']:,} scans, {metrics['keyframes']:,} keyframes; {loops['accepted']} of "
             f"{loops['candidates']} loop closures accepted"]
    if loops.get("refused_inconsistent") or loops.get("removed_after_optimisation"):
        lines[-1] += (f" ({loops.get('refused_inconsistent', 0)} refused as inconsistent with the graph, "
                      f"{loops.get('removed_after_optimisation', 0)} removed after the optimisation)")
    q = metrics.get("map_quality")
    if q:
        lines.append(q.get("warning") or (f"map quality: {100 * q['conflict_fraction']:.1f}% of the scan points lie "
                                          f"where other scans saw free space (worst stretch "
                                          f"{100 * q['worst_window_conflict_fraction']:.1f}%): consistent"))
    rel = metrics.get("relations") or {}
    best = rel.get("loop_closure") or rel.get("odometry_only")
    if best:
        line = (f"relation error {best['translation']['mean_m']:.3g} m, {best['rotation']['mean_deg']:.3g} deg mean "
                f"over {best['matched']:,} relations")
        if "loop_closure" in rel and "odometry_only" in rel:
            odo = rel["odometry_only"]
            line += (f" (odometry only: {odo['translation']['mean_m']:.3g} m, "
                     f"{odo['rotation']['mean_deg']:.3g} deg)")
        lines.append(line)
    ate = metrics.get("ate")
    if ate:
        lines.append(f"ATE RMSE {ate['ate']['rmse_m']:.3g} m over {ate['matched_poses']:,} poses")
    return lines
