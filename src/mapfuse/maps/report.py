"""report.html of an obstacle map: the levels side by side, each with the keyframe trajectory drawn
on it, and the metrics; one offline file (images embedded)."""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mapfuse.io.atomic import write_text  # noqa: E402
from mapfuse.maps.export import stitched_level  # noqa: E402
from mapfuse.maps.obstacles import ObstacleMap  # noqa: E402


def level_figure(omap: ObstacleMap, level: int, traj_xy: np.ndarray | None) -> bytes | None:
    """A level as people read it: obstacles in white on the map plane with metre axes, a legend and a title
    naming the altitude band (PNG bytes; None when the level is too large to stitch)."""
    stitched = stitched_level(omap, level)
    if stitched is None:
        return None
    occ, (ox, oy) = stitched
    res = 1.0 / omap.grid.resolution
    h, w = occ.shape
    lo, hi = omap.levels.level_range(level)
    fig, ax = plt.subplots(figsize=(4.2, 4.2))
    from matplotlib.patches import Patch

    ax.imshow(np.flipud(occ), cmap="gray", vmin=0, vmax=1, extent=(ox, ox + w * res, oy, oy + h * res),
              interpolation="nearest")
    handles = [Patch(facecolor="white", edgecolor="0.5", label="obstacle"),
               Patch(facecolor="black", edgecolor="0.5", label="free / unseen")]
    if traj_xy is not None and len(traj_xy):
        handles += ax.plot(traj_xy[:, 0], traj_xy[:, 1], "-", color="tab:green", lw=1.2, label="trajectory")
        handles += ax.plot(traj_xy[:, 0], traj_xy[:, 1], "o", color="tab:blue", ms=2.5, label="keyframes")
    ax.legend(handles=handles, loc="upper right", fontsize=7, framealpha=0.8)
    # zoom on what is there (obstacles and path) rather than on whole tiles
    rows, cols = np.nonzero(occ)
    xs = list(ox + (cols + 0.5) * res) if len(cols) else []
    ys = list(oy + (rows + 0.5) * res) if len(rows) else []
    if traj_xy is not None:
        xs += list(traj_xy[:, 0])
        ys += list(traj_xy[:, 1])
    if xs:
        margin = 1.0 + 0.05 * max(np.ptp(xs), np.ptp(ys))
        ax.set_xlim(min(xs) - margin, max(xs) + margin)
        ax.set_ylim(min(ys) - margin, max(ys) + margin)
    ax.set_title(f"level {level}: altitude [{lo:g}, {hi:g}) m, {res:g} m per pixel", fontsize=9)
    ax.set_xlabel("X [m]", fontsize=8)
    ax.set_ylabel("Y [m]", fontsize=8)
    ax.tick_params(labelsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()


_UNITS = {"ms": "ms", "m": "m", "s": "s", "mb": "MB", "deg": "deg", "px": "px", "kb": "kB"}


def readable_metrics(metrics: dict, prefix: str = "") -> list[tuple[str, str]]:
    """(name, value) rows for people: nested keys joined, underscores as spaces, a unit suffix as [unit]."""
    rows = []
    for key, value in metrics.items():
        words = str(key).split("_")
        unit = _UNITS.get(words[-1].lower()) if len(words) > 1 else None
        name = " ".join(words[:-1] if unit else words)
        label = f"{prefix} / {name}" if prefix else name.capitalize()
        if unit:
            label += f" [{unit}]"
        if isinstance(value, dict):
            rows += readable_metrics(value, label)
        elif isinstance(value, float):
            rows.append((label, f"{value:.4g}"))
        elif isinstance(value, list) and len(value) > 8:
            rows.append((label, f"{len(value)} values"))
        else:
            rows.append((label, str(value)))
    return rows


def write_report(path: Path, omap: ObstacleMap, metrics: dict, trajectory_world: np.ndarray | None,
                 figures: dict[int, bytes] | None = None) -> None:
    """``figures``: the levels' figures when already drawn (level -> PNG bytes); drawn here otherwise."""
    traj = None
    if trajectory_world is not None and len(trajectory_world):
        traj = omap.to_map(trajectory_world)[:, :2]
    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>mapfuse obstacle levels</title>",
             "<style>body{font-family:sans-serif;margin:2em}.levels{display:flex;flex-wrap:wrap;gap:8px}"
             "figure{margin:0}pre{background:#f6f6f6;padding:1em;font-size:12px}td{padding:1px 12px 1px 0;font-size:13px}"
             "tr:nth-child(even){background:#f6f6f6}</style></head><body>",
             "<h1>Obstacle level maps</h1>",
             f"<p>{metrics['keyframes']['mapped']} keyframes mapped, {metrics['polygons']} obstacle polygons on "
             f"{metrics['levels']['count']} levels (spacing {metrics['levels']['spacing']:g} m), "
             f"{metrics['tiles']['level_tiles']} level tiles of {omap.grid.size} px at "
             f"{omap.grid.resolution:g} px/m. White: obstacles; green: trajectory.</p><div class='levels'>"]
    for k in omap.level_numbers():
        png = figures.get(k) if figures is not None else level_figure(omap, k, traj)
        if png is None:
            parts.append(f"<figure><figcaption>level {k}: too large to draw, see its tiles</figcaption></figure>")
        else:
            data = base64.b64encode(png).decode()
            parts.append(f"<figure><img alt='level {k}' src='data:image/png;base64,{data}'></figure>")
    parts.append("</div><h2>Metrics</h2><table>")
    parts += [f"<tr><td>{html.escape(name)}</td><td>{html.escape(value)}</td></tr>"
              for name, value in readable_metrics(metrics) if not name.startswith("Outputs")]
    parts.append("</table><details><summary>metrics.json</summary><pre>" +
                 html.escape(json.dumps(metrics, indent=2, default=str)) + "</pre></details>")
    parts.append("</body></html>\n")
    write_text(path, "".join(parts))
