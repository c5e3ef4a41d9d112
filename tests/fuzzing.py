"""Hypothesis property run shared by test_readers_fuzz.py (and its LAZ subprocess): mutate a real file by a
truncation, byte flips, deletions or header edits; the reader must return or raise a mapfuse error, within a
deadline per example and allocating at most a small multiple of the file size (tracemalloc)."""

from __future__ import annotations

import re
import struct
import tracemalloc
from datetime import timedelta
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mapfuse.core.errors import MapfuseError

DEADLINE_S = 10.0  # per example: a hang (minutes on main) fails; a loaded 2-core CI box still passes
ALLOCATION_FACTOR = 12  # peak traced bytes <= factor x file size + the constant below
ALLOCATION_CONSTANT = 32 << 20
INTERESTING = [0, 1, -1, 2, 255, 65535, 2**31 - 1, 2**31, 2**32 - 1, 10**8, 10**18]


def _text_header_edit(data, raw: bytes, header_len: int) -> bytes:
    head = raw[:header_len]
    numbers = [m for m in re.finditer(rb"-?\d+(\.\d+)?", head)]
    lines = [m for m in re.finditer(rb"[^\n]*\n", head)]
    if data.draw(st.booleans(), "edit a number") and numbers:
        m = data.draw(st.sampled_from(numbers), "number")
        value = int(float(m.group())) if m.group() else 0
        new = data.draw(st.sampled_from([value - 1, value + 1, value * 2] + INTERESTING + ["nan", "1e309", "x"]))
        return raw[:m.start()] + str(new).encode() + raw[m.end():]
    m = data.draw(st.sampled_from(lines), "line")
    if data.draw(st.booleans(), "delete or duplicate"):
        return raw[:m.start()] + raw[m.end():]
    return raw[:m.end()] + m.group() + raw[m.end():]


def _binary_header_edit(data, raw: bytes, header_len: int) -> bytes:
    pos = data.draw(st.integers(0, max(0, min(header_len, len(raw)) - 8)), "position")
    fmt = data.draw(st.sampled_from(["<B", "<H", "<I", "<Q", "<d"]), "width")
    if fmt == "<d":
        value = data.draw(st.sampled_from([0.0, -1.0, 1e-300, 1e300, float("nan"), float("inf")]))
    else:
        bits = struct.calcsize(fmt) * 8
        value = data.draw(st.sampled_from([v % (1 << bits) for v in INTERESTING]))
    out = bytearray(raw)
    struct.pack_into(fmt, out, pos, value)
    return bytes(out)


def mutate(data, raw: bytes, header_len: int, text_header: bool) -> bytes:
    kind = data.draw(st.sampled_from(["truncate", "flip", "delete", "header"]), "kind")
    if kind == "header" and header_len:
        return (_text_header_edit if text_header else _binary_header_edit)(data, raw, header_len)
    if kind == "truncate":
        return raw[:data.draw(st.integers(0, len(raw) - 1), "cut")]
    out = bytearray(raw)
    for _ in range(data.draw(st.integers(1, 4), "count")):
        in_header = header_len and data.draw(st.booleans(), "in header")
        pos = data.draw(st.integers(0, (min(header_len, len(out)) if in_header else len(out)) - 1), "pos")
        if kind == "flip":
            out[pos] ^= 1 << data.draw(st.integers(0, 7), "bit")
        else:
            del out[pos]
    return bytes(out)


def run_property(reader, seed: Path, workdir: Path, header_len: int, text_header: bool, examples: int,
                 derandomize: bool = True) -> None:
    raw = seed.read_bytes()
    target = workdir / ("mutated" + "".join(seed.suffixes[-1:]))

    @settings(max_examples=examples, deadline=timedelta(seconds=DEADLINE_S), derandomize=derandomize, database=None,
              suppress_health_check=list(HealthCheck), print_blob=False)
    @given(st.data())
    def prop(data):
        mutated = mutate(data, raw, header_len, text_header)
        target.write_bytes(mutated)
        tracemalloc.start()
        try:
            reader(target)
        except MapfuseError:
            pass
        finally:
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
        assert peak <= ALLOCATION_FACTOR * len(mutated) + ALLOCATION_CONSTANT, f"peak {peak} bytes"

    prop()
