"""The thread pool the compiled kernels run on: one range of points per thread, GIL released.

Why Python threads and not numba's ``prange``: its OpenMP pool spin-waits beside small_gicp's own
OpenMP pool, which made a 2-thread run 3-4x slower than one thread on a busy 2-core machine; its
workqueue pool aborts on concurrent calls. Idle pool threads sleep on a queue instead of spinning.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

MIN_POINTS_PER_THREAD = 2048  # below this a thread costs more than it saves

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


def _reset_after_fork() -> None:
    # a forked child inherits the executors but not their threads: submitting to them would wait forever
    global _PAIR, _POOL_LOCK
    _POOLS.clear()
    _POOL_LOCK = threading.Lock()
    _PAIR = ThreadPoolExecutor(max_workers=2, thread_name_prefix="mapfuse-prepare")


os.register_at_fork(after_in_child=_reset_after_fork)


def run_pair(first, second, num_threads: int) -> tuple:
    """``(first(), second())``, at the same time on two threads when ``num_threads`` allows (their
    compiled kernels release the GIL); a separate pool from the kernels' so neither waits on the other."""
    if resolve_threads(num_threads) < 2:
        return first(), second()
    a = _PAIR.submit(first)
    b = second()
    return a.result(), b
