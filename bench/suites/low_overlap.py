"""Low-overlap pairs without sensor positions (issue 10, item 6): how often the global stage finds the
pose, how often it trusts it, and whether it ever trusts a wrong one.

    python bench/suites/low_overlap.py [--poses 5] [--scale] [--clique greedy|full] [--only bunny|lidar|scanners]
                                [--distances 20 21 22] [--kiss]

Pairs from the real data: bun090 -> bun000 and bun270 -> bun000 (side scans 90 deg apart), crops of the
LiDAR pair cut by two half-spaces so that 15-30 % of the source's points lie within 2 voxels of the target
(5 % by area: the overlap is the strip next to the sensor, where the points crowd), and "scanner crops": what
two scanners of 12 m reach would see from 20 / 21 / 22 m apart (18-26 %, 12-18 %, 5-10 % overlap by area),
on three lines through the sensor. Poses are random
rotations (any angle) and translations of the source; success: < 2 deg and < 2 voxels from the reference.
The bunny reference is bun.conf's pose refined by plane-to-plane ICP (2 mm voxels, 5 mm window): for
bun270 the data settle 2.1 deg away from bun.conf's pose (printed), which would otherwise count every
answer as wrong. ``--clique full`` runs the full-graph clique search (top-k matches, max_clique.py);
``--kiss`` runs KISS-Matcher on the same poses (its voxel: the target's RMS radius / 30, as mapfuse's).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # bench/: harness, peers, suites
from harness import pin_threads  # noqa: E402

pin_threads()

import numpy as np  # noqa: E402
import peers  # noqa: E402
from suites.registration import DATA, bunny_pose  # noqa: E402

from mapfuse.core import transforms as tf
from mapfuse.io import read_cloud  # noqa: E402
from mapfuse.registration import register, register_global  # noqa: E402
from mapfuse.synthetic.simulate import random_similarity  # noqa: E402


def lidar_crop(overlap_lo=0.15, overlap_hi=0.30):
    """The LiDAR source and target cut by two half-spaces along x (target frame) so that the source's
    overlap with the target is within [lo, hi]: the source keeps x > median, the target x < median + w,
    w searched for the overlap."""
    d = DATA / "lidar_pair_koide_gicp/small_gicp"
    src, tgt = read_cloud(d / "source.ply").points, read_cloud(d / "target.ply").points
    T = np.loadtxt(d / "T_target_source.txt")
    from mapfuse.geometry.neighbors import NeighborIndex

    s_t = tf.apply(T, src)
    cut = float(np.median(s_t[:, 0]))
    s_keep = src[s_t[:, 0] > cut]
    for w in np.linspace(0.5, 30.0, 60):
        t_keep = tgt[tgt[:, 0] < cut + w]
        _, d2 = NeighborIndex(t_keep).nearest(tf.apply(T, s_keep))
        ov = float((d2 <= 0.5 ** 2).mean())
        if overlap_lo <= ov <= overlap_hi:
            return s_keep, t_keep, T, 0.25, ov
    raise RuntimeError("no crop with the requested overlap")


def scanner_crops(distance, angle, reach=12.0):
    """What two scanners of ``reach`` m (horizontal) would see from ``distance`` m apart, cut from the LiDAR
    pair around two positions on a line through its sensor at ``angle`` rad (target frame); occlusion is
    not simulated. Returns the crops, the reference and their overlap by area (0.25 m voxels within 0.5 m)."""
    from mapfuse.geometry.neighbors import NeighborIndex
    from mapfuse.geometry.voxel import voxel_downsample

    d = DATA / "lidar_pair_koide_gicp/small_gicp"
    src, tgt = read_cloud(d / "source.ply").points, read_cloud(d / "target.ply").points
    T = np.loadtxt(d / "T_target_source.txt")
    u = np.array([np.cos(angle), np.sin(angle), 0.0]) * distance / 2.0
    s_t = tf.apply(T, src)
    s, t = src[np.linalg.norm((s_t + u)[:, :2], axis=1) < reach], tgt[np.linalg.norm((tgt - u)[:, :2], axis=1) < reach]
    _, d2 = NeighborIndex(voxel_downsample(t, 0.25)).nearest(voxel_downsample(tf.apply(T, s), 0.25))
    return s, t, T, float((d2 <= 0.5 ** 2).mean())


def area_overlap(src, tgt, T, voxel):
    """The source's voxels within 2 voxels of the target's, aligned (the overlap by area)."""
    from mapfuse.geometry.neighbors import NeighborIndex
    from mapfuse.geometry.voxel import voxel_downsample

    _, d2 = NeighborIndex(voxel_downsample(tgt, voxel)).nearest(voxel_downsample(tf.apply(T, src), voxel))
    return float((d2 <= (2 * voxel) ** 2).mean())


def pairs(only: str | None = None, distances=(20.0, 21.0, 22.0)):
    b = DATA / "stanford_bunny_scans/data"
    T0 = tf.invert(bunny_pose("bun000.ply"))
    out = {}
    for name in ("bun090.ply", "bun270.ply") if only in (None, "bunny") else ():
        src, tgt = read_cloud(b / name).points, read_cloud(b / "bun000.ply").points
        T_conf = T0 @ bunny_pose(name)
        T_ref = register(src, tgt, "plane2plane", init=T_conf, voxel_size=0.002,
                         max_correspondence_distance=0.005).T_target_source
        e = tf.transform_errors(T_ref, T_conf)
        print(f"{name[:-4]}: refined reference {e['rotation_error_deg']:.2f} deg / {1e3 * e['translation_error']:.1f} mm "
              "from bun.conf")
        out[f"{name[:-4]}->bun000"] = (src, tgt, T_ref, 0.002)
    if only in (None, "lidar"):
        s, t, T, voxel, ov = lidar_crop()
        # 15-30 % of the raw points, but they crowd near the sensor: by area the overlap is far smaller
        out[f"lidar half-space crops ({ov:.0%} of the points, {area_overlap(s, t, T, 0.25):.0%} by area)"] = (s, t, T, voxel)
    if only in (None, "scanners"):
        for dist in distances:
            for ang in (0.0, 1.6, 3.1):
                s, t, T, ov = scanner_crops(dist, ang)
                out[f"lidar scanners {dist:g} m apart, line {ang:g} rad ({ov:.0%} overlap by area)"] = (s, t, T, 0.25)
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--poses", type=int, default=5)
    ap.add_argument("--scale", action="store_true")
    ap.add_argument("--clique", choices=("greedy", "full"), default="greedy")
    ap.add_argument("--only", choices=("bunny", "lidar", "scanners"))
    ap.add_argument("--distances", type=float, nargs="+", default=[20.0, 21.0, 22.0],
                    help="scanner crops: distances between the two virtual scanners (m)")
    ap.add_argument("--kiss", action="store_true")
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores, clique search {args.clique}")
    for name, (src, tgt, T_gt, voxel) in pairs(args.only, args.distances).items():
        rng = np.random.default_rng(0)
        extent = float(np.linalg.norm(tgt.max(0) - tgt.min(0)))
        gvoxel = float(np.sqrt(np.mean(np.sum((tgt - tgt.mean(0)) ** 2, axis=1)))) / 30.0
        km = peers.kiss_matcher_global(gvoxel) if args.kiss else None
        found = trusted = wrong_trusted = km_found = 0
        times, cpu, km_times, errs = [], [], [], []
        for _ in range(args.poses):
            P = random_similarity(rng, np.pi, extent, (0.2, 5.0) if args.scale else (1.0, 1.0))
            moved = tf.apply(P, src)
            t0, c0 = time.perf_counter(), time.process_time()
            g = register_global(moved, tgt, with_scale=args.scale, clique_search=args.clique)
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            e = tf.transform_errors(g.T_target_source @ P, T_gt)
            errs.append(f"{e['rotation_error_deg']:.1f} deg / {e['translation_error']:.2f}")
            ok = e["rotation_error_deg"] < 2.0 and e["translation_error"] < 2 * g.voxel_size_target
            found += ok
            trusted += g.trustworthy
            wrong_trusted += g.trustworthy and not ok
            if km is not None:
                t0 = time.perf_counter()
                ek = tf.transform_errors(km(moved, tgt) @ P, T_gt)
                km_times.append(time.perf_counter() - t0)
                km_found += ek["rotation_error_deg"] < 2.0 and ek["translation_error"] < 2 * g.voxel_size_target
        print(f"{name}: found {found}/{args.poses}, trusted {trusted}, trusted wrong {wrong_trusted}, "
              f"median {np.median(times):.2f} s (cpu {np.median(cpu):.2f} s); errors {', '.join(errs)}")
        if km is not None:
            print(f"{name}, KISS-Matcher: found {km_found}/{args.poses}, median {np.median(km_times):.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
