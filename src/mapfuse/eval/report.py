"""Headless figures (matplotlib Agg) and a self-contained offline HTML report.

The page opens with the verdict (trusted or not, and why), the improvement and the corrected RMSE; every
number is rounded and carries its unit; matrices are tables. Trajectory figures keep a readable aspect
(a long, narrow path is not squeezed into a strip), put the legend outside the axes, draw the ground truth
dashed on top so the corrected line cannot hide it, and add the position error over time (uncorrected vs
corrected) and per-axis errors, as evo's plots do.
"""

from __future__ import annotations

import html
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

MAX_PLOT_POINTS = 60000
MAX_ASPECT = 2.5  # a top view wider (or taller) than this is drawn with unequal axes, and says so
_SHORT_UNITS = {"metre": "m", "meter": "m", "US survey foot": "US ft", "foot": "ft"}
_UNITS = (("_deg", "deg"), ("_px", "px"), ("_m", "m"), ("_s", "s"))


def _thin(points: np.ndarray, n: int = MAX_PLOT_POINTS, seed: int = 0) -> np.ndarray:
    if len(points) <= n:
        return points
    return points[np.random.default_rng(seed).choice(len(points), n, replace=False)]


def _set_top_view_aspect(ax, xy: np.ndarray) -> str:
    """Equal axes unless the extent is too elongated to read; returns a note for the title when unequal."""
    span = np.ptp(xy, axis=0) + 1e-9
    ratio = float(max(span) / min(span))
    if ratio <= MAX_ASPECT:
        ax.set_aspect("equal", adjustable="datalim")
        return ""
    return f" (axes not to scale: {ratio:.0f}:1 extent)"


def ground_axes(xyz: np.ndarray) -> tuple[int, int]:
    """The two axes a top view should show: those of the largest extent, in axis order (x-y for geo and
    world frames, x-z for a KITTI camera frame, where y is the small height axis)."""
    span = np.ptp(np.asarray(xyz)[:, :3], axis=0)
    a, b = sorted(np.argsort(span)[-2:].tolist())
    return a, b


def offset_label(axis: str, origin: float, unit: str) -> str:
    """``x [m]`` or ``x - 512,031 [m]`` (coordinates drawn relative to a rounded origin)."""
    return f"{axis} [{unit}]" if origin == 0 else f"{axis} - {origin:,.0f} [{unit}]"


def top_view(path: Path, reference: np.ndarray, moving: np.ndarray, title: str, origin: np.ndarray,
             unit: str = "m") -> None:
    fig, ax = plt.subplots(figsize=(8, 6))
    r, m = _thin(reference) - origin, _thin(moving) - origin
    ax.scatter(r[:, 0], r[:, 1], s=0.3, c="tab:blue", alpha=0.4, label="reference map", rasterized=True)
    ax.scatter(m[:, 0], m[:, 1], s=0.6, c="tab:red", alpha=0.6, label="moving map", rasterized=True)
    note = _set_top_view_aspect(ax, np.vstack([r[:, :2], m[:, :2]]))
    ax.set_xlabel(offset_label("x", origin[0], unit))
    ax.set_ylabel(offset_label("y", origin[1], unit))
    ax.set_title(title + note)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), markerscale=10, frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def trajectories_plot(path: Path, series: dict[str, np.ndarray], origin: np.ndarray, title: str,
                      errors: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
                      axis_errors: tuple[np.ndarray, np.ndarray] | None = None, unit: str = "m") -> None:
    """Top view; with ``errors`` ({name: (t, |e|)}) the error over time, with ``axis_errors`` (t, (N, 3)) the
    per-axis error of the corrected trajectory."""
    rows = 1 + (errors is not None) + (axis_errors is not None)
    fig = plt.figure(figsize=(9, 4.5 + 2.6 * (rows - 1)))
    grid = fig.add_gridspec(rows, 1, height_ratios=[2.2] + [1] * (rows - 1))
    ax = fig.add_subplot(grid[0])
    styles = {"ground truth": dict(color="black", lw=1.2, ls="--", zorder=5),
              "uncorrected": dict(color="tab:orange", lw=1.5, zorder=3),
              "corrected": dict(color="tab:green", lw=2.5, alpha=0.8, zorder=4)}
    allxy = []
    for name, xyz in series.items():
        xyz = xyz - origin
        allxy.append(xyz[:, :2])
        ax.plot(xyz[:, 0], xyz[:, 1], label=name, **styles.get(name, {}))
    note = _set_top_view_aspect(ax, np.vstack(allxy))
    ax.set_xlabel(offset_label("x", origin[0], unit))
    ax.set_ylabel(offset_label("y", origin[1], unit))
    ax.set_title(title + note)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    row = 1
    if errors is not None:
        ax_e = fig.add_subplot(grid[row])
        for name, (t, e) in errors.items():
            ax_e.plot(t - t[0], e, label=name, **{k: v for k, v in styles.get(name, {}).items() if k != "zorder"})
        ax_e.set_ylabel("position error [m]")
        ax_e.set_xlabel("time [s]")
        ax_e.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
        ax_e.grid(alpha=0.3)
        row += 1
    if axis_errors is not None:
        ax_a = fig.add_subplot(grid[row])
        t, e = axis_errors
        for k, (name, color) in enumerate((("x", "tab:red"), ("y", "tab:green"), ("z", "tab:blue"))):
            ax_a.plot(t - t[0], e[:, k], color=color, lw=1, label=f"corrected {name}")
        ax_a.axhline(0, color="grey", lw=0.5)
        ax_a.set_ylabel("error per axis [m]")
        ax_a.set_xlabel("time [s]")
        ax_a.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
        ax_a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------- HTML
