"""Headless figures (matplotlib Agg) and a self-contained offline HTML report."""

from __future__ import annotations

import html
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

MAX_PLOT_POINTS = 60000


def _thin(points: np.ndarray, n: int = MAX_PLOT_POINTS, seed: int = 0) -> np.ndarray:
    if len(points) <= n:
        return points
    return points[np.random.default_rng(seed).choice(len(points), n, replace=False)]


def top_view(path: Path, reference: np.ndarray, moving: np.ndarray, title: str, origin: np.ndarray) -> None:
    fig, ax = plt.subplots(figsize=(7, 6))
    r, m = _thin(reference) - origin, _thin(moving) - origin
    ax.scatter(r[:, 0], r[:, 1], s=0.3, c="tab:blue", alpha=0.4, label="reference map")
    ax.scatter(m[:, 0], m[:, 1], s=0.6, c="tab:red", alpha=0.6, label="moving map")
    ax.set_aspect("equal")
    ax.set_xlabel(f"x - {origin[0]:.1f}")
    ax.set_ylabel(f"y - {origin[1]:.1f}")
    ax.set_title(title)
    ax.legend(loc="upper right", markerscale=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def trajectories_plot(path: Path, series: dict[str, np.ndarray], origin: np.ndarray, title: str) -> None:
    fig, ax = plt.subplots(figsize=(7, 6))
    for name, xyz in series.items():
        xyz = xyz - origin
        ax.plot(xyz[:, 0], xyz[:, 1], label=name, lw=1.5)
    ax.set_aspect("equal")
    ax.set_xlabel(f"x - {origin[0]:.1f}")
    ax.set_ylabel(f"y - {origin[1]:.1f}")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def html_page(path: Path, title: str, tables: dict[str, dict], images: list[str]) -> None:
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
             "<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}"
             "td,th{border:1px solid #ccc;padding:4px 8px}img{max-width:48%;margin:1%}</style></head><body>",
             f"<h1>{html.escape(title)}</h1>"]
    for name, table in tables.items():
        parts.append(f"<h2>{html.escape(name)}</h2><table>")
        for k, v in table.items():
            val = json.dumps(v) if not isinstance(v, str) else v
            parts.append(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(val)}</td></tr>")
        parts.append("</table>")
    for img in images:
        parts.append(f"<img src='{html.escape(img)}' alt='{html.escape(img)}'>")
    parts.append("</body></html>")
    path.write_text("\n".join(parts))


def georef_report(outdir: Path, result, reference, moving, ground_truth=None) -> None:
    origin = np.floor(reference.points.mean(axis=0))
    before = moving.transformed(result.T_initial).points
    top_view(outdir / "top_view_before.png", reference.points, before, "before: moving map at the initial guess", origin)
    top_view(outdir / "top_view_after.png", reference.points, result.moving_georeferenced.points,
             "after: moving map geo-referenced", origin)
    series = {}
    if ground_truth is not None:
        series["ground truth"] = ground_truth.positions
    series["uncorrected"] = result.trajectory_uncorrected.positions
    series["corrected"] = result.trajectory.positions
    trajectories_plot(outdir / "trajectories.png", series, origin, "moving robot trajectory")
    tables = {"registration": {k: v for k, v in result.metrics["registration"].items() if k != "covariance"},
              "time per stage [s]": result.metrics["time_per_stage_s"]}
    if "trajectory" in result.metrics:
        t = result.metrics["trajectory"]
        tables["trajectory error [m]"] = {
            f"{k} ({phase})": t[phase][k] for phase in ("uncorrected", "corrected")
            for k in ("mae_m", "rmse_m", "mae_horizontal_m", "rmse_horizontal_m", "matched_poses")}
        tables["trajectory error [m]"]["improvement (rmse ratio)"] = t["improvement"]
    tables["T_reference_moving"] = {"matrix": result.metrics["T_reference_moving"], "scale": result.metrics["scale"]}
    html_page(outdir / "report.html", "mapfuse georef report", tables,
              ["top_view_before.png", "top_view_after.png", "trajectories.png"])
