"""A Dask worker plugin that caps a worker's native thread pools (``surfcli batch``).

Its own module because it must inherit from ``distributed.WorkerPlugin``, and ``surfcli batch
--help`` should not import distributed.
"""

from __future__ import annotations

import os

from distributed import WorkerPlugin

from surfcli.jobs.threads import thread_env


class ThreadCap(WorkerPlugin):
    """Caps the thread pools of libraries already loaded in the worker (threadpoolctl) and
    sets ``thread_env`` for those loaded later: on workers the batch did not start
    (``--scheduler``) the environment variables came too late for BLAS or OpenMP pools that
    already exist, so both are needed. N workers then use N x ``threads`` cores."""

    name = "surfcli-thread-cap"

    def __init__(self, threads: int, cores: list[list[int]] | None = None):
        self.threads = threads
        self.cores = cores
        self._limits = None

    def setup(self, worker=None) -> None:
        os.environ.update(thread_env(self.threads))
        from threadpoolctl import threadpool_limits

        self._limits = threadpool_limits(self.threads)  # the limit lasts while it is held
        name = getattr(worker, "name", None)
        if self.cores and isinstance(name, int) and 0 <= name < len(self.cores):
            pin_process(set(self.cores[name]))


def pin_process(cores: set[int]) -> None:
    """Restricts every thread of this process, and the threads it starts later, to
    ``cores``. Pools that size themselves from the process's CPU mask when first used
    (Embree's TBB arena under Open3D's ray casting, which no environment variable caps)
    then start one thread per core given instead of one per core of the machine."""
    for tid in os.listdir("/proc/self/task") if os.path.isdir("/proc/self/task") else [0]:
        try:
            os.sched_setaffinity(int(tid), cores)
        except OSError:  # the thread ended meanwhile
            pass


def core_sets(workers: int, threads: int) -> list[list[int]] | None:
    """The cores of each local worker when ``workers`` x ``threads`` is exactly the
    cores this process may use (the cluster fills the machine: each worker then owns its
    cores, and no pool oversubscribes them); None otherwise (left to the OS)."""
    if not hasattr(os, "sched_getaffinity"):
        return None
    avail = sorted(os.sched_getaffinity(0))
    if workers < 2 or workers * threads != len(avail):
        return None
    return [avail[i * threads:(i + 1) * threads] for i in range(workers)]
