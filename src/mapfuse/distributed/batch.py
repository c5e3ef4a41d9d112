"""Batch geo-referencing: many moving maps against one tiled reference survey, one Dask task per job.

JOBS.yaml::

    jobs:
      - name: drive_001
        moving: drive_001/map.ply          # paths relative to the YAML file
        trajectory: drive_001/traj.tum
        ground_truth: drive_001/gt.tum     # optional
        init: drive_001/rough_fix.txt      # optional rough T_reference_moving (4x4)
        units_per_metre: 1.0               # optional, overrides the batch's georef config

Every job reads only the reference tiles around its rough fix (or, without one, tries windows of the
tile index one after the other and keeps the trusted fit with the highest fitness), runs the same
``georeference`` as ``mapfuse georef`` and publishes its whole output set as OUT/<name>/ with one
directory rename, so that a job killed half-way leaves nothing in OUT/<name>. A job whose data is
bad fails alone; the others go on. OUT/summary.csv and OUT/summary.html tabulate every job.
"""

from __future__ import annotations

import html
import json
import logging
import os
import re
import shutil
import socket
import time
import uuid
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np

from mapfuse.core import transforms as tf
from mapfuse.core.cloud import PointCloud
from mapfuse.core.errors import InputError, MapfuseError, RegistrationError
from mapfuse.distributed.outputs import cell, table_csv
from mapfuse.io.atomic import write_text

log = logging.getLogger(__name__)

JOB_KEYS = ("name", "moving", "trajectory", "ground_truth", "init", "units_per_metre")
SUMMARY_COLUMNS = ("name", "status", "tiles_used", "scale", "improvement", "corrected_rmse_m", "trusted",
                   "time_s", "worker", "attempts", "retried", "error")
_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
ATTEMPTS_DIR = ".attempts"


@dataclass
class GeorefJob:
    name: str
    moving: str
    trajectory: str
    ground_truth: str | None = None
    init: str | None = None
    units_per_metre: float | None = None


@dataclass
class JobWindowConfig:
    margin_fraction: float = 0.25  # rough fix: the moving map's box grown by this fraction of its size per side
    min_margin: float = 5.0  # ... and by at least this much (reference units): a rough fix is rough
    max_windows: int = 64  # coarse search without a rough fix: at most this many tile windows are tried

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class BatchResult:
    rows: list[dict]
    outdir: Path
    summary_csv: Path
    summary_html: Path

    @property
    def failed(self) -> list[dict]:
        return [r for r in self.rows if r["status"] != "ok"]


def load_jobs(path: str | Path) -> list[GeorefJob]:
    """Read JOBS.yaml; every problem names the job and the key, before anything runs."""
    from mapfuse.distributed.specs import load_entries

    jobs = []
    for where, e in load_entries(path, "jobs", JOB_KEYS, ("moving", "trajectory", "ground_truth", "init"),
                                 ("name", "moving", "trajectory")):
        if not _SAFE_NAME.match(e["name"]):
            raise InputError(f"{where}: the name must be letters, digits, '.', '_' or '-' (it names a folder)")
        upm = e.get("units_per_metre")
        if upm is not None and not (isinstance(upm, (int, float)) and upm > 0):
            raise InputError(f"{where}: units_per_metre must be a positive number, got {upm!r}")
        jobs.append(GeorefJob(**dict(e, units_per_metre=None if upm is None else float(upm))))
    return jobs


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return f"local:{socket.gethostname()}:{os.getpid()}"


def _record_attempt(outdir: Path, name: str) -> int:
    """One line per start of the job, kept outside its output set: survives a worker killed mid-job."""
    d = outdir / ATTEMPTS_DIR
    d.mkdir(parents=True, exist_ok=True)
    with open(d / f"{name}.log", "a") as fh:
        fh.write(f"{time.time():.3f} {_worker_name()} pid={os.getpid()}\n")
    return len((d / f"{name}.log").read_text().splitlines())


