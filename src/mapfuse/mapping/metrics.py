"""Files every mapping run writes beside its map: metrics.json and config.json, time and loop summaries."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mapfuse.io.atomic import write_text
from mapfuse.registration.result import jsonable


def write_json(path: Path, data) -> None:
    write_text(path, json.dumps(jsonable(data), indent=2) + "\n")


def write_metrics_and_config(outdir: Path, metrics: dict, extra_metrics: dict | None, config: dict) -> dict:
    """metrics.json (the run's metrics, with the caller's extra ones) and config.json; the metrics, merged."""
    if extra_metrics:
        metrics.update(extra_metrics)
    write_json(outdir / "metrics.json", metrics)
    write_json(outdir / "config.json", config)
    return metrics


def time_stats(times_s: np.ndarray) -> dict:
    ms = np.asarray(times_s) * 1e3
    return {"median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)), "max_ms": float(ms.max())}


def loop_counts(loops) -> dict:
    """Loop candidates, accepted and rejected (metrics.json's "loops", 2D and 3D)."""
    accepted = int(sum(c.accepted for c in loops))
    return {"candidates": len(loops), "accepted": accepted, "rejected": len(loops) - accepted}
