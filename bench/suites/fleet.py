"""Fleet benchmarks (issue 16): batch speed-up of 2 workers over 1, per-task scheduler overhead, a 100-job
synthetic fleet's peak memory per worker, and the largest tiled cloud filtered.

    python bench/suites/fleet.py speedup  [--jobs 8] [--warm] [--moving-points 6000] [--native-threads 2]
                                                          # same jobs on 1 worker, then on 2
    python bench/suites/fleet.py overhead [--tasks 400]          # empty tasks and one small job: Dask vs in-process
    python bench/suites/fleet.py fleet    [--jobs 100]           # 100 jobs (the real tiles reused), peak RSS per worker
    python bench/suites/fleet.py tiled    [--copies 200]         # the real tile repeated on a grid, filtered per tile
        [--from-index --file-side 5] [--spill]              # ... read from LAS files; tiles through files

Every run prints one JSON line (also appended to bench/results/fleet_results.jsonl) with the load average at the
start and the end: times taken on a shared machine are inflated by whatever else runs.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1] / "tests"))  # the real-data job builders the tests use

DATA = Path(os.environ.get("MAPFUSE_DATA", HERE.parents[2] / "shared" / "data"))
GEOREF = {"with_scale": False}


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def make_fleet(root: Path, n_jobs: int, points: int = 3000):
    """n_jobs drone flights over the real urban tile (cut in 4 LAS tiles), seeds reused round-robin; each
    moving map holds up to ``points`` points (at most the ~6,700 the tile has under a 60 ft flight)."""
    import yaml
    from fleet_cases import cut_tiles, drone_job, read_urban

    from mapfuse.distributed.batch import load_jobs
    from mapfuse.distributed.tiles import build_index

    cut_tiles(DATA, root / "tiles")
    (root / "index.json").write_text(json.dumps(build_index(root / "tiles").to_dict()))
    ref = read_urban(DATA)
    seeds = (0, 1, 2, 3, 7, 8, 11)
    base = [drone_job(ref, s, root / f"flight_{s:02d}", with_init=True, points=points) for s in seeds]
    jobs = []
    for i in range(n_jobs):
        j = dict(base[i % len(base)])
        j["name"] = f"job_{i:04d}"
        jobs.append(j)
    (root / "jobs.yaml").write_text(yaml.safe_dump({"jobs": jobs}))
    return load_jobs(root / "jobs.yaml"), root / "index.json"


def batch_on(workers: int, jobs, index, out: Path, memory_limit="2GiB", warm: bool = False,
             native_threads: int = 0) -> dict:
    from mapfuse.distributed.batch import run_batch, run_job, with_threads
    from mapfuse.distributed.cluster import ClusterConfig, dask_client, task_threads

    cfg = ClusterConfig(workers=workers, memory_limit=memory_limit, native_threads=native_threads)
    with dask_client(cfg) as client:
        client.run(lambda: None)  # workers up before the clock starts
        threads = task_threads(client, cfg)
        if warm:  # a long-running cluster's state: imports done, numba kernels compiled, on every worker
            client.run(run_job, jobs[0], str(index), str(out.with_name(out.name + "_warm")),
                       with_threads(GEOREF, threads))
        t0 = time.perf_counter()
        res = run_batch(jobs, index, out, GEOREF, client=client, cluster_config=cfg)
        wall = time.perf_counter() - t0
        rss = client.run(lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
    ok = sum(r["status"] == "ok" for r in res.rows)
    job_times = sorted(r["time_s"] for r in res.rows if r.get("time_s"))
    return {"workers": workers, "native_threads_per_task": threads, "warm": warm, "jobs": len(jobs), "ok": ok,
            "wall_s": round(wall, 2),
            "median_job_s": round(job_times[len(job_times) // 2], 3),
            "peak_rss_mb_per_worker": sorted(round(v, 1) for v in rss.values())}


def bench_speedup(args) -> dict:
    with tempfile.TemporaryDirectory() as d:
        jobs, index = make_fleet(Path(d), args.jobs, args.moving_points)
        one = batch_on(1, jobs, index, Path(d) / "out1", warm=args.warm, native_threads=args.native_threads)
        two = batch_on(2, jobs, index, Path(d) / "out2", warm=args.warm, native_threads=args.native_threads)
    return {"moving_points": args.moving_points, "one_worker": one, "two_workers": two,
            "speedup": round(one["wall_s"] / two["wall_s"], 2)}


def bench_overhead(args) -> dict:
    from mapfuse.distributed.batch import run_job
    from mapfuse.distributed.cluster import ClusterConfig, dask_client

    with tempfile.TemporaryDirectory() as d:
        jobs, index = make_fleet(Path(d), 1)
        t0 = time.perf_counter()
        run_job(jobs[0], str(index), str(Path(d) / "local"), GEOREF)
        local = time.perf_counter() - t0
        with dask_client(ClusterConfig(workers=2)) as client:
            client.run(lambda: None)
            t0 = time.perf_counter()
            client.gather(client.map(lambda i: i, range(args.tasks), pure=False))
            empty = (time.perf_counter() - t0) / args.tasks
            remote = []
            for _ in range(2):  # the first run on a fresh worker also imports mapfuse, matplotlib, gtsam
                t0 = time.perf_counter()
                client.submit(run_job, jobs[0], str(index), str(Path(d) / "dask"), GEOREF, pure=False,
                              workers=[next(iter(client.scheduler_info()["workers"]))]).result()
                remote.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        run_job(jobs[0], str(index), str(Path(d) / "local"), GEOREF)  # warm in-process, as the warm worker
        local_warm = time.perf_counter() - t0
    return {"empty_task_ms": round(1e3 * empty, 3), "tasks": args.tasks, "job_in_process_cold_s": round(local, 3),
            "job_in_process_warm_s": round(local_warm, 3), "job_as_dask_task_cold_s": round(remote[0], 3),
            "job_as_dask_task_warm_s": round(remote[1], 3), "job_overhead_warm_s": round(remote[1] - local_warm, 3)}


def bench_fleet(args) -> dict:
    with tempfile.TemporaryDirectory() as d:
        jobs, index = make_fleet(Path(d), args.jobs)
        r = batch_on(2, jobs, index, Path(d) / "out")
    r["per_job_wall_s"] = round(r["wall_s"] / r["jobs"], 3)
    return r


def bench_tiled(args) -> dict:
    """The real tile (23,875 points, 200 x 200 ft) repeated on a sqrt(copies)^2 grid, tiles of 200 ft."""
    import numpy as np

    from mapfuse.core.cloud import PointCloud
    from mapfuse.distributed.cluster import ClusterConfig, dask_client
    from mapfuse.distributed.tiled import TiledConfig, tiled_filter
    from mapfuse.filters.pipeline import FilterPipeline
    from mapfuse.io import read_cloud

    tile = read_cloud(DATA / "lidar_urban_las_pdal/4_6_crop.las")
    side = int(np.ceil(np.sqrt(args.copies)))
    offs = [(200.0 * (i % side), 200.0 * (i // side)) for i in range(args.copies)]
    tmp = tempfile.TemporaryDirectory(dir=args.tmp)
    t_prep = time.perf_counter()
    if args.from_index:  # LAS files of file_side x file_side copies; the workers read them, this process never
        import laspy  # holds the cloud

        from mapfuse.distributed.tiles import build_index

        las = laspy.read(str(DATA / "lidar_urban_las_pdal/4_6_crop.las"))
        fs = max(1, args.file_side)
        blocks: dict = {}
        for i, (dx, dy) in enumerate(offs):
            blocks.setdefault((int(dx // (200.0 * fs)), int(dy // (200.0 * fs))), []).append((dx, dy))
        for b, (key, group) in enumerate(sorted(blocks.items())):
            out = laspy.LasData(las.header)
            out.points = laspy.ScaleAwarePointRecord(np.concatenate([las.points.array] * len(group)),
                                                     las.header.point_format, las.header.scales, las.header.offsets)
            n = len(las.points)
            X, Y = np.asarray(out.X), np.asarray(out.Y)
            for g, (dx, dy) in enumerate(group):  # whole survey steps: exact
                X[g * n:(g + 1) * n] += int(round(dx / las.header.scales[0]))
                Y[g * n:(g + 1) * n] += int(round(dy / las.header.scales[1]))
            out.X, out.Y = X, Y
            out.update_header()
            out.write(f"{tmp.name}/block_{b:05d}.las")
        cloud = build_index(tmp.name)
        n_points = cloud.point_count
    else:
        cloud = PointCloud(np.vstack([tile.points + [dx, dy, 0.0] for dx, dy in offs]))
        n_points = len(cloud)
    prep_s = time.perf_counter() - t_prep
    pipe = FilterPipeline.from_dict({"filters": [{"voxel": {"size": 1.3}},
                                                 {"radius_outlier": {"radius": 2.9, "min_neighbors": 3}},
                                                 {"statistical_outlier": {"k": 8, "std_ratio": 1.5}}]})
    with dask_client(ClusterConfig(workers=2, memory_limit=args.memory_limit)) as client:
        client.run(lambda: None)
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory(dir=args.tmp) as d:
            res = tiled_filter(cloud, pipe, TiledConfig(tile_size=args.tile_size, halo=args.halo), client,
                               workdir=Path(d) / "work" if args.spill else None)
            files = res.write(client, Path(d) / "out")
            res.cleanup()
        wall = time.perf_counter() - t0
        rss = client.run(lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
    tmp.cleanup()
    return {"points": n_points, "source": "tile index" if args.from_index else "in memory",
            "between_steps": "files" if args.spill else "worker memory", "prepare_s": round(prep_s, 1),
            "file_side": args.file_side if args.from_index else None,
            "tiles": res.grid.shape[0] * res.grid.shape[1], "tile_size": args.tile_size, "halo": args.halo,
            "files": len(files), "points_out": res.report[-1]["points_out"], "wall_s": round(wall, 2),
            "peak_rss_mb_per_worker": sorted(round(v, 1) for v in rss.values()),
            "client_peak_rss_mb": round(peak_rss_mb(), 1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("case", choices=("speedup", "overhead", "fleet", "tiled"))
    p.add_argument("--jobs", type=int)
    p.add_argument("--tasks", type=int, default=400)
    p.add_argument("--moving-points", type=int, default=3000, help="speedup/fleet: points per drone map")
    p.add_argument("--warm", action="store_true", help="speedup: one job on every worker before the clock starts")
    p.add_argument("--native-threads", type=int, default=0,
                   help="speedup: registration threads per task (0: cores / task slots, the default)")
    p.add_argument("--copies", type=int, default=200)
    p.add_argument("--tile-size", type=float, default=600.0)
    p.add_argument("--memory-limit", default="2GiB")
    p.add_argument("--halo", type=float, default=30.0, help="tiled: halo (ft); covers the k-NN of sparse edges")
    p.add_argument("--from-index", action="store_true", help="tiled: the copies as LAS files read by the workers")
    p.add_argument("--file-side", type=int, default=1, help="tiled --from-index: one LAS file per N x N copies")
    p.add_argument("--spill", action="store_true", help="tiled: tiles go through files between steps (bounded memory)")
    p.add_argument("--tmp", default=None, help="folder for the bench's temporary files (default: the system's)")
    args = p.parse_args()
    if args.jobs is None:
        args.jobs = 100 if args.case == "fleet" else 8
    l0 = load()
    t0 = time.perf_counter()
    result = {"speedup": bench_speedup, "overhead": bench_overhead, "fleet": bench_fleet,
              "tiled": bench_tiled}[args.case](args)
    line = {"case": args.case, "date": time.strftime("%Y-%m-%d %H:%M:%S"), "cpus": os.cpu_count(),
            "loadavg_start": l0, "loadavg_end": load(), "total_s": round(time.perf_counter() - t0, 1), **result}
    print(json.dumps(line))
    with open(HERE.parent / "results" / "fleet_results.jsonl", "a") as fh:
        fh.write(json.dumps(line) + "\n")


if __name__ == "__main__":
    main()
