"""One BLAS thread for many small matrix products.

Products with a thin side, such as nbv's k-means distances ((2k, 7) x (7, 300)), visibility
products ((8k, 3) x (3, 300)) and density grid's ball sums ((4k, 216) x (216, 8)), or
localize's RANSAC hypotheses ((20k, 3) x (3, 128)) and frame changes ((n, 3) x (3, 3)), are
too small to gain from threads, and on a shared machine OpenBLAS's thread pool makes them
much slower: a 2,464 x 308 k-means assignment took 11.5 ms with the default threads and
0.9 ms with one, load average 3 on 2 cores (bench_nbv); localize's support plane on the milk
carton cloud 0.090 s of CPU and 0.30 s wall with two threads, 0.019 s and 0.054 s with one.
``one_blas_thread()`` limits the BLAS libraries this process has loaded (numpy's and scipy's
wheels each bundle an OpenBLAS) to one thread for a ``with`` block or a decorated function
and restores them after, through threadpoolctl. The thread count splits a product's output
among threads; each element is summed by the same kernel either way (localize's outputs on
the shared clouds are the same bytes with one thread or two).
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
