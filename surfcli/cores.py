"""How many threads surfcli's own parallel loops and Embree casts may use in this process.

``SURFCLI_THREADS`` (an integer >= 1) caps them; unset, each loop uses its own default (two
for the compiled kNN and covariance loops, every core for Embree). ``surfcli batch`` sets it
in its Dask workers to ``--threads-per-worker``, as it sets the BLAS, OpenMP and numba
pools' variables (``jobs/threads.py``), so N workers on N cores do not oversubscribe them:
two quick RUS scans on two workers each ran Embree's casts on two threads, four threads on
two cores (docs/batch.md).
"""

from __future__ import annotations

import os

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
