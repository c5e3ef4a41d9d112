"""georef without a rough fix on the drone maps of tests/fleet_cases.py, with and without the moving map's up.

    python bench/diagnostics/georef_up.py [--seeds 1,2,3,4,5,6] [--modes rigid,scale] [--json bench/results/georef_up.json]

Each seed: a drone flight 60 ft over a random spot of the real urban tile (lidar_urban_las_pdal/4_6_crop.las), its
metric map turned by a random rotation, its trajectory drifting (fleet_cases.drone_job, no initial guess). Run as
``georef`` runs it, rigid (--no-scale) and with an unknown scale, plain and with ``source_up`` (the CLI's --up): the
moving map's up as a VIO knows it, here its first pose's orientation against the ground truth's (so the drift makes
it a little off). Right: the corrected trajectory's RMSE < 2 ft (with a rough fix: 0.11 ft); trusted wrong: trusted
and not right.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests"))  # fleet_cases: the cases the tests build

from fleet_cases import drone_job, read_urban  # noqa: E402

from mapfuse.core.errors import RegistrationError  # noqa: E402
from mapfuse.io import read_cloud, read_trajectory  # noqa: E402
from mapfuse.jobs.georef import GeorefConfig, georeference  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
RIGHT_FT = 2.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="1,2,3,4,5,6")
    ap.add_argument("--modes", default="rigid,scale")
    ap.add_argument("--ups", default="no,yes", help="no: plain, yes: with source_up (no alone runs on older code)")
    ap.add_argument("--json", default="bench/results/georef_up.json")
    args = ap.parse_args()
    ref = read_urban(DATA)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in map(int, args.seeds.split(",")):
            job = Path(tmp) / f"job{seed}"
            drone_job(ref, seed, job, with_init=False)
            mov, traj, gt = read_cloud(job / "map.ply"), read_trajectory(job / "traj.tum"), read_trajectory(job / "gt.tum")
            up = traj.poses[0][:3, :3] @ gt.poses[0][:3, :3].T @ np.array([0.0, 0.0, 1.0])
            for mode in args.modes.split(","):
                for with_up in [u == "yes" for u in args.ups.split(",")]:
                    g = {"source_up": [float(x) for x in up]} if with_up else {}
                    t0 = time.perf_counter()
                    row = {"seed": seed, "mode": mode, "up": with_up}
                    try:
                        r = georeference(ref, mov, traj, gt, None, GeorefConfig(with_scale=mode == "scale", global_config=g))
                        rmse = r.metrics["trajectory"]["corrected"]["rmse_m"]
                        row.update(trusted=True, right=rmse < RIGHT_FT, rmse_ft=rmse, scale=r.scale)
                    except RegistrationError as exc:
                        row.update(trusted=False, right=False, reason=str(exc)[:200])
                    row["time_s"] = time.perf_counter() - t0
                    rows.append(row)
                    print(json.dumps(row), file=sys.stderr, flush=True)
    print("| mode | --up | solved | refused | trusted wrong | median time [s] |")
    print("|---|---|---|---|---|---|")
    for mode in args.modes.split(","):
        for with_up in [u == "yes" for u in args.ups.split(",")]:
            sel = [r for r in rows if r["mode"] == mode and r["up"] == with_up]
            print(f"| {mode} | {'yes' if with_up else 'no'} | {sum(r['right'] for r in sel)}/{len(sel)} | "
                  f"{sum(not r['trusted'] for r in sel)} | {sum(r['trusted'] and not r['right'] for r in sel)} | "
                  f"{np.median([r['time_s'] for r in sel]):.1f} |")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps({"command": " ".join(sys.argv), "rows": rows}, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
