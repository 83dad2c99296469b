"""The thread pools of a batch worker: one setting for BLAS, OpenMP, numba and surfcli's own
loops (Embree casts, the compiled kNN and covariance loops: ``surfcli.cores``)."""

from __future__ import annotations

from surfcli import cores

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
               "NUMBA_NUM_THREADS", "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")
"""The environment variables that size each native thread pool."""


def thread_env(threads: int, *, own_loops: bool = True) -> dict[str, str]:
    """Environment of a worker process: ``threads`` compute threads for each native pool and,
    with ``own_loops``, for surfcli's own (``SURFCLI_THREADS``), and the stages' own progress
    lines off (the batch shows one display for all rows). ``--workers 0`` runs one row at a
    time in one process, with nothing beside it to share the cores with: it leaves
    ``own_loops`` out, so its Embree casts use every core as a scan run alone does."""
    env = {**{v: str(threads) for v in THREAD_VARS}, "SURFCLI_QUIET": "1"}
    if own_loops:
        env[cores.ENV] = str(threads)
    return env
