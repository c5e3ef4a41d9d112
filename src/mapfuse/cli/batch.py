"""`mapfuse batch georef`: geo-reference a fleet of moving maps against a tiled reference, on Dask."""

from __future__ import annotations

import argparse

from mapfuse.cli.common import status


def add_parser(sub) -> None:
    p = sub.add_parser("batch", help="run many jobs on a Dask cluster (a local one by default)")
    jobs = p.add_subparsers(dest="job", metavar="JOB", required=True)
    g = jobs.add_parser("georef", help="geo-reference every job of JOBS.yaml against a tile index",
                        description="Each job (moving map + trajectory, optional ground truth and rough fix) is "
                        "one Dask task; its output set appears whole in OUT/<name>/; OUT/summary.csv and "
                        "OUT/summary.html list every job; a failing job is reported and the others go on.",
                        epilog="examples:\n  mapfuse index tiles/ -o index.json\n"
                        "  mapfuse batch georef jobs.yaml --reference index.json --workers 2 -o out/\n"
                        "  mapfuse batch georef jobs.yaml --reference index.json --scheduler tcp://head:8786 -o out/")
    g.add_argument("jobs", help="JOBS.yaml: a 'jobs' list of name, moving, trajectory[, ground_truth, init, "
                   "units_per_metre]; paths relative to the file")
    g.add_argument("--reference", required=True, help="tile index JSON written by `mapfuse index`")
    add_cluster_arguments(g)
    g.add_argument("--retries", type=int, default=2, help="re-runs of a task that crashed (default 2)")
    g.add_argument("--no-scale", action="store_true", help="the moving maps are metric: estimate SE(3) only")
    g.add_argument("--config", help="YAML file with GeorefConfig keys for every job (`mapfuse defaults georef`)")
    g.add_argument("-o", "--output", required=True, help="output folder: OUT/<name>/ per job, OUT/summary.*")
    g.set_defaults(func=run)


def add_cluster_arguments(p) -> None:
    """Where the tasks run: an existing scheduler, or a local cluster of N worker processes."""
    where = p.add_mutually_exclusive_group()
    where.add_argument("--scheduler", help="address of a running Dask scheduler, e.g. tcp://HOST:8786")
    where.add_argument("--workers", type=int, default=2, help="local cluster: worker processes (default 2)")
    p.add_argument("--memory-limit", default="2GiB", help="local cluster: memory per worker (default 2GiB)")


def run(args: argparse.Namespace) -> int:
    from mapfuse.cli.georef import config_from_args
    from mapfuse.distributed.batch import check_batch_output, load_jobs, run_batch
    from mapfuse.distributed.cluster import ClusterConfig
    from mapfuse.distributed.tiles import load_index

    jobs = load_jobs(args.jobs)
    load_index(args.reference)  # a bad index fails here, not once per job
    check_batch_output(args.output, jobs, [args.jobs, args.reference, args.config])
    ns = argparse.Namespace(config=args.config, method=None, no_scale=args.no_scale, units_per_metre=None)
    georef_cfg = config_from_args(ns).to_dict()
    cluster = ClusterConfig(scheduler=args.scheduler, workers=args.workers, memory_limit=args.memory_limit,
                            retries=args.retries)
    where = args.scheduler or f"a local cluster of {args.workers} workers"
    status(f"{len(jobs)} jobs on {where}")
    res = run_batch(jobs, args.reference, args.output, georef_cfg, cluster_config=cluster,
                    on_row=lambda row, _c: status(f"  {row['name']}: {row['status']} {row.get('error') or ''}"))
    ok = len(res.rows) - len(res.failed)
    print(f"{ok} of {len(res.rows)} jobs geo-referenced; summary: {res.summary_csv}")
    return 0 if not res.failed else 1