def moving_box(moving: PointCloud, init: np.ndarray, cfg: JobWindowConfig) -> tuple[np.ndarray, np.ndarray]:
    """The reference box a rough fix points at: the moving map placed by it, grown by a margin; all heights."""
    placed = tf.apply(init, moving.points)
    lo, hi = placed.min(axis=0), placed.max(axis=0)
    grow = np.maximum(cfg.margin_fraction * (hi - lo), cfg.min_margin)
    lo, hi = lo - grow, hi + grow
    lo[2], hi[2] = -np.inf, np.inf
    return lo, hi


def search_windows(index, moving: PointCloud, with_scale: bool, units_per_metre: float,
                   cfg: JobWindowConfig) -> list[tuple[np.ndarray, np.ndarray]]:
    """Boxes to try without a rough fix: one per tile centre, reaching one moving-map size beyond the tile
    when its scale is known (metric maps: wherever on the tile the map starts, it lies inside), else the tile
    and its neighbours. Boxes selecting the same tiles are merged."""
    sizes = np.array([np.subtract(t.maxs, t.mins) for t in index.tiles])
    tile_half = 0.5 * np.median(sizes[:, :2], axis=0)
    if with_scale:
        half = 3.0 * tile_half
    else:
        ext = moving.points.max(axis=0) - moving.points.min(axis=0)
        half = tile_half + ext[:2].max() * units_per_metre * (1.0 + cfg.margin_fraction)
    out, seen = [], set()
    for t in index.tiles:
        c = 0.5 * (np.asarray(t.mins[:2]) + np.asarray(t.maxs[:2]))
        lo = np.r_[c - half, -np.inf]
        hi = np.r_[c + half, np.inf]
        key = tuple(sorted(x.path for x in index.overlapping(lo, hi)))
        if key and key not in seen:
            seen.add(key)
            out.append((lo, hi))
    return out[: cfg.max_windows]


def georeference_job(job: GeorefJob, index, georef_config, window_config: JobWindowConfig | None = None):
    """Geo-reference one job against the tile index: returns (result, reference cloud, moving, ground
    truth, tiles used, how the window was found)."""
    from mapfuse.io import read_cloud, read_trajectory, read_transform
    from mapfuse.jobs.georef import georeference

    wcfg = window_config or JobWindowConfig()
    gcfg = georef_config if job.units_per_metre is None else replace(georef_config, units_per_metre=job.units_per_metre)
    moving = read_cloud(job.moving)
    traj = read_trajectory(job.trajectory)
    gt = read_trajectory(job.ground_truth) if job.ground_truth else None
    if job.init:
        init = read_transform(job.init)
        reference, tiles = index.read_box(*moving_box(moving, init, wcfg))
        res = georeference(reference, moving, traj, gt, init=init, config=gcfg)
        return res, reference, moving, gt, tiles, "rough fix"
    best, reasons = None, []
    for lo, hi in search_windows(index, moving, gcfg.with_scale, gcfg.units_per_metre, wcfg):
        reference, tiles = index.read_box(lo, hi)
        try:
            res = georeference(reference, moving, traj, gt, config=gcfg)
        except RegistrationError as exc:
            reasons.append(f"{'+'.join(tiles)}: {exc}")
            continue
        if best is None or res.registration.fine_result.fitness > best[0].registration.fine_result.fitness:
            best = (res, reference, tiles)
    if best is None:
        raise RegistrationError(f"coarse search over the tile index found no trusted fix ({len(reasons)} windows; "
                                f"first: {reasons[0] if reasons else 'none'})")
    res, reference, tiles = best
    return res, reference, moving, gt, tiles, "coarse search"


def publish_output_set(result, reference, moving, gt, outdir: Path, name: str, job_record: dict) -> Path:
    """Write the whole output set beside OUT/<name>, then rename it into place in one step."""
    from mapfuse.io.outputs import OutputSet
    from mapfuse.jobs.georef import write_outputs

    final = outdir / name
    # a rerun (or a retried task) replaces the job's earlier set whole; any other folder of that name is refused
    with OutputSet(final, inputs=job_files(job_record["job"]), overwrite=True) as tmp:
        write_outputs(result, reference, moving, tmp, gt, {"batch_job": job_record})
        (tmp / "job.json").write_text(json.dumps(job_record, indent=2))
    return final


