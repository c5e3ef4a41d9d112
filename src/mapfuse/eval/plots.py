"""Evaluation figures, headless (Agg): top view coloured by error, error over time, box plot across runs."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def trajectory_error_plot(path: Path, reference_xyz: np.ndarray, estimate_xyz: np.ndarray, errors: np.ndarray,
                          title: str) -> None:
    """Top view on the two axes of largest extent (x-z for KITTI's camera frame), coloured by the error."""
    from mapfuse.eval.report import _set_top_view_aspect, ground_axes

    a, b = ground_axes(np.vstack([reference_xyz, estimate_xyz]))
    fig, ax = plt.subplots(figsize=(8, 6))
    ax.plot(reference_xyz[:, a], reference_xyz[:, b], "k--", lw=1, label="reference", zorder=3)
    sc = ax.scatter(estimate_xyz[:, a], estimate_xyz[:, b], c=errors, s=4, cmap="viridis", label="estimate (colour: "
                    "error)", zorder=2)
    fig.colorbar(sc, ax=ax, label="translation error [m]", pad=0.02)
    note = _set_top_view_aspect(ax, np.column_stack([np.r_[reference_xyz[:, a], estimate_xyz[:, a]],
                                                     np.r_[reference_xyz[:, b], estimate_xyz[:, b]]]))
    ax.set_xlabel(f"{'xyz'[a]} [m]")
    ax.set_ylabel(f"{'xyz'[b]} [m]")
    ax.set_title(title + note)
    # legend under the axes: the colour bar holds the right side
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2, frameon=False, markerscale=3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def axis_error_plot(path: Path, timestamps: np.ndarray, reference_xyz: np.ndarray, estimate_xyz: np.ndarray,
                    title: str) -> None:
    """Estimate minus reference per axis over time (after the alignment), as evo's xyz view shows it."""
    d = estimate_xyz - reference_xyz
    t = timestamps - timestamps[0]
    fig, axes = plt.subplots(3, 1, figsize=(9, 6), sharex=True)
    for k, (ax, color) in enumerate(zip(axes, ("tab:red", "tab:green", "tab:blue"))):
        ax.plot(t, d[:, k], color=color, lw=1)
        ax.axhline(0, color="grey", lw=0.5)
        ax.set_ylabel(f"{'xyz'[k]} error [m]")
        ax.grid(alpha=0.3)
    axes[0].set_title(f"{title}: error per axis (estimate - reference)")
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def error_over_time_plot(path: Path, series: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
    fig, ax = plt.subplots(figsize=(8, 4))
    for name, (t, e) in series.items():
        ax.plot(t - t[0], e, lw=1, label=name)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("translation error [m]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def box_plot(path: Path, series: dict[str, np.ndarray]) -> None:
    fig, ax = plt.subplots(figsize=(max(5, 0.6 * len(series) + 2), 4))
    ax.boxplot(list(series.values()), showfliers=False)
    ax.set_xticks(range(1, len(series) + 1), list(series.keys()), rotation=45, ha="right", fontsize="small")
    ax.set_ylabel("translation error [m]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
