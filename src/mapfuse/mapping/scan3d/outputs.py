"""The results folder of `mapfuse map` for 3D scan sequences (the same set as the 2D path)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mapfuse.core.trajectory import Trajectory
from mapfuse.io.clouds import write_cloud
from mapfuse.io.trajectories import write_trajectory
from mapfuse.mapping.metrics import loop_counts, time_stats, write_json, write_metrics_and_config
from mapfuse.mapping.posegraph import write_g2o
from mapfuse.mapping.scan3d.mapper import Mapping3DResult, map_cloud_3d


def metrics_3d(result: Mapping3DResult) -> dict:
    odo, loops, opt = result.odometry, result.loops, result.optimization
    return {
        "scans": len(result.stamps),
        "keyframes": int(len(odo.keyframes)),
        "time_per_scan": time_stats(odo.times_s),
        "time_s": result.timings_s,
        "loops": {**loop_counts(loops),
                  "by_scan_context": int(sum(c.source == "scan_context" for c in loops)),
                  "by_proximity": int(sum(c.source == "proximity" for c in loops))},
        "optimisation": opt.summary() if opt is not None else None,
        "events": odo.events,
        "tracking_lost": odo.lost_spans,  # [first, last] scan of each run the motion could not be followed
        "skipped_scans": result.skipped,
        "max_local_map_points": odo.max_map_points,
        "voxel_size": odo.voxel_size,
        "max_range": odo.max_range,
    }


def write_results_3d(outdir: Path, result: Mapping3DResult, config: dict, map_voxel: float,
                     map_format: str = "ply", extra_metrics: dict | None = None) -> dict:
    outdir.mkdir(parents=True, exist_ok=True)
    traj = Trajectory(result.stamps, result.poses)
    write_trajectory(outdir / "trajectory.tum", traj, "tum")
    write_trajectory(outdir / "trajectory.kitti", traj, "kitti")
    write_trajectory(outdir / "trajectory_odometry.tum", Trajectory(result.stamps, result.odometry_poses), "tum")
    cloud = map_cloud_3d(result, map_voxel)
    write_cloud(outdir / f"map.{map_format}", cloud)
    write_g2o(outdir / "posegraph.g2o", result.graph)
    write_json(outdir / "loops.json", {"loops": [c.to_dict() for c in result.loops]})
    metrics = write_metrics_and_config(outdir, metrics_3d(result), extra_metrics, config)
    report_3d(outdir, result, cloud.points, metrics)
    return metrics


def report_3d(outdir: Path, result: Mapping3DResult, map_points: np.ndarray, metrics: dict) -> None:
    from mapfuse.eval.report import _thin, html_page, plt

    odo, opt = result.odometry_poses[:, :3, 3], result.poses[:, :3, 3]
    # the two axes the trajectory spreads over most (top view for a ground robot, any sensor otherwise)
    a, b = np.sort(np.argsort(np.ptp(np.vstack([odo, map_points]), axis=0))[-2:])
    fig, ax = plt.subplots(figsize=(7, 6))
    ax.plot(odo[:, a], odo[:, b], "-o", ms=2, lw=1, label="odometry only")
    ax.plot(opt[:, a], opt[:, b], "-o", ms=2, lw=1, label="after loop closure")
    for c in result.loops:
        if c.accepted:
            p, q = opt[c.candidate], opt[c.query]
            ax.plot([p[a], q[a]], [p[b], q[b]], "r-", lw=0.7)
    ax.set_aspect("equal")
    ax.set_xlabel("xyz"[a])
    ax.set_ylabel("xyz"[b])
    ax.legend()
    ax.set_title("trajectory before / after loop closure (red: loops)")
    fig.tight_layout()
    fig.savefig(outdir / "trajectory.png", dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(8, 7))
    p = _thin(map_points, 200000)
    ax.scatter(p[:, a], p[:, b], s=0.05, c=p[:, 3 - a - b], cmap="viridis")
    ax.plot(opt[:, a], opt[:, b], "r-", lw=1)
    ax.set_aspect("equal")
    ax.set_title("map (view along " + "xyz"[3 - a - b] + ")")
    fig.tight_layout()
    fig.savefig(outdir / "map_top_view.png", dpi=130)
    plt.close(fig)
    tables = {"summary": {k: v for k, v in metrics.items() if not isinstance(v, (dict, list))},
              "time per scan [ms]": metrics["time_per_scan"], "loops": metrics["loops"], "events": metrics["events"]}
    if metrics.get("optimisation"):
        tables["optimisation"] = metrics["optimisation"]
    for key in ("ate", "ate_odometry"):
        if metrics.get(key):
            tables[key] = {k: v for k, v in metrics[key].items() if not isinstance(v, (dict, list))}
    html_page(outdir / "report.html", "mapfuse map report (3D)", tables, ["trajectory.png", "map_top_view.png"])


def localization_metrics_3d(res) -> dict:
    """metrics.json of `mapfuse localize` on 3D scans (a Localization3DResult)."""
    fit = res.fitness[res.localised] if res.localised.any() else np.zeros(1)
    return {
        "scans": len(res.poses),
        "localised": int(res.localised.sum()),
        "time_per_scan": time_stats(res.times_s),
        "events": res.events,
        "fitness": {"median": float(np.median(fit)), "min": float(fit.min())},
        "initial_search": res.initial,
        "relocalisations": res.relocalisations,
        "skipped_scans": res.skipped,
        "voxel_size": res.voxel_size,
        "max_range": res.max_range,
        "map_points_prepared": res.map_points,
    }


def write_localization_3d(outdir: Path, res, stamps: np.ndarray, map_points: np.ndarray, config: dict,
                          extra_metrics: dict | None = None) -> dict:
    outdir.mkdir(parents=True, exist_ok=True)
    traj = Trajectory(np.asarray(stamps, float), res.poses)
    write_trajectory(outdir / "trajectory.tum", traj, "tum")
    write_trajectory(outdir / "trajectory.kitti", traj, "kitti")
    metrics = write_metrics_and_config(outdir, localization_metrics_3d(res), extra_metrics, config)
    _localization_report(outdir, res, map_points, metrics)
    return metrics


def _localization_report(outdir: Path, res, map_points: np.ndarray, metrics: dict) -> None:
    from mapfuse.eval.report import _thin, html_page, plt

    pos = res.poses[:, :3, 3]
    p = _thin(map_points, 200000)
    a, b = np.sort(np.argsort(np.ptp(p, axis=0))[-2:])  # the map's two widest axes: a top view for a ground map
    fig, ax = plt.subplots(figsize=(8, 7))
    ax.scatter(p[:, a], p[:, b], s=0.05, c=p[:, 3 - a - b], cmap="viridis")
    ax.plot(pos[:, a], pos[:, b], "r-", lw=1, label="localised trajectory")
    bridged = ~res.localised
    if bridged.any():
        ax.plot(pos[bridged, a], pos[bridged, b], "kx", ms=6, label="bridged by the prediction")
    ax.set_aspect("equal")
    ax.set_xlabel("xyz"[a])
    ax.set_ylabel("xyz"[b])
    ax.legend()
    ax.set_title("trajectory in the prior map (view along " + "xyz"[3 - a - b] + ")")
    fig.tight_layout()
    fig.savefig(outdir / "localization.png", dpi=130)
    plt.close(fig)
    tables = {"summary": {k: v for k, v in metrics.items() if not isinstance(v, (dict, list))},
              "time per scan [ms]": metrics["time_per_scan"], "events": metrics["events"],
              "first pose": {k: v for k, v in (metrics["initial_search"] or {}).items()
                             if not isinstance(v, (dict, list))}}
    if metrics.get("ate"):
        tables["ate"] = {k: v for k, v in metrics["ate"].items() if not isinstance(v, (dict, list))}
    html_page(outdir / "report.html", "mapfuse localize report (3D)", tables, ["localization.png"])
