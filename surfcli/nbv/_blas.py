"""One BLAS thread for the planning step's many small matrix products.

The k-means distances ((2k, 7) x (7, 300)), the visibility products ((8k, 3) x (3, 300)) and
the density grid's ball sums ((4k, 216) x (216, 8)) are too small to gain from threads, and on
a shared machine OpenBLAS's thread pool makes them much slower: a 2,464 x 308 k-means
assignment took 11.5 ms with the default threads and 0.9 ms with one, load average 3 on 2
cores (bench_nbv). ``one_blas_thread()`` limits the BLAS libraries this process has loaded
(numpy's and scipy's wheels each bundle an OpenBLAS) to one thread for a ``with`` block or a
decorated function and restores them after, through threadpoolctl.
"""

from __future__ import annotations

from threadpoolctl import ThreadpoolController

_CONTROLLER: ThreadpoolController | None = None


def controller() -> ThreadpoolController:
    """The process's thread-pool controller, made at first use (after numpy and scipy have
    loaded their BLAS libraries; about 8 us per limit afterwards)."""
    global _CONTROLLER
    if _CONTROLLER is None:
        _CONTROLLER = ThreadpoolController()
    return _CONTROLLER


def one_blas_thread():
    """``with one_blas_thread(): ...`` (or ``@one_blas_thread()`` on a function): BLAS on
    one thread inside, restored after."""
    return _Limit()


class _Limit:
    """A context manager and decorator that makes its limiter when entered (so decorating a
    function at import time does not freeze the list of loaded libraries)."""

    def __enter__(self):
        self._limiter = controller().limit(limits=1, user_api="blas")
        return self

    def __exit__(self, *exc):
        self._limiter.restore_original_limits()
        return False

    def __call__(self, fn):
        import functools

        @functools.wraps(fn)
        def wrapped(*args, **kwargs):
            with _Limit():
                return fn(*args, **kwargs)
        return wrapped
