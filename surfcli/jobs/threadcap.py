"""A Dask worker plugin that caps a worker's native thread pools (``surfcli batch``).

Its own module because it must inherit from ``distributed.WorkerPlugin``, and ``surfcli batch
--help`` should not import distributed.
"""

from __future__ import annotations

import os

from distributed import WorkerPlugin

from surfcli.jobs.threads import thread_env


class ThreadCap(WorkerPlugin):
    """Caps the thread pools of libraries already loaded in the worker (threadpoolctl), sets
    ``thread_env`` for those loaded later, and caps Open3D's oneTBB pool
    (``cores.cap_open3d``): on workers the batch did not start (``--scheduler``) the
    environment variables came too late for BLAS or OpenMP pools that already exist, so
    both are needed. N workers then use N x ``threads`` cores. It also applies
    ``surfcli.malloc``'s settings (freed memory kept for reuse), as ``surfcli`` does in its
    own process."""

    name = "surfcli-thread-cap"

    def __init__(self, threads: int):
        self.threads = threads
        self._limits = None
        self._open3d: int | None = None

    def setup(self, worker=None) -> None:
        from surfcli import malloc

        malloc.tune()  # a worker this batch started has it from its environment already
        os.environ.update(thread_env(self.threads))
        from threadpoolctl import threadpool_limits

        from surfcli.cores import cap_open3d

        self._limits = threadpool_limits(self.threads)  # the limit lasts while it is held
        self._open3d = cap_open3d()   # oneTBB: neither threadpoolctl nor a variable sizes it

    def teardown(self, worker=None) -> None:
        if self._limits is not None:
            self._limits.restore_original_limits()
            self._limits = None
        if self._open3d is not None:
            from surfcli.cores import set_open3d_threads

            set_open3d_threads(self._open3d)
            self._open3d = None
