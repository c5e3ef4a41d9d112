"""`mapfuse eval GROUND_TRUTH ESTIMATE [ESTIMATE...]`: ATE/RPE, trueness and repeatability, spline distance."""

from __future__ import annotations

import argparse
import csv
import io
from pathlib import Path

from mapfuse.cli.common import examples, positive_float, positive_int, status, write_json
from mapfuse.core.choices import ALIGNMENTS, ASSOCIATIONS, TRAJECTORY_FORMATS
from mapfuse.core.errors import InputError


def add_parser(sub) -> None:
    p = sub.add_parser("eval", help="trajectory errors against a ground truth (one or many estimates)", epilog=examples(
        "mapfuse eval groundtruth.txt estimate.txt --align se3 -o results/",
        "mapfuse eval gt.txt run1.txt run2.txt run3.txt --align sim3 --rpe-delta 10",
        "mapfuse eval KITTI_00_gt.txt KITTI_00_ORB.txt --format kitti --assoc index --gt-times times.txt",
        "mapfuse eval map_out/trajectory.tum --relations aces.relations",
        "mapfuse eval gt.tum --runs optimised o1.tum o2.tum o3.tum --runs raw r1.tum r2.tum r3.tum   # thesis tables"))
    p.add_argument("ground_truth", help="ground-truth trajectory (TUM, KITTI or EuRoC CSV); with --relations the "
                   "first estimate")
    p.add_argument("estimates", nargs="*", help="one or more estimated trajectories")
    p.add_argument("--align", choices=ALIGNMENTS, default="se3", help="alignment before the errors")
    p.add_argument("--align-first", type=positive_int, help="fit the alignment on the first N matched poses only")
    p.add_argument("--assoc", choices=ASSOCIATIONS, default="time",
                   help="how poses are matched to the ground truth")
    p.add_argument("--max-dt", type=positive_float, default=0.01,
                   help="max timestamp difference for association [s] (default 0.01)")
    p.add_argument("--horizontal", action="store_true", help="headline numbers from x, y only")
    p.add_argument("--rpe-delta", type=positive_int, help="also compute RPE over this many frames")
    p.add_argument("--spline", action="store_true", help="also the windowed distance to a ground-truth spline")
    p.add_argument("--format", choices=TRAJECTORY_FORMATS, help="trajectory format when the extension does not tell")
    p.add_argument("--gt-times", help="timestamps file for a KITTI ground truth (one per line)")
    p.add_argument("-o", "--output", help="output folder for metrics.json, table.csv and plots (a whole set)")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier run in the output folder")
    p.add_argument("--runs", nargs="+", action="append", metavar=("NAME", "RUN"),
                   help="a named set of repeated runs (NAME RUN RUN ...), repeatable: the panoramic-camera thesis's "
                   "Max / Mean / Min deviation and repeatability table with one column per set (e.g. optimised "
                   "vs raw filters)")
    p.add_argument("--relations", help="Freiburg relations file (t1 t2 x y z roll pitch yaw): the relation metric of "
                   "Kuemmerle et al. for each trajectory given instead of ATE")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mapfuse.eval import ate, repeated_runs, rpe, spline_distance
    from mapfuse.io import read_trajectory
    from mapfuse.io.outputs import OutputSet

    if args.relations:
        return run_relations(args)
    if args.runs:
        return run_sets(args)
    if not args.estimates:
        raise InputError("give at least one estimate after the ground truth (or use --relations)")
    inputs = [args.ground_truth, *args.estimates, args.gt_times]
    if args.output:
        OutputSet(args.output, inputs=inputs, overwrite=args.overwrite).check()  # before any work
    times = _read_times(args.gt_times) if args.gt_times else None
    # pairing by index needs no stamp order (a laser log's jittering host clock: `mapfuse map` keeps its stamps)
    ordered = args.assoc != "index"
    gt = read_trajectory(args.ground_truth, args.format, timestamps=times, ordered_stamps=ordered)
    ests = [read_trajectory(e, args.format, timestamps=times if args.assoc == "index" else None,
                            ordered_stamps=ordered) for e in args.estimates]
    results = []
    per = {}
    for path, est in zip(args.estimates, ests):
        r = ate(gt, est, align=args.align, assoc=args.assoc, max_dt=args.max_dt, align_first_n=args.align_first)
        d = r.to_dict()
        if args.rpe_delta:
            d["rpe"] = rpe(gt, est, args.rpe_delta, "frames", args.assoc, args.max_dt)
        if args.spline:
            d["spline"] = spline_distance(gt, est.transformed(r.alignment))
        per[path] = d
        results.append((path, r))
        _warn_if_poorly_matched(path, r.matched_poses, len(est), gt, est, args.assoc)
    key = "ate_horizontal" if args.horizontal else "ate"
    out: dict = dict(per[args.estimates[0]]) if len(ests) == 1 else {"estimates": per}
    if len(ests) > 1:
        out["summary"] = repeated_runs(gt, ests, align=args.align, max_dt=args.max_dt)
    header = ["estimate", "matched", "rmse_m", "mean_m", "median_m", "std_m", "min_m", "max_m", "scale"]
    rows = [[p, r.matched_poses] + [getattr(r, "horizontal" if args.horizontal else "translation")[k]
                                    for k in header[2:8]] + [r.scale] for p, r in results]
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(header)
    w.writerows(rows)
    print(f"{'estimate':40s} {'matched':>7s} {'rmse [m]':>10s} {'mean [m]':>10s} {'median [m]':>10s} {'max [m]':>10s} "
          f"{'scale':>9s}")
    for row in rows:
        print(f"{Path(row[0]).name[:40]:40s} {row[1]:7d} {row[2]:10.6f} {row[3]:10.6f} {row[4]:10.6f} {row[7]:10.6f} "
              f"{row[8]:9.5f}")
    if len(ests) > 1:
        s = out["summary"]
        print(f"trueness rmse {s['trueness']['rmse_m']:.6f} m, repeatability mean {s['repeatability']['mean_m']:.6f} m, "
              f"best/worst run rmse {s['best_run_rmse_m']:.6f}/{s['worst_run_rmse_m']:.6f} m")
    if args.output:
        from mapfuse.io.outputs import OutputSet

        with OutputSet(args.output, inputs=inputs, overwrite=args.overwrite) as outdir:
            _write_outputs(outdir, args, out, key, buf, results, ests)
        status(f"wrote results to {args.output}")
    return 0


