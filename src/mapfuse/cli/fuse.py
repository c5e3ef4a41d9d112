"""`mapfuse fuse`: N robots' / sessions' maps and trajectories into one common frame (pairs on Dask, gtsam graph)."""

from __future__ import annotations

import argparse
from dataclasses import fields

from mapfuse.cli.batch import add_cluster_arguments
from mapfuse.cli.common import load_yaml, status
from mapfuse.core.errors import InputError


def add_parser(sub) -> None:
    p = sub.add_parser("fuse", help="fuse N sessions' maps into one frame (pairwise registration + pose graph)",
                       description="Register the overlapping pairs of SESSIONS.yaml in parallel on Dask, solve one "
                       "robust pose graph over the sessions, move every map and trajectory into the anchor's frame "
                       "and write one fused map whose 'label' names the session (sessions.json).",
                       epilog="examples:\n  mapfuse fuse sessions.yaml -o fused/\n"
                       "  mapfuse fuse sessions.yaml --scheduler tcp://head:8786 -o fused/")
    p.add_argument("sessions", help="SESSIONS.yaml: a 'sessions' list of name, map[, trajectory, rough, anchor]")
    add_cluster_arguments(p)
    p.add_argument("--config", help="YAML file with FuseConfig keys (max_neighbours, reject_chi2, ...)")
    p.add_argument("-o", "--output", required=True, help="output folder (new, or an earlier fuse run with --overwrite)")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier mapfuse run in the output folder")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mapfuse.distributed.cluster import ClusterConfig, dask_client
    from mapfuse.distributed.fuse import FuseConfig, fuse_sessions, load_sessions, session_files, write_fusion
    from mapfuse.io.outputs import OutputSet

    data = load_yaml(args.config)
    known = {f.name for f in fields(FuseConfig)}
    for key in data:
        if key not in known:
            raise InputError(f"{args.config}: unknown key {key!r}; known: {', '.join(sorted(known))}")
    cfg = FuseConfig(**data)
    sessions = load_sessions(args.sessions)
    inputs = [args.sessions, args.config]
    OutputSet(args.output, inputs=[*session_files(sessions), *inputs], overwrite=args.overwrite).check()  # before the work
    with dask_client(ClusterConfig(scheduler=args.scheduler, workers=args.workers,
                                   memory_limit=args.memory_limit)) as client:
        res = fuse_sessions(sessions, cfg, client)
    write_fusion(res, sessions, args.output, args.overwrite, inputs)
    for p in res.pairs:
        status(f"  pair {p.target} <- {p.source}: {p.status} (fitness {p.fitness:.3f}) {p.reason}")
    print(f"{len(res.T_common_session)} of {len(sessions)} sessions placed in {res.anchor}'s frame; "
          f"{sum(p.status == 'used' for p in res.pairs)} pairs used, "
          f"{sum(p.status == 'rejected' for p in res.pairs)} rejected; unplaced: {', '.join(res.unplaced) or 'none'}")
    return 0 if not res.unplaced else 1
