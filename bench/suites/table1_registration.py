"""The digital-twin paper's Table I protocol on the shared real LiDAR sequences: each keyframe registered to the
one before it, mean time per cloud and mean err_t = |t - t*|, err_r = acos((tr(R R*^-1) - 1) / 2) against the
reference relative pose (FAST-LIO2 + SC-PGO's optimised poses, locally good to about 2 cm), mapfuse's FGICP
and GICP next to small_gicp's GICP and VGICP, each with its own defaults, from the identity (keyframes are
0.19 m and a median 7 deg apart). The paper reports 30 ms / 0.01 m / 0.075 deg on its own data (GPS reference).

    python bench/suites/table1_registration.py [--sequences hku2 hkumb] [--step 1] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "bench"))
DATA = Path(os.environ.get("MAPFUSE_DATA", ROOT.parent / "shared" / "data"))

from harness import THREADS, pin_threads  # noqa: E402

pin_threads()


def load(seq: str):
    from mapfuse.io import read_cloud, read_trajectory

    d = DATA / "lidar3d_fastlio_keyframes" / seq
    ref = read_trajectory(d / "optimized_poses.txt", "kitti")
    scans = sorted((d / "Scans").glob("*.pcd"))
    return [read_cloud(f).points for f in scans], ref.poses


def errors(T: np.ndarray, T_ref: np.ndarray) -> tuple[float, float]:
    err_t = float(np.linalg.norm(T[:3, 3] - T_ref[:3, 3]))
    c = (np.trace(T[:3, :3] @ T_ref[:3, :3].T) - 1.0) / 2.0
    return err_t, float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def methods():
    import small_gicp

    from mapfuse.registration import register

    out = {
        "mapfuse fgicp": lambda s, t: register(s, t, "fgicp", num_threads=THREADS).T_target_source,
        "mapfuse gicp": lambda s, t: register(s, t, "gicp", num_threads=THREADS).T_target_source,
    }
    for kind in ("GICP", "VGICP"):
        out[f"small_gicp {kind}"] = (lambda k: lambda s, t: np.asarray(
            small_gicp.align(t, s, np.eye(4), registration_type=k, num_threads=THREADS).T_target_source))(kind)
    return out


def run(seqs: list[str], step: int) -> dict:
    table = {}
    for seq in seqs:
        clouds, poses = load(seq)
        pairs = [(k, k + step) for k in range(0, len(clouds) - step, step)]
        for name, fn in methods().items():
            fn(clouds[1], clouds[0])  # warm-up (compiled kernels)
            times, et, er, failed = [], [], [], 0
            for a, b in pairs:
                T_ref = np.linalg.inv(poses[a]) @ poses[b]  # T_a_b: scan b into scan a's frame
                t0 = time.perf_counter()
                try:
                    T = fn(clouds[b], clouds[a])
                except Exception:  # a registration that refuses counts as failed, never as a result
                    failed += 1
                    continue
                times.append(time.perf_counter() - t0)
                e_t, e_r = errors(T, T_ref)
                et.append(e_t)
                er.append(e_r)
            table[f"{seq} / {name}"] = {
                "pairs": len(pairs), "failed": failed, "mean_ms": 1e3 * float(np.mean(times)),
                "mean_err_t_m": float(np.mean(et)), "mean_err_r_deg": float(np.mean(er)),
                "median_err_t_m": float(np.median(et)), "median_err_r_deg": float(np.median(er)),
                "worst_err_t_m": float(np.max(et)), "worst_err_r_deg": float(np.max(er))}
            print(seq, name, {k: round(v, 4) if isinstance(v, float) else v for k, v in table[f"{seq} / {name}"].items()},
                  flush=True)
    return table


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sequences", nargs="+", default=["hku2", "hkumb"])
    p.add_argument("--step", type=int, default=1, help="register keyframe k + step to keyframe k")
    p.add_argument("--json", default=str(ROOT / "bench/results/table1_registration.json"))
    args = p.parse_args()
    table = run(args.sequences, args.step)
    print("\n| sequence / method | pairs | failed | mean time [ms] | mean err_t [m] | mean err_r [deg] | "
          "median err_t [m] | median err_r [deg] |\n|---|---|---|---|---|---|---|---|")
    for name, r in table.items():
        print(f"| {name} | {r['pairs']} | {r['failed']} | {r['mean_ms']:.1f} | {r['mean_err_t_m']:.4f} | "
              f"{r['mean_err_r_deg']:.3f} | {r['median_err_t_m']:.4f} | {r['median_err_r_deg']:.3f} |")
    print("| the digital-twin paper, Table I (own data, GPS reference) | | | 30 | 0.01 | 0.075 | | |")
    Path(args.json).write_text(json.dumps({"threads": THREADS, "loadavg": os.getloadavg(), "table": table},
                                          indent=1) + "\n")


if __name__ == "__main__":
    main()
