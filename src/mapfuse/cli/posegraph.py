"""`mapfuse posegraph IN -o OUT.g2o`: optimise a g2o / TORO pose graph with gtsam.

Examples:
  mapfuse posegraph ../shared/data/laser2d_radish_freiburg_slam_eval/g2o/parking-garage.g2o -o pg_opt.g2o
  mapfuse posegraph w10000.graph -o w10000_opt.g2o --method isam2 --isam2-batch 100 --json summary.json
"""

from __future__ import annotations

import argparse

from mapfuse.cli.common import positive_float, positive_int, write_json


def add_parser(sub) -> None:
    p = sub.add_parser("posegraph", help="optimise a g2o / TORO pose graph (gtsam LM or iSAM2)",
                       description=__doc__)
    p.add_argument("graph", help="g2o (VERTEX_SE2/SE3:QUAT) or TORO (VERTEX2/EDGE2, EDGE3) file")
    p.add_argument("-o", "--output", required=True, help="optimised graph (g2o)")
    p.add_argument("--method", choices=("lm", "isam2"), default="lm",
                   help="lm: batch Levenberg-Marquardt; isam2: incremental, as an online mapper")
    p.add_argument("--robust", choices=("none", "cauchy", "huber"), default="none",
                   help="robust kernel on the non-consecutive (loop) edges")
    p.add_argument("--robust-scale", type=positive_float, default=1.0, help="kernel width in sigmas")
    p.add_argument("--max-iterations", type=positive_int, default=100, help="optimiser iterations at most")
    p.add_argument("--isam2-batch", type=positive_int, default=100,
                   help="vertices per iSAM2 update (1: vertex by vertex, as an online mapper)")
    p.add_argument("--json", help="write the summary (costs, iterations) here")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mapfuse.io.outputs import check_output_file
    from mapfuse.mapping.posegraph import optimize, read_posegraph, write_g2o

    check_output_file(args.output, [args.graph], "-o/--output")  # before the work: never over the input
    if args.json:
        check_output_file(args.json, [args.graph, args.output], "--json")
    g = read_posegraph(args.graph)
    for e in g.edges:
        if abs(e.j - e.i) != 1:
            e.kind = "loop"
            e.robust, e.robust_scale = args.robust, args.robust_scale
    res = optimize(g, args.method, args.max_iterations, isam2_batch=args.isam2_batch)
    write_g2o(args.output, res.graph)
    s = res.summary()
    print(f"{s['vertices']} vertices, {s['edges']} edges: cost {s['initial_cost']:.6g} -> {s['final_cost']:.6g} "
           f"({args.method}, {s['iterations']} iterations); wrote {args.output}")
    if args.json:
        write_json(args.json, s)
    print(f"{s['final_cost']:.10g}")
    return 0
