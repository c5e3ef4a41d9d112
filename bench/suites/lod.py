"""Level-of-detail benchmarks: octree build throughput and peak memory, viewer traversal per zoom level.

    python bench/suites/lod.py build --points 10000000 --input npy [--format potree copc] [--json FILE]
    python bench/suites/lod.py build --points 100000000 --input npy          # the out-of-core demonstration
    python bench/suites/lod.py viewer --points 10000000 [--json FILE]        # figure 10's three zoom levels

Input maps are the real building of lidar_urban_las_pdal/sample_c.las repeated with jitter (as the
issue allows for size tests), written to a temporary file first (npy or las), so the build streams it
from disk. The build runs in a fresh interpreter whose peak RSS is reported. The machine's load average
is recorded with every number: on a shared machine the times are upper bounds.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "src"))
DATA = Path(os.environ.get("MAPFUSE_DATA", ROOT.parent / "shared" / "data"))
GEN_CHUNK = 5_000_000


def base_records() -> np.ndarray:
    from mapfuse.lod.source import LasSource

    return np.concatenate(list(LasSource(DATA / "lidar_urban_las_pdal/sample_c.las", 10 ** 6).chunks()))


def jittered(base: np.ndarray, start: int, stop: int, seed: int = 15) -> np.ndarray:
    from mapfuse.lod.records import take

    rec = take(base, np.arange(start, stop) % len(base))
    rng = np.random.default_rng([seed, start])
    for axis, sigma in (("x", 0.3), ("y", 0.3), ("z", 0.05)):
        rec[axis] += rng.normal(0.0, sigma, len(rec))
    return rec


def write_input(path: Path, n: int, kind: str) -> None:
    base = base_records()
    if kind == "npy":
        with open(path, "wb") as fh:
            np.lib.format.write_array_header_1_0(fh, {"descr": "<f8", "fortran_order": False, "shape": (n, 4)})
            for s in range(0, n, GEN_CHUNK):
                rec = jittered(base, s, min(n, s + GEN_CHUNK))
                np.column_stack([rec["x"], rec["y"], rec["z"], rec["intensity"]]).astype("<f8").tofile(fh)
    elif kind == "las":
        import laspy

        header = laspy.LasHeader(point_format=3, version="1.2")
        header.offsets = np.floor(base_records_xyz(base).min(axis=0))
        header.scales = np.full(3, 0.001)
        with laspy.open(str(path), mode="w", header=header) as w:
            for s in range(0, n, GEN_CHUNK):
                rec = jittered(base, s, min(n, s + GEN_CHUNK))
                pts = laspy.ScaleAwarePointRecord.zeros(len(rec), header=header)
                pts.x, pts.y, pts.z = rec["x"], rec["y"], rec["z"]
                for f in ("intensity", "classification", "red", "green", "blue"):
                    pts[f] = rec[f]
                pts.point_source_id = rec["label"]
                w.write_points(pts)
    else:
        raise SystemExit(f"unknown input kind {kind}")


def base_records_xyz(rec):
    return np.column_stack([rec["x"], rec["y"], rec["z"]])


CHILD = """
import json, resource, sys, time
def peak_mb():
    # VmHWM is this process's own peak; ru_maxrss would include the parent's RSS at fork (the input writer)
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
sys.path.insert(0, {src!r})
from mapfuse.lod import LodConfig
from mapfuse.lod.output import write_lod
t = time.perf_counter()
res = write_lod({inp!r}, {out!r}, tuple({formats!r}), LodConfig())
dt = time.perf_counter() - t
print(json.dumps({{"seconds": dt, "points": res.points, "nodes": res.nodes, "leaves": res.leaves,
                  "depth": res.depth, "partitions": res.partitions, "stored_points": res.stored_points,
                  "cpu_s": resource.getrusage(resource.RUSAGE_SELF).ru_utime + resource.getrusage(resource.RUSAGE_SELF).ru_stime,
                  "peak_rss_mb": peak_mb()}}))
