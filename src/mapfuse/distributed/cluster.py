"""The Dask client a fleet command runs on: an embedded local cluster by default, or an existing
scheduler (``tcp://HOST:8786``, as dask-jobqueue and Kubernetes deployments expose it)."""

from __future__ import annotations

import contextlib
import logging
import os
from dataclasses import asdict, dataclass

from mapfuse.core.errors import InputError

log = logging.getLogger(__name__)


@dataclass
class ClusterConfig:
    scheduler: str | None = None  # address of an existing scheduler; None starts a local cluster
    workers: int = 2  # local cluster: worker processes
    threads_per_worker: int = 1  # one job per process: registration already uses native threads
    memory_limit: str = "2GiB"  # per local worker; above it the nanny restarts the worker, its task moves on
    retries: int = 2  # re-runs of a task that raised an unexpected error (a lost worker is rescheduled anyway)
    # native threads of one task (registration's KD-trees and compiled loops); 0: the host's cores shared by
    # the task slots on it (2 workers x 1 slot on 2 cores: 1 each), so that workers do not oversubscribe it
    native_threads: int = 0
    connect_timeout_s: float = 20.0

    def to_dict(self) -> dict:
        return asdict(self)

    def check(self) -> None:
        if self.scheduler is None and self.workers < 1:
            raise InputError(f"--workers must be >= 1, got {self.workers}")
        if self.threads_per_worker < 1:
            raise InputError(f"threads_per_worker must be >= 1, got {self.threads_per_worker}")
        if self.retries < 0:
            raise InputError(f"retries must be >= 0, got {self.retries}")
        if self.native_threads < 0:
            raise InputError(f"native_threads must be >= 0, got {self.native_threads}")


def _host_cores() -> tuple[str, int]:
    import socket

    return socket.gethostname(), os.cpu_count() or 1


def task_threads(client, cfg: ClusterConfig | None = None) -> int:
    """Native threads per task: ``cfg.native_threads``, else the fewest cores per task slot over the hosts
    (cores of a host / the threads of all workers on it)."""
    if cfg is not None and cfg.native_threads > 0:
        return cfg.native_threads
    hosts = client.run(_host_cores)  # worker address -> (host, cores)
    slots: dict[str, int] = {}
    nthreads = client.nthreads()
    for addr, (host, _) in hosts.items():
        slots[host] = slots.get(host, 0) + nthreads.get(addr, 1)
    if not slots:
        return 1
    return max(1, min(cores // slots[host] for host, cores in hosts.values()))


@contextlib.contextmanager
def dask_client(cfg: ClusterConfig):
    """Yield a ``distributed.Client``; a local cluster started here is shut down on exit."""
    import dask
    from distributed import Client, LocalCluster

    cfg.check()
    if cfg.scheduler:
        try:
            client = Client(cfg.scheduler, timeout=cfg.connect_timeout_s)
        except OSError as exc:
            raise InputError(f"cannot reach the Dask scheduler at {cfg.scheduler} ({exc})") from None
        try:
            yield client
        finally:
            client.close()
        return
    threads = str(cfg.threads_per_worker)
    # native libraries in a worker take as many threads as the worker has, not as the machine has. Not
    # NUMBA_NUM_THREADS: the nanny sets these in the parent's os.environ too, and numba refuses to run once
    # that variable differs from the thread pool it already launched in this process.
    env = {"OMP_NUM_THREADS": threads, "OPENBLAS_NUM_THREADS": threads, "MKL_NUM_THREADS": threads}
    saved = {k: os.environ.get(k) for k in env}
    try:
        with dask.config.set({"distributed.nanny.pre-spawn-environ": env, "distributed.worker.daemon": False}):
            cluster = LocalCluster(n_workers=cfg.workers, threads_per_worker=cfg.threads_per_worker,
                                   processes=True, memory_limit=cfg.memory_limit,
                                   dashboard_address=":0")  # any free port: no clash with another cluster
            client = Client(cluster)
        try:
            yield client
        finally:
            client.close()
            cluster.close()
    finally:  # the caller's environment as it was (subprocesses it starts later get their own thread counts)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


__all__ = ["ClusterConfig", "dask_client", "task_threads"]
