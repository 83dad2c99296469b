"""How many threads surfcli's own parallel loops and Embree casts may use in this process.

``SURFCLI_THREADS`` (an integer >= 1) caps them; unset, each loop uses its own default (two
for the compiled kNN, nearest-point and covariance loops, every core for Embree and scipy's
``cKDTree`` queries). ``surfcli batch`` sets it in its Dask workers to
``--threads-per-worker``, as it sets the BLAS, OpenMP and numba pools' variables
(``jobs/threads.py``), so N workers on N cores do not oversubscribe them: two quick RUS scans
on two workers each ran Embree's casts on two threads, four threads on two cores
(docs/batch.md).
"""

from __future__ import annotations

import os
from contextlib import contextmanager

ENV = "SURFCLI_THREADS"


def cap() -> int | None:
    """The cap from ``SURFCLI_THREADS``, or None when unset, empty or not a positive integer."""
    raw = os.environ.get(ENV, "").strip()
    try:
        n = int(raw)
    except ValueError:
        return None
    return n if n >= 1 else None


def threads(default: int) -> int:
    """``default`` threads for a loop, or fewer when capped."""
    c = cap()
    return max(1, default if c is None else min(default, c))


def embree_threads() -> int:
    """Open3D ``RaycastingScene`` ``nthreads``: 0 (every core, Open3D's default) unless
    capped."""
    c = cap()
    return 0 if c is None else c


def set_open3d_threads(n: int) -> int:
    """Open3D's thread limit (oneTBB) set to ``n`` (0: no limit); returns the one it had."""
    import open3d as o3d

    previous = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(n)
    return previous


@contextmanager
def open3d_one_thread():
    """``with open3d_one_thread(): ...``: Open3D's parallel loops (oneTBB) on one thread
    inside, its previous limit restored after. Open3D's feature-matching RANSAC gives
    different answers from one run to the next with more than one thread, whatever its
    seed (isl-org/Open3D#7475: thread-local samples, an early cut-off that depends on
    which thread finishes first); on one it is repeatable."""
    previous = set_open3d_threads(1)
    try:
        yield
    finally:
        set_open3d_threads(previous)


def cap_open3d() -> int | None:
    """Open3D's thread limit set to ``SURFCLI_THREADS`` when it is set (``surfcli batch``'s
    workers): oneTBB reads no environment variable, so the cap must be set in the process.
    Returns the limit it replaced (for ``set_open3d_threads``), or None when nothing was
    set."""
    c = cap()
    return None if c is None else set_open3d_threads(c)


def scipy_workers() -> int:
    """scipy's ``workers`` for ``cKDTree`` queries: -1 (a thread per core, scipy's own
    choice) unless capped. Each query with ``workers=-1`` starts ``os.cpu_count()`` threads,
    so in ``surfcli batch``'s one-thread workers every kNN query of every row ran on two
    threads on two cores shared with the other worker."""
    c = cap()
    return -1 if c is None else c
