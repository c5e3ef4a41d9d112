"""The thread pool the compiled kernels run on, GIL released: one range of points per thread
(``run_ranges``), or chunks pulled from one counter (``run_chunks``).

Why Python threads and not numba's ``prange``: its OpenMP pool spin-waits beside small_gicp's own
OpenMP pool, which made a 2-thread run 3-4x slower than one thread on a busy 2-core machine (and a
2-thread odometry 5x slower than one thread at load 6: 112 vs 22 ms per scan, bench/suites/mapping3d.py); its
workqueue pool aborts on concurrent calls. Idle pool threads sleep on a queue instead of spinning.
"""

from __future__ import annotations

import itertools
import os
import threading
from concurrent.futures import ThreadPoolExecutor

MIN_POINTS_PER_THREAD = 2048  # below this a thread costs more than it saves
# run_chunks: below this many points per thread a thread costs more than it saves (a hand-over is ~50 us):
# the nearest-point search takes ~0.1 us per point, the FGICP pass ~0.5, a k-NN normal ~1
MIN_POINTS_PER_THREAD_FGICP = 1024
MIN_POINTS_PER_THREAD_NORMALS = 512
CHUNKS_PER_THREAD = 4

_POOLS: dict[int, ThreadPoolExecutor] = {}
_POOL_LOCK = threading.Lock()


def resolve_threads(num_threads: int) -> int:
    """0 -> all cores."""
    return int(num_threads) if num_threads > 0 else (os.cpu_count() or 1)


def _pool(n: int) -> ThreadPoolExecutor:
    with _POOL_LOCK:
        if n not in _POOLS:
            _POOLS[n] = ThreadPoolExecutor(max_workers=n, thread_name_prefix="mapfuse-compiled")
        return _POOLS[n]


def run_ranges(num_threads: int, n: int, fn, *args) -> list:
    """``fn(lo, hi, *args)`` over [0, n) split into one range per thread (0: all cores); the results in order."""
    threads = max(1, min(resolve_threads(num_threads), n // MIN_POINTS_PER_THREAD))
    if threads == 1:
        return [fn(0, n, *args)]
    bounds = [(k * n // threads, (k + 1) * n // threads) for k in range(threads)]
    return list(_pool(threads).map(lambda lh: fn(lh[0], lh[1], *args), bounds))


_PAIR = ThreadPoolExecutor(max_workers=2, thread_name_prefix="mapfuse-prepare")
# whole jobs (global verification's refinements): a pool of its own, since a job may wait on the others
_JOBS = ThreadPoolExecutor(max_workers=2, thread_name_prefix="mapfuse-jobs")


def _reset_after_fork() -> None:
    # a forked child inherits the executors but not their threads: submitting to them would wait forever
    global _PAIR, _JOBS, _POOL_LOCK
    _POOLS.clear()
    _POOL_LOCK = threading.Lock()
    _PAIR = ThreadPoolExecutor(max_workers=2, thread_name_prefix="mapfuse-prepare")
    _JOBS = ThreadPoolExecutor(max_workers=2, thread_name_prefix="mapfuse-jobs")


os.register_at_fork(after_in_child=_reset_after_fork)


def run_pair(first, second, num_threads: int) -> tuple:
    """``(first(), second())``, at the same time on two threads when ``num_threads`` allows (their
    compiled kernels release the GIL); a separate pool from the kernels' so neither waits on the other."""
    if resolve_threads(num_threads) < 2:
        return first(), second()
    a = _PAIR.submit(first)
    b = second()
    return a.result(), b


def run_jobs(fn, jobs: list, num_threads: int) -> list:
    """``[fn(j) for j in jobs]``, in order, on two threads when ``num_threads`` allows and there are two jobs
    (for independent jobs whose compiled kernels release the GIL and that only read shared state)."""
    if resolve_threads(num_threads) < 2 or len(jobs) < 2:
        return [fn(j) for j in jobs]
    return list(_JOBS.map(fn, jobs))


def chunk_count(num_threads: int, n: int, min_per_thread: int = MIN_POINTS_PER_THREAD) -> int:
    """How many chunks ``n`` points split into for ``num_threads`` (0: all cores)."""
    threads = max(1, min(resolve_threads(num_threads), n // min_per_thread))
    return 1 if threads == 1 else threads * CHUNKS_PER_THREAD


def run_chunks(chunks: int, fn, *args) -> None:
    """``fn(c, chunks, *args)`` for every chunk c, on min(chunks, threads) threads, the caller one of them:
    the threads pull the next chunk from one counter, so a worker the scheduler parks costs at most its
    current chunk (the caller takes the rest)."""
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