def run_sets(args: argparse.Namespace) -> int:
    """Named sets of repeated runs against one ground truth: the thesis's table, one column per set."""
    from mapfuse.eval import repeated_runs
    from mapfuse.io import read_trajectory
    from mapfuse.io.outputs import OutputSet

    if args.estimates:
        raise InputError("give the runs either as estimates or as --runs sets, not both")
    sets = {}
    for group in args.runs:
        name, files = group[0], group[1:]
        if name in sets:
            raise InputError(f"--runs {name}: the set is named twice")
        if len(files) < 2:
            raise InputError(f"--runs {name}: a set needs at least 2 runs, got {len(files)}")
        sets[name] = files
    inputs = [args.ground_truth, args.gt_times, *(f for files in sets.values() for f in files)]
    if args.output:
        OutputSet(args.output, inputs=inputs, overwrite=args.overwrite).check()
    times = _read_times(args.gt_times) if args.gt_times else None
    gt = read_trajectory(args.ground_truth, args.format, timestamps=times)
    summaries = {name: repeated_runs(gt, [read_trajectory(f, args.format) for f in files], align=args.align,
                                     max_dt=args.max_dt) for name, files in sets.items()}
    rows = [("Max", lambda s: s["per_sample"]["max_m"]), ("Mean", lambda s: s["per_sample"]["mean_m"]),
            ("Min", lambda s: s["per_sample"]["min_m"]), ("Trueness", lambda s: s["trueness"]["mean_m"]),
            ("Repeatability", lambda s: s["repeatability"]["mean_m"])]
    width = max(12, *(len(n) for n in sets))
    lines = ["deviation error [mm]".ljust(16) + "".join(f"{n:>{width + 2}s}" for n in sets)]
    for label, get in rows:
        lines.append(f"{label + ':':16s}" + "".join(f"{1e3 * get(s):>{width + 2}.1f}" for s in summaries.values()))
    print("\n".join(lines))
    if args.output:
        with OutputSet(args.output, inputs=inputs, overwrite=args.overwrite) as outdir:
            write_json(outdir / "metrics.json", {"sets": {n: {"runs": sets[n], **summaries[n]} for n in sets}})
            (outdir / "table.txt").write_text("\n".join(lines) + "\n")
        status(f"wrote results to {args.output}")
    return 0


# under half of the estimate paired with the ground truth: the stamps are likely on other clocks or indices
MIN_MATCHED_FRACTION = 0.5