def fmt_value(key: str, value) -> str:
    """A number rounded to 4 significant digits with the unit its key names (``rmse_m`` -> ``0.08337 m``)."""
    base = str(key).split(" (")[0]
    unit = next((u for suffix, u in _UNITS if base.endswith(suffix)), "")
    if isinstance(value, bool) or value is None:
        return "-" if value is None else ("yes" if value else "no")
    if isinstance(value, (int, np.integer)):
        return f"{value:,}" + (f" {unit}" if unit else "")
    if isinstance(value, (float, np.floating)):
        if not math.isfinite(value):
            return str(value)
        text = f"{value:.4g}" if abs(value) < 1e5 else f"{value:,.1f}"
        return text + (f" {unit}" if unit else "")
    if isinstance(value, (list, tuple, np.ndarray)):
        arr = np.asarray(value, dtype=object)
        if arr.ndim == 2:
            return matrix_html(np.asarray(value, float))
        return ", ".join(fmt_value(key, v) for v in value)
    if isinstance(value, dict):  # e.g. the values the pipeline derived: each rounded by its own key's unit
        return "; ".join(f"{html.escape(str(k))}: {fmt_value(k, v)}" for k, v in value.items())
    return html.escape(str(value))


def matrix_html(M: np.ndarray) -> str:
    rows = "".join("<tr>" + "".join(f"<td class='num'>{v:.6f}</td>" for v in row) + "</tr>" for row in M)
    return f"<table class='matrix'>{rows}</table>"


_STYLE = ("body{font-family:sans-serif;margin:2em;max-width:1100px}table{border-collapse:collapse;margin-bottom:1em}"
          "td,th{border:1px solid #ccc;padding:4px 8px;text-align:left}td.num{text-align:right;font-family:monospace}"
          "table.matrix td{border:none;padding:1px 6px}.verdict{padding:1em;border-radius:6px;margin-bottom:1.5em}"
          ".ok{background:#e6f4ea;border:1px solid #34a853}.bad{background:#fce8e6;border:1px solid #d93025}"
          ".headline{font-size:1.3em;margin:0.3em 0}img{max-width:100%;margin:1em 0;display:block}")


def html_page(path: Path, title: str, tables: dict[str, dict], images: list[str],
              verdict: tuple[bool, str, list[str]] | None = None, headline: list[str] | None = None) -> None:
    """``verdict``: (trusted, reason, headline lines) shown first; ``headline``: lines shown first without one."""
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
             f"<style>{_STYLE}</style></head><body>", f"<h1>{html.escape(title)}</h1>"]
    if verdict is not None:
        trusted, reason, lines = verdict
        parts.append(f"<div class='verdict {'ok' if trusted else 'bad'}'><div class='headline'><b>"
                     f"{'Trusted' if trusted else 'NOT trusted'}</b>: {html.escape(reason)}</div>")
        parts += [f"<div class='headline'>{html.escape(ln)}</div>" for ln in lines]
        parts.append("</div>")
    elif headline:
        parts.append("<div class='verdict ok'>" + "".join(f"<div class='headline'>{html.escape(ln)}</div>"
                                                          for ln in headline) + "</div>")
    for name, table in tables.items():
        parts.append(f"<h2>{html.escape(name)}</h2><table>")
        for k, v in table.items():
            parts.append(f"<tr><th>{html.escape(str(k))}</th><td class='num'>{fmt_value(str(k), v)}</td></tr>")
        parts.append("</table>")
    for img in images:
        parts.append(f"<img src='{html.escape(img)}' alt='{html.escape(img)}'>")
    parts.append("</body></html>")
    path.write_text("\n".join(parts))


