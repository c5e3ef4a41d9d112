"""The VO results folder: trajectory.tum/.kitti (every posed frame), keyframes.tum, map.ply (sparse points
with grey level and observation count), metrics.json, config.json and report.html, written as one output set
(mapfuse.io.outputs.OutputSet: manifest, stale-folder sweep, --overwrite rules), or into a folder of a
larger set (georef's and the demo's OUTPUT/vo)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mapfuse.registration.result import jsonable
from mapfuse.vo.tracker import VOResult


def write_map_ply(path: Path, result: VOResult) -> None:
    from plyfile import PlyData, PlyElement

    cloud = result.map
    arr = np.empty(len(cloud), dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("red", "u1"), ("green", "u1"),
                                      ("blue", "u1"), ("observations", "u2")])
    arr["x"], arr["y"], arr["z"] = cloud.points.T
    rgb = np.clip(np.round((cloud.colors if cloud.colors is not None else np.ones((len(cloud), 3))) * 255), 0, 255)
    arr["red"], arr["green"], arr["blue"] = rgb.astype(np.uint8).T
    arr["observations"] = np.clip(cloud.labels if cloud.labels is not None else 0, 0, 65535)
    PlyData([PlyElement.describe(arr, "vertex")]).write(str(path))


def _plots(tmp: Path, result: VOResult) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = result.trajectory.positions
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.plot(p[:, 0], p[:, 2], lw=1.5, label="camera (x, z)")
    k = result.keyframes.positions
    ax.plot(k[:, 0], k[:, 2], "o", ms=3, label="keyframes")
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("z (forward of the first camera)")
    ax.legend()
    ax.set_title("trajectory, top view")
    fig.tight_layout()
    fig.savefig(tmp / "trajectory.png", dpi=100)
    plt.close(fig)
    fr = result.frames
    fig, ax = plt.subplots(figsize=(7, 3.5))
    idx = [f.index for f in fr]
    ax.plot(idx, [f.tracked_features for f in fr], label="tracked features")
    ax.plot(idx, [f.map_matches for f in fr], label="map matches (PnP inliers)")
    kf = [f.index for f in fr if f.keyframe]
    ax.plot(kf, [fr[i].map_matches for i in kf], "k|", ms=10, label="keyframe")
    ax.set_xlabel("frame")
    ax.legend()
    fig.tight_layout()
    fig.savefig(tmp / "features.png", dpi=100)
    plt.close(fig)
    return ["trajectory.png", "features.png"]


def write_vo_files(result: VOResult, folder: str | Path, config: dict, extra_metrics: dict | None = None) -> list[Path]:
    """The VO files written straight into ``folder`` (a temporary folder of an output set)."""
    from mapfuse.eval.report import html_page
    from mapfuse.io import write_trajectory

    tmp = Path(folder)
    tmp.mkdir(parents=True, exist_ok=True)
    write_trajectory(tmp / "trajectory.tum", result.trajectory, "tum")
    write_trajectory(tmp / "trajectory.kitti", result.trajectory, "kitti")
    write_trajectory(tmp / "keyframes.tum", result.keyframes, "tum")
    if getattr(result, "trajectory_vo", None) is not None:  # corner recovery: the uncorrected VO too
        write_trajectory(tmp / "trajectory_vo.tum", result.trajectory_vo, "tum")
    write_map_ply(tmp / "map.ply", result)
    metrics = {**result.metrics(), **(extra_metrics or {})}
    (tmp / "metrics.json").write_text(json.dumps(jsonable(metrics), indent=2))
    (tmp / "config.json").write_text(json.dumps(jsonable(config), indent=2))
    images = _plots(tmp, result)
    reproj = [f.reprojection_px for f in result.frames if np.isfinite(f.reprojection_px)]
    summary = {"frames": metrics["frames"], "posed frames": metrics["posed_frames"],
               "keyframes": metrics["keyframes"], "map points": metrics["map_points"],
               "median reprojection error [px]": float(np.median(reproj)) if reproj else None,
               "mean time per frame [s]": metrics["mean_time_per_frame_s"], "events": metrics["events"]}
    tables = {"summary": summary}
    if "corner_recovery" in metrics:
        tables["corner recovery"] = {"flagged frames": metrics["corner_recovery"]["flagged_frames"]}
    html_page(tmp / "report.html", "mapfuse vo report", tables, images)
    return sorted(tmp.iterdir())


def write_vo_outputs(result: VOResult, outdir: str | Path, config: dict, extra_metrics: dict | None = None,
                     overwrite: bool = True, inputs=()) -> list[Path]:
    """The VO results as a whole output set replacing ``outdir`` in one step (``overwrite`` False: an
    earlier run there is refused); returns the files, manifest included."""
    from mapfuse.io.outputs import MANIFEST, OutputSet

    outdir = Path(outdir)
    with OutputSet(outdir, inputs=inputs, overwrite=overwrite) as tmp:
        names = [p.name for p in write_vo_files(result, tmp, config, extra_metrics)]
    return [outdir / n for n in sorted(names + [MANIFEST])]