def _warn_if_poorly_matched(path: str, matched: int, total: int, gt, est, assoc: str) -> None:
    """A warning line (the run goes on) when few poses paired: a silent small-sample error is the worst case."""
    if total == 0 or matched >= MIN_MATCHED_FRACTION * total:
        return
    g0, g1 = float(gt.timestamps[0]), float(gt.timestamps[-1])
    e0, e1 = float(est.timestamps[0]), float(est.timestamps[-1])
    overlap = max(0.0, min(g1, e1) - max(g0, e0)) / max(e1 - e0, 1e-12)
    hint = " (or --gt-times FILE)" if assoc != "index" else ""
    import logging

    logging.getLogger("mapfuse.eval").warning(
        "%s: only %d of %d poses matched the ground truth (time ranges overlap %.0f %% of the estimate's); if the "
        "stamps are frame indices or on another clock, try --assoc index%s", Path(path).name, matched, total,
        100 * overlap, hint)


def _read_times(path: str):
    """One timestamp per line (KITTI times.txt), finite and non-decreasing."""
    import numpy as np

    from mapfuse.core.errors import FileFormatError
    from mapfuse.io.safe_yaml import read_text_file

    text = read_text_file(path, "timestamps file")
    try:
        times = np.array(text.split(), dtype=np.float64) if "_" not in text else None
    except ValueError:
        times = None
    if times is None or times.size == 0 or not np.all(np.isfinite(times)):
        raise FileFormatError(f"{path}: expected one finite number per line")
    if np.any(np.diff(times) < 0):
        raise FileFormatError(f"{path}: timestamps go backwards at line {int(np.argmax(np.diff(times) < 0)) + 2}")
    return times


def _write_outputs(outdir: Path, args, out: dict, key: str, buf, results, ests) -> None:
    from mapfuse.eval.plots import axis_error_plot, box_plot, error_over_time_plot, trajectory_error_plot
    from mapfuse.io.atomic import write_text

    write_json(outdir / "metrics.json", {**out, "headline": key})
    write_json(outdir / "config.json", {k: v for k, v in vars(args).items() if k != "func"})
    write_text(outdir / "table.csv", buf.getvalue())
    p0, r0 = results[0]
    trajectory_error_plot(outdir / "trajectory_top_view.png", r0.reference_xyz, r0.estimate_xyz, r0.errors_m,
                          Path(p0).name)
    axis_error_plot(outdir / "error_per_axis.png", r0.timestamps, r0.reference_xyz, r0.estimate_xyz, Path(p0).name)
    error_over_time_plot(outdir / "error_over_time.png",
                         {Path(p).name: (r.timestamps, r.errors_m) for p, r in results})
    box_plot(outdir / "error_box_plot.png", {Path(p).name: r.errors_m for p, r in results})
    from mapfuse.eval.report import html_page

    tables = {Path(p).name: {k: v for k, v in r.translation.items()} for p, r in results}
    if len(ests) > 1:
        summ = out["summary"]
        tables["trueness and repeatability"] = {"trueness rmse [m]": summ["trueness"]["rmse_m"],
                                                "repeatability mean [m]": summ["repeatability"]["mean_m"],
                                                "best / worst run rmse [m]": [summ["best_run_rmse_m"],
                                                                              summ["worst_run_rmse_m"]]}
    headline = [f"{Path(p).name}: ATE RMSE {r.translation['rmse_m']:.4g} m over {r.matched_poses} poses"
                for p, r in results]
    html_page(outdir / "report.html", f"mapfuse eval ({args.align} alignment)", tables,
              ["trajectory_top_view.png", "error_over_time.png", "error_per_axis.png", "error_box_plot.png"], headline=headline)


def run_relations(args: argparse.Namespace) -> int:
    from mapfuse.eval.relations import read_relations, relation_metric
    from mapfuse.io import read_trajectory
    from mapfuse.io.outputs import OutputSet

    inputs = [args.ground_truth, *args.estimates, args.relations]
    if args.output:
        OutputSet(args.output, inputs=inputs, overwrite=args.overwrite).check()  # before any work
    rel = read_relations(args.relations)
    out = {}
    for path in [args.ground_truth, *args.estimates]:
        r = relation_metric(read_trajectory(path, args.format), rel).to_dict()
        out[path] = r
        t, a = r["translation"], r["rotation"]
        print(f"{Path(path).name[:40]:40s} {r['matched']:5d}/{r['relations']} relations  trans {t['mean_m']:.4f} +- "
              f"{t['std_m']:.4f} m (max {t['max_m']:.3f})  rot {a['mean_deg']:.3f} +- {a['std_deg']:.3f} deg "
              f"(max {a['max_deg']:.2f})")
    if args.output:
        with OutputSet(args.output, inputs=inputs, overwrite=args.overwrite) as tmp:
            write_json(tmp / "metrics.json", {"relations": out})
            write_json(tmp / "config.json", {k: v for k, v in vars(args).items() if k != "func"})
        status(f"wrote results to {args.output}")
    return 0
