"""Timing and memory helpers for the benchmarks: warm-up, interleaved repeats, medians, peak RSS."""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
from typing import Callable

THREADS = int(os.environ.get("MAPFUSE_BENCH_THREADS", "2"))


def threads_from_argv(default: int = THREADS) -> int:
    """``--threads N`` from the command line before argparse runs: the count must reach OMP_NUM_THREADS before
    numpy / small_gicp / Open3D start their pools."""
    for i, a in enumerate(sys.argv):
        if a == "--threads" and i + 1 < len(sys.argv):
            return int(sys.argv[i + 1])
        if a.startswith("--threads="):
            return int(a.split("=", 1)[1])
    return default


def pin_threads(n: int = THREADS) -> None:
    """Same thread count for every library (must run before numpy/open3d start their pools)."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
        os.environ[var] = str(n)


def interleaved(candidates: dict[str, Callable[[], object]], repeats: int = 5, warmup: int = 1) -> dict[str, dict]:
    """Run every candidate ``warmup`` times, then A B C A B C ... ``repeats`` rounds.

    Returns per candidate: median seconds, all times, and the last return value (for accuracy)."""
    out = {name: {"times": [], "value": None, "error": None} for name in candidates}
    for _ in range(warmup):
        for name, fn in candidates.items():
            try:
                out[name]["value"] = fn()
            except Exception as exc:  # a peer that fails is reported, not hidden
                out[name]["error"] = f"{type(exc).__name__}: {exc}"
    for _ in range(repeats):
        for name, fn in candidates.items():
            if out[name]["error"]:
                continue
            t0 = time.perf_counter()
            out[name]["value"] = fn()
            out[name]["times"].append(time.perf_counter() - t0)
    for rec in out.values():
        ts = sorted(rec["times"])
        rec["median_s"] = ts[len(ts) // 2] if ts else None
    return out


def peak_memory_of(code: str, timeout: float = 1800) -> dict:
    """Run ``code`` in a fresh interpreter; it prints one JSON line. Adds the child's peak RSS in MB."""
    env = dict(os.environ)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout, env=env)
    if r.returncode != 0:
        return {"error": (r.stderr.strip().splitlines() or ["failed"])[-1]}
    data = json.loads(r.stdout.strip().splitlines()[-1])
    return data


PEAK_RSS_SNIPPET = "import resource; _peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0"


def own_peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
