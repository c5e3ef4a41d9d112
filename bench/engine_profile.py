"""Where one fine-registration call spends its time, stage by stage, against small_gicp's stages.

    PYTHONPATH=src python bench/engine_profile.py [--data lidar] [--repeats 9]

One thread, CPU time (``time.process_time``) medians: on a shared machine CPU time scatters far less
than wall time. The table in BENCHMARKS.md (issue 10) came from this script.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import pin_threads  # noqa: E402

pin_threads(1)

import numpy as np  # noqa: E402
import small_gicp  # noqa: E402

from mapfuse import transforms as tf  # noqa: E402
from mapfuse.registration import PreparedCloud, register  # noqa: E402
from mapfuse.registration.downsample import voxel_downsample  # noqa: E402
from run import pairs  # noqa: E402


def cpu_ms(fn, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.process_time()
        fn()
        ts.append(time.process_time() - t0)
    return 1e3 * sorted(ts)[len(ts) // 2]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="lidar", choices=["lidar", "bunny bun045->bun000", "bunny top3->bun000"])
    ap.add_argument("--repeats", type=int, default=9)
    args = ap.parse_args()
    src, tgt, T_gt, voxel, max_dist = pairs()[args.data]
    init = tf.make_transform(tf.so3_exp(np.radians(5.0) * np.array([0.6, 0.8, 0.0])),
                             [3 * voxel, -2 * voxel, 2 * voxel]) @ T_gt
    n = args.repeats
    down = voxel_downsample(src, voxel)

    def surface():
        pc = PreparedCloud(down, num_threads=1)
        pc.covariances
        return pc

    def gicp_surface():
        pc = PreparedCloud(down, num_threads=1)
        pc.gicp_covariances(1e-3)

    ps = PreparedCloud.prepare(src, voxel, num_threads=1)
    pt = PreparedCloud.prepare(tgt, voxel, num_threads=1)
    for pc in (ps, pt):
        pc.gicp_covariances(1e-3)
        pc.normals
    q = tf.apply(tf.translation_matrix(-pt.offset) @ T_gt @ tf.translation_matrix(ps.offset), ps.points)
    rows = [
        ("mapfuse voxel grid (source)", cpu_ms(lambda: voxel_downsample(src, voxel), n)),
        ("mapfuse tree + k-NN covariances (source)", cpu_ms(surface, n)),
        ("mapfuse + eigen / normals / GICP covariances", cpu_ms(gicp_surface, n)),
        ("mapfuse nearest search (one iteration's)", cpu_ms(lambda: pt.tree.nearest(q), n)),
        ("mapfuse register GICP, prepared clouds", cpu_ms(lambda: register(ps, pt, "gicp", init=init,
                                                                           max_correspondence_distance=max_dist,
                                                                           num_threads=1), n)),
        ("mapfuse register GICP, raw clouds", cpu_ms(lambda: register(src, tgt, "gicp", init=init, voxel_size=voxel,
                                                                      max_correspondence_distance=max_dist,
                                                                      num_threads=1), n)),
    ]
    sd = small_gicp.voxelgrid_sampling(src, voxel, 1)
    td = small_gicp.voxelgrid_sampling(tgt, voxel, 1)
    tt = small_gicp.KdTree(td, 1)
    small_gicp.estimate_covariances(sd, small_gicp.KdTree(sd, 1), 10, 1)
    small_gicp.estimate_covariances(td, tt, 10, 1)
    res = small_gicp.align(td, sd, tt, init, "GICP", max_correspondence_distance=max_dist, num_threads=1,
                           max_iterations=50)
    rows += [
        ("small_gicp voxel grid (source)", cpu_ms(lambda: small_gicp.voxelgrid_sampling(src, voxel, 1), n)),
        ("small_gicp preprocess_points k=10 (source)", cpu_ms(lambda: small_gicp.preprocess_points(src, voxel, 10, 1), n)),
        (f"small_gicp align GICP, prepared ({res.iterations} iterations)",
         cpu_ms(lambda: small_gicp.align(td, sd, tt, init, "GICP", max_correspondence_distance=max_dist,
                                         num_threads=1, max_iterations=50), n)),
        ("small_gicp align GICP, raw points", cpu_ms(lambda: small_gicp.align(
            tgt, src, init, registration_type="GICP", downsampling_resolution=voxel, voxel_resolution=max_dist,
            max_correspondence_distance=max_dist, num_threads=1, max_iterations=50), n)),
    ]
    print(f"{args.data}: {len(ps)} / {len(pt)} points after the {voxel} voxel; load average {os.getloadavg()[0]:.1f}")
    for label, ms in rows:
        print(f"| {label} | {ms:.2f} ms CPU |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
