"""Bench: track ACES scans 2000-2999 in the map of scans 1800-2999 (`mapfuse localize`), as the test does.

Run from the repository root:
  PYTHONPATH=src python bench/suites/localize_aces.py [--out /tmp/mapfuse_bench_localize]
Prints the relation error of the localised track, the odometry's on the same relations, failures, inliers
and the distance to the mapping's own poses.
"""

from __future__ import annotations

import argparse
import bz2
import dataclasses
import json
import os
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
DATA = Path(os.environ.get("MAPFUSE_DATA", REPO.parent / "shared" / "data")) / "laser2d_radish_freiburg_slam_eval"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="/tmp/mapfuse_bench_localize")
    ap.add_argument("--scans", type=int, default=3000)
    ap.add_argument("--start", type=int, default=2000)
    ap.add_argument("--map-from", type=int, default=1800)
    ap.add_argument("--config", help="an Odometry2DConfig YAML for `mapfuse localize --config` (ablations)")
    ap.add_argument("--odom-lines", action="store_true", help="keep the log's ODOM messages (the test has none)")
    args = ap.parse_args()
    from mapfuse.cli.main import main as cli
    from mapfuse.core.se2 import planar_to_se3
    from mapfuse.core.trajectory import Trajectory
    from mapfuse.eval.relations import read_relations, relation_metric
    from mapfuse.io import write_cloud
    from mapfuse.mapping.config import MapConfig
    from mapfuse.mapping.planar.mapper import map_laser_log
    from mapfuse.mapping.planar.outputs import map_cloud_2d
    from mapfuse.mapping.sources.sequences import read_carmen

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log = read_carmen(DATA / "aces.clf.bz2").subset(slice(0, args.scans))
    rel = read_relations(DATA / "aces.relations")
    res = map_laser_log(log, MapConfig())
    kf = res.odometry.keyframes
    one_pass = dataclasses.replace(res, odometry=dataclasses.replace(res.odometry, keyframes=kf[kf >= args.map_from]))
    write_cloud(out / "prior.ply", map_cloud_2d(one_pass, 0.05))
    # the scans from --start on as their own log (real lines); with --odom-lines the ODOM messages between them too
    lines, k = [], 0
    with bz2.open(DATA / "aces.clf.bz2", "rt") as fh:
        for line in fh:
            if line.startswith("FLASER"):
                if args.start <= k < args.scans:
                    lines.append(line)
                k += 1
            elif line.startswith("ODOM") and args.odom_lines and args.start <= k < args.scans:
                lines.append(line)
    (out / "part.clf").write_text("".join(lines))
    x, y, yaw = res.poses[args.start]
    rc = cli(["localize", "--map", str(out / "prior.ply"), str(out / "part.clf"), "--initial", str(x + 0.4),
              str(y - 0.3), str(yaw + 0.08), "--search-radius", "1.0", "-o", str(out / "loc"), "--overwrite"]
             + (["--config", args.config] if args.config else []))
    m = json.loads((out / "loc" / "metrics.json").read_text())
    tum = np.loadtxt(out / "loc" / "trajectory.tum")
    ref = res.poses[args.start:args.scans]
    d = np.hypot(tum[:, 1] - ref[:, 0], tum[:, 2] - ref[:, 1])
    sub = log.subset(slice(args.start, args.scans))
    r = rel[(rel[:, 0] >= sub.stamps[0]) & (rel[:, 1] <= sub.stamps[-1])]
    yaw_l = 2 * np.arctan2(tum[:, 6], tum[:, 7])
    loc = relation_metric(Trajectory(tum[:, 0], planar_to_se3(np.column_stack([tum[:, 1], tum[:, 2], yaw_l]))), r)
    odo = relation_metric(Trajectory(log.stamps, planar_to_se3(res.odometry_poses)), r)
    print(f"rc {rc} load {os.getloadavg()[0]:.1f} failed {m['events']['registration_failed']} of {len(tum)} "
          f"gated {m['events']['correction_gated']} inliers median {m['inlier_fraction']['median']:.3f} distance to the mapping's poses median {np.median(d):.3f} "
          f"max {d.max():.3f} m")
    print(f"relations ({loc.matched}): localised {loc.translation['mean_m']:.4f} m {loc.rotation['mean_deg']:.3f} deg; "
          f"odometry {odo.translation['mean_m']:.4f} m {odo.rotation['mean_deg']:.3f} deg")
    return 0


if __name__ == "__main__":
    sys.exit(main())