"""


def bench_build(n: int, kind: str, formats: list[str], workdir: str | None) -> dict:
    with tempfile.TemporaryDirectory(prefix="mapfuse-lod-bench-", dir=workdir) as tmp:
        inp = Path(tmp) / f"map.{kind}"
        t = time.perf_counter()
        write_input(inp, n, kind)
        gen_s = time.perf_counter() - t
        # warm the numba cache so compile time is not counted as build time
        warm = CHILD.format(src=str(ROOT / "src"), inp=str(inp) if n <= 10 ** 6 else str(inp),
                            out=str(Path(tmp) / "warm"), formats=formats)
        if n > 10 ** 6:
            small = Path(tmp) / f"small.{kind}"
            write_input(small, 100_000, kind)
            warm = warm.replace(repr(str(inp)), repr(str(small)))
        subprocess.run([sys.executable, "-c", warm], check=True, capture_output=True)
        load_before = os.getloadavg()
        r = subprocess.run([sys.executable, "-c", CHILD.format(src=str(ROOT / "src"), inp=str(inp),
                                                              out=str(Path(tmp) / "out"), formats=formats)],
                           capture_output=True, text=True)
        if r.returncode != 0:
            raise SystemExit(r.stderr)
        res = json.loads(r.stdout.strip().splitlines()[-1])
        sizes = {p.name: p.stat().st_size for p in (Path(tmp) / "out").iterdir()}
    res.update({"case": "build", "input": kind, "formats": formats, "input_write_s": gen_s,
                "mpoints_per_s": res["points"] / res["seconds"] / 1e6, "output_bytes": sizes,
                "loadavg_before": load_before, "loadavg_after": os.getloadavg(), "cpus": os.cpu_count()})
    return res


def bench_viewer(n: int, workdir: str | None) -> dict:
    """Traversal time and nodes chosen at three zoom levels (all nodes, ~45 %, ~2 %) in headless Chromium."""
    import threading

    from playwright.sync_api import sync_playwright

    from mapfuse.lod.output import write_lod
    from mapfuse.viewer import export_viewer
    from mapfuse.viewer.server import make_server

    base = base_records()
    with tempfile.TemporaryDirectory(prefix="mapfuse-view-bench-", dir=workdir) as tmp:
        rec = np.concatenate([jittered(base, s, min(n, s + GEN_CHUNK)) for s in range(0, n, GEN_CHUNK)])
        result = write_lod(rec, Path(tmp) / "lod", ("potree",))
        del rec
        # a point budget of 1 point keeps the page from loading nodes: only the traversal is timed
        export_viewer(Path(tmp) / "site", Path(tmp) / "lod", None, "bench", 1)
        server = make_server(Path(tmp) / "site", port=0)
        threading.Thread(target=server.serve_forever, daemon=True).start()
        url = f"http://127.0.0.1:{server.server_address[1]}/"
        levels = []
        budget = result.stored_points
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path="/usr/bin/chromium", args=[
                "--no-sandbox", "--use-gl=swiftshader", "--enable-unsafe-swiftshader",
                "--disable-background-networking", "--disable-component-update"])
            page = browser.new_page(viewport={"width": 1280, "height": 720})
            page.goto(url)
            page.wait_for_function("window.mapfuse && window.mapfuse.stats.frames > 1", timeout=120_000)
            total = page.evaluate("window.mapfuse.stats.totalNodes")
            for name, share in (("full", 1.0), ("about 45 %", 0.45), ("about 2 %", 0.02)):
                # the camera stays at the overview; the screen-space error threshold picks the level
                lo, hi = -4.0, 3.0  # log10 of the threshold in pixels
                best = None
                for _ in range(30):
                    mid = (lo + hi) / 2
                    r = page.evaluate(f"window.mapfuse.traversalBench(3, {budget}, {10 ** mid})")
                    if best is None or abs(r["nodes"] - share * total) < abs(best[1]["nodes"] - share * total):
                        best = (10 ** mid, r)
                    if r["nodes"] > share * total:
                        lo = mid
                    else:
                        hi = mid
                    if share == 1.0 and r["nodes"] == total:
                        break
                page.evaluate(f"window.mapfuse.traversalBench(100, {budget}, {best[0]})")  # warm-up (JIT)
                trials = [page.evaluate(f"window.mapfuse.traversalBench(1000, {budget}, {best[0]})") for _ in range(5)]
                r = trials[0]
                levels.append({"level": name, "sse_px": best[0], "nodes": r["nodes"], "node_share": r["nodes"] / total,
                               "points": r["points"], "point_share": r["points"] / budget,
                               "traversal_ms": float(np.median([t["ms"] for t in trials])),
                               "traversal_ms_trials": [t["ms"] for t in trials]})
            browser.close()
        server.shutdown()
    full = levels[0]["traversal_ms"]
    for lv in levels:
        lv["traversal_ratio_to_full"] = lv["traversal_ms"] / full
    return {"case": "viewer", "points": result.points, "nodes": result.nodes, "levels": levels,
            "loadavg": os.getloadavg(), "renderer": "chromium + SwiftShader (software WebGL2)"}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("case", choices=("build", "viewer"))
    p.add_argument("--points", type=int, default=10_000_000)
    p.add_argument("--input", choices=("npy", "las"), default="npy")
    p.add_argument("--format", nargs="+", default=["potree"], choices=("potree", "copc"))
    p.add_argument("--workdir", help="where temporary inputs and outputs go (default: system temp)")
    p.add_argument("--json", help="append the result as one JSON line to this file")
    a = p.parse_args()
    res = bench_build(a.points, a.input, a.format, a.workdir) if a.case == "build" else bench_viewer(a.points, a.workdir)
    line = json.dumps(res)
    print(line)
    if a.json:
        with open(a.json, "a") as fh:
            fh.write(line + "\n")


if __name__ == "__main__":
    main()