def job_files(job: dict) -> list[str]:
    """The files a job reads (as GeorefJob fields): its output set may not hold or replace them."""
    return [job[k] for k in ("moving", "trajectory", "ground_truth", "init") if job.get(k)]


def check_batch_output(outdir: str | Path, jobs: list[GeorefJob], inputs=()) -> Path:
    """Before any job runs: OUT is new, empty or an earlier batch (summary.csv or attempts from mapfuse), and
    none of OUT/<name> is, holds or lies inside an input or is a folder mapfuse did not write."""
    from mapfuse.io.outputs import check_output_folder

    files = [*inputs, *(f for j in jobs for f in job_files(asdict(j)))]
    out = check_output_folder(outdir, files, overwrite=True, written_by_mapfuse=lambda d: (
        (d / "summary.csv").is_file() or (d / ATTEMPTS_DIR).is_dir()))
    for j in jobs:
        check_output_folder(out / j.name, files, overwrite=True, flag=f"-o/--output job {j.name!r}:")
    return out


def run_job(job: GeorefJob, index_path: str, outdir: str, georef_config: dict | None = None,
            window_config: dict | None = None) -> dict:
    """One batch job, as run on a worker (or in-process): returns its summary row. Bad data and
    untrustworthy registrations become a failed row; anything else raises, so Dask retries it."""
    from mapfuse.distributed.tiles import load_index
    from mapfuse.jobs.georef import GeorefConfig

    out = Path(outdir)
    t0 = time.perf_counter()
    row = {"name": job.name, "worker": _worker_name(), "attempts": _record_attempt(out, job.name)}
    try:
        index = load_index(index_path)
        gcfg = GeorefConfig(**(georef_config or {}))
        wcfg = JobWindowConfig(**(window_config or {}))
        res, reference, moving, gt, tiles, how = georeference_job(job, index, gcfg, wcfg)
        record = {"job": asdict(job), "tiles_used": tiles, "window": how, "reference_points": len(reference)}
        publish_output_set(res, reference, moving, gt, out, job.name, record)
        traj = res.metrics.get("trajectory") or {}
        row.update(status="ok", tiles_used=" ".join(tiles), scale=res.scale, improvement=traj.get("improvement"),
                   corrected_rmse_m=(traj.get("corrected") or {}).get("rmse_m"), trusted=True, error="")
    except MapfuseError as exc:
        row.update(status="failed", trusted=False, error=f"{type(exc).__name__}: {exc}")
    row["time_s"] = time.perf_counter() - t0
    return row