def _trajectory_errors(ground_truth, trajectory, units_per_metre: float, max_dt: float):
    """(t, |e| [m], per-axis e [m]) of a trajectory against the ground truth interpolated at its stamps."""
    from mapfuse.eval.association import associate

    a = associate(ground_truth, trajectory, "interpolate", max_dt)
    d = (a.estimate.positions - a.reference.positions) / units_per_metre
    return a.estimate.timestamps, np.linalg.norm(d, axis=1), d


def georef_report(outdir: Path, result, reference, moving, ground_truth=None) -> None:
    origin = np.floor(reference.points.mean(axis=0))
    m = result.metrics
    # the maps are drawn in the reference's own units (US survey feet for some CRSs), the errors in metres
    unit = _SHORT_UNITS.get(m["crs"]["unit"], m["crs"]["unit"]) if "crs" in m else \
        ("m" if result.config.units_per_metre == 1 else "reference units")
    before = moving.transformed(result.T_initial).points
    top_view(outdir / "top_view_before.png", reference.points, before, "before: moving map at the initial guess" if getattr(result, "uncorrected_basis", "initial guess") ==
             "initial guess" else "before: moving map placed by its first pose", origin,
             unit)
    top_view(outdir / "top_view_after.png", reference.points, result.moving_georeferenced.points,
             "after: moving map geo-referenced", origin, unit)
    series = {"uncorrected": result.trajectory_uncorrected.positions, "corrected": result.trajectory.positions}
    errors = axis_errors = None
    if ground_truth is not None:
        series["ground truth"] = ground_truth.positions
        upm, dt = result.config.units_per_metre, result.config.max_dt
        tu, eu, _ = _trajectory_errors(ground_truth, result.trajectory_uncorrected, upm, dt)
        tc, ec, dc = _trajectory_errors(ground_truth, result.trajectory, upm, dt)
        errors = {"uncorrected": (tu, eu), "corrected": (tc, ec)}
        axis_errors = (tc, dc)
    trajectories_plot(outdir / "trajectories.png", series, origin, "moving robot trajectory (top view)", errors,
                      axis_errors, unit)
    reg = m["registration"]
    lines = [f"scale {m['scale']:.5g}, fitness {reg['fitness']:.3f}, inlier RMSE {reg['inlier_rmse']:.3g} m"]
    tables = {}
    if "trajectory" in m:
        t = m["trajectory"]
        lines.insert(0, f"corrected RMSE {t['corrected']['rmse_m']:.3g} m (uncorrected {t['uncorrected']['rmse_m']:.3g} m),"
                        f" improvement {t['improvement']:.1f}x")
        tables["trajectory error"] = {
            f"{k} ({phase})": t[phase][k] for phase in ("uncorrected", "corrected")
            for k in ("mae_m", "rmse_m", "mae_horizontal_m", "rmse_horizontal_m", "matched_poses")}
        tables["trajectory error"]["improvement (RMSE ratio)"] = t["improvement"]
    if "crs" in m:
        lines.append(f"CRS {m['crs']['name']} ({m['crs']['unit']}), from {m['crs']['source']}")
    shown = {"inlier_rmse": "inlier_rmse_m", "inlier_rmse_units": "inlier_rmse (reference units)"}
    tables["registration"] = {shown.get(k, k): v for k, v in reg.items() if k not in ("covariance", "covariance_order")}
    tables["time per stage"] = m["time_per_stage_s"]
    tables["T_reference_moving"] = {"matrix": m["T_reference_moving"], "scale": m["scale"]}
    trusted = bool(getattr(result.registration, "trustworthy", True))
    reason = str(getattr(result.registration, "reason", "")) or "registration checks passed"
    html_page(outdir / "report.html", "mapfuse georef report", tables,
              ["trajectories.png", "top_view_before.png", "top_view_after.png"], (trusted, reason, lines))
