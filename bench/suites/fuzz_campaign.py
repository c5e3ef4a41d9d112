"""A longer, random (not derandomised) run of the reader property tests than CI does.

    PYTHONPATH=src:tests python bench/suites/fuzz_campaign.py [--examples 150] [--only ply_binary,las]

Same seeds, mutations and checks as tests/io/test_readers_fuzz.py (typed errors only, deadline per example,
traced allocation bounded by a multiple of the file size); prints one line per reader and stops at the
first failure with Hypothesis's minimal example. The native-decoder formats (laz, e57) run in-process here:
run them alone (--only laz) so an abort ends only this script.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path[:0] = [str(REPO / "src"), str(REPO / "tests")]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--examples", type=int, default=150)
    ap.add_argument("--only", help="comma-separated reader names")
    args = ap.parse_args()
    import test_readers_fuzz as t
    from fuzzing import run_property

    work = Path(tempfile.mkdtemp(prefix="mapfuse-fuzz-"))

    class Factory:
        def mktemp(self, name):
            d = work / name
            d.mkdir()
            return d

    seeds = t.seeds.__wrapped__(Factory(), REPO.parent / "shared" / "data")
    names = args.only.split(",") if args.only else [n for n in seeds if n not in ("laz", "e57")]
    total = 0
    for name in names:
        reader, seed, header_len, text_header = seeds[name]
        d = work / f"run-{name}"
        d.mkdir()
        t0 = time.perf_counter()
        run_property(reader, seed, d, header_len, text_header, args.examples, derandomize=False)
        total += args.examples
        print(f"{name:24s} {args.examples} mutations ok  {time.perf_counter() - t0:6.1f} s", flush=True)
    print(f"{total} mutated files, every one read or refused with a mapfuse error")


if __name__ == "__main__":
    main()
