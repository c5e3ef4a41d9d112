"""Compiled kernels over chunks of points on Python threads (the kernels release the GIL).

Why not numba's ``prange``: its OpenMP threads spin at every parallel region's barrier, and on a busy
2-core machine a 2-thread odometry ran 5x slower than one thread (bench/mapping3d.py at load 6: 112 vs
22 ms per scan). Here the calling thread and the pool's workers pull the next chunk from one counter,
so a worker the scheduler parks costs at most its current chunk: the caller takes the rest.
"""

from __future__ import annotations

import itertools
import os
import threading
from concurrent.futures import ThreadPoolExecutor

# below this many points per thread a thread costs more than it saves (a hand-over is ~50 us): the
# nearest-point search takes ~0.1 us per point, the FGICP pass ~0.5, a k-NN normal ~1
MIN_POINTS_PER_THREAD = 2048
MIN_POINTS_PER_THREAD_FGICP = 1024
MIN_POINTS_PER_THREAD_NORMALS = 512
CHUNKS_PER_THREAD = 4

_POOLS: dict[int, ThreadPoolExecutor] = {}
_LOCK = threading.Lock()


def _pool(n: int) -> ThreadPoolExecutor:
    with _LOCK:
        if n not in _POOLS:
            _POOLS[n] = ThreadPoolExecutor(max_workers=n, thread_name_prefix="mapfuse-chunks")
        return _POOLS[n]


def _reset_after_fork() -> None:
    # a forked child inherits the executors but not their threads: submitting to them would wait forever
    global _LOCK
    _POOLS.clear()
    _LOCK = threading.Lock()


os.register_at_fork(after_in_child=_reset_after_fork)


def chunk_count(num_threads: int, n: int, min_per_thread: int = MIN_POINTS_PER_THREAD) -> int:
    """How many chunks ``n`` points split into for ``num_threads`` (0: all cores)."""
    threads = max(1, min(int(num_threads) or (os.cpu_count() or 1), n // min_per_thread))
    return 1 if threads == 1 else threads * CHUNKS_PER_THREAD


def run_chunks(chunks: int, fn, *args) -> None:
    """``fn(c, chunks, *args)`` for every chunk c, on min(chunks, threads) threads (the caller one of them)."""
    threads = chunks // CHUNKS_PER_THREAD if chunks > 1 else 1
    if threads <= 1:
        for c in range(chunks):
            fn(c, chunks, *args)
        return
    counter = itertools.count()  # next() on it is atomic under the GIL

    def work():
        for c in counter:
            if c >= chunks:
                return
            fn(c, chunks, *args)

    futures = [_pool(threads - 1).submit(work) for _ in range(threads - 1)]
    work()
    for f in futures:
        f.result()
