"""The common (wide-overlap) rigid global path, unchanged by low-overlap work? Prints the first row of the pose
and the median CPU time of 3 rigid ``register_global`` calls on the LiDAR pair and bun045 -> bun000; run it
with two source trees to compare, e.g.

    for src in /tmp/base/src src; do PYTHONPATH=$src python bench/global_common_path.py; done
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import pin_threads  # noqa: E402

pin_threads()

import numpy as np  # noqa: E402

from mapfuse.io import read_cloud  # noqa: E402
from mapfuse.registration import register_global  # noqa: E402
from run import DATA  # noqa: E402


def main() -> int:
    d = DATA / "lidar_pair_koide_gicp/small_gicp"
    b = DATA / "stanford_bunny_scans/data"
    pairs = {"lidar": (read_cloud(d / "source.ply").points, read_cloud(d / "target.ply").points),
             "bun045": (read_cloud(b / "bun045.ply").points, read_cloud(b / "bun000.ply").points)}
    for name, (s, t) in pairs.items():
        g = register_global(s, t, with_scale=False)
        cpu = []
        for _ in range(3):
            c0 = time.process_time()
            register_global(s, t, with_scale=False)
            cpu.append(time.process_time() - c0)
        print(name, np.round(g.T_target_source, 6).tolist()[0], g.trustworthy, f"cpu median {np.median(cpu):.3f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