def _failed_row(job: GeorefJob, outdir: Path, exc: BaseException) -> dict:
    log_file = outdir / ATTEMPTS_DIR / f"{job.name}.log"
    attempts = len(log_file.read_text().splitlines()) if log_file.exists() else 0
    return {"name": job.name, "status": "failed", "trusted": False, "attempts": attempts,
            "error": f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"}


def run_batch(jobs: list[GeorefJob], index_path: str | Path, outdir: str | Path, georef_config: dict | None = None,
              client=None, cluster_config=None, window_config: dict | None = None,
              on_row: Callable[[dict, object], None] | None = None) -> BatchResult:
    """Run every job as a Dask task (on ``client``, or on a cluster made from ``cluster_config``);
    ``on_row(row, client)`` is called as each job finishes. Writes OUT/summary.csv and summary.html."""
    from distributed import as_completed

    from mapfuse.distributed.cluster import ClusterConfig, dask_client, task_threads

    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    _clear_attempts(out, jobs)
    index_path = str(Path(index_path).resolve())
    if client is None:
        cfg = cluster_config or ClusterConfig()
        with dask_client(cfg) as c:
            return run_batch(jobs, index_path, out, georef_config, c, cfg, window_config, on_row)
    retries = (cluster_config.retries if cluster_config is not None else 2)
    georef_config = with_threads(georef_config, task_threads(client, cluster_config))
    by_future = {}
    for job in jobs:
        fut = client.submit(run_job, job, index_path, str(out), georef_config, window_config, pure=False,
                            retries=retries, key=f"georef-{job.name}-{uuid.uuid4().hex[:8]}")
        by_future[fut] = job
    rows = {}
    for fut in as_completed(list(by_future)):
        job = by_future[fut]
        try:
            row = fut.result()
        except Exception as exc:  # noqa: BLE001 - a lost worker (KilledWorker), a crash after the retries
            row = _failed_row(job, out, exc)
        rows[job.name] = row
        log.info("job %s: %s", job.name, row["status"])
        if on_row is not None:
            on_row(row, client)
    return finish_batch([rows[j.name] for j in jobs], out)


def with_threads(georef_config: dict | None, threads: int) -> dict:
    """The georef config with ``threads`` native threads for its registrations, unless it sets its own."""
    gc = dict(georef_config or {})
    for stage in ("global_config", "fine_config"):
        gc[stage] = {"num_threads": threads, **(gc.get(stage) or {})}
    return gc


def run_local(jobs: list[GeorefJob], index_path: str | Path, outdir: str | Path, georef_config: dict | None = None,
              window_config: dict | None = None, threads: int | None = None) -> BatchResult:
    """The same jobs one by one in this process, without Dask (the reference a batch must equal); ``threads``
    the native threads per registration, as a batch's ``task_threads`` gives its tasks (the sums then run in
    the same order)."""
    if threads is not None:
        georef_config = with_threads(georef_config, threads)
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    _clear_attempts(out, jobs)
    rows = [run_job(j, str(Path(index_path).resolve()), str(out), georef_config, window_config) for j in jobs]
    return finish_batch(rows, out)


def _clear_attempts(out: Path, jobs: list[GeorefJob]) -> None:
    for j in jobs:
        (out / ATTEMPTS_DIR / f"{j.name}.log").unlink(missing_ok=True)


def finish_batch(rows: list[dict], out: Path) -> BatchResult:
    for r in rows:
        for c in SUMMARY_COLUMNS:
            r.setdefault(c, None)
        r["retried"] = (r["attempts"] or 0) > 1
    for stale in out.glob(".partial-*"):  # sets of attempts whose worker died before publishing
        shutil.rmtree(stale, ignore_errors=True)
    csv_path, html_path = out / "summary.csv", out / "summary.html"
    write_text(csv_path, summary_csv(rows))
    write_text(html_path, summary_html(rows))
    return BatchResult(rows, out, csv_path, html_path)


def summary_csv(rows: list[dict]) -> str:
    return table_csv(rows, SUMMARY_COLUMNS)


def summary_html(rows: list[dict]) -> str:
    ok = sum(r["status"] == "ok" for r in rows)
    head = "".join(f"<th>{c}</th>" for c in SUMMARY_COLUMNS)
    body = []
    for r in rows:
        cells = []
        for c in SUMMARY_COLUMNS:
            text = html.escape(cell(r[c]))
            if c == "name" and r["status"] == "ok":
                text = f"<a href='{html.escape(r['name'])}/report.html'>{text}</a>"
            cells.append(f"<td>{text}</td>")
        style = "" if r["status"] == "ok" else " style='background:#fdd'"
        body.append(f"<tr{style}>{''.join(cells)}</tr>")
    return ("<!doctype html><html><head><meta charset='utf-8'><title>mapfuse batch summary</title><style>"
            "body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}"
            "td,th{border:1px solid #ccc;padding:4px 8px}</style></head><body>"
            f"<h1>mapfuse batch georef</h1><p>{ok} of {len(rows)} jobs geo-referenced.</p>"
            f"<table><tr>{head}</tr>{''.join(body)}</table></body></html>\n")


__all__ = ["GeorefJob", "JobWindowConfig", "BatchResult", "load_jobs", "run_job", "run_batch", "run_local",
           "georeference_job", "publish_output_set", "search_windows", "moving_box", "with_threads"]
