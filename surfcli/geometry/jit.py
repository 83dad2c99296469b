"""numba's ``njit``, or a no-op decorator when numba is not installed (``HAVE_NUMBA``).

The compiled loops (the sensor model's kernels, PCL's region growing) each keep a numpy path
with the same results, chosen when ``HAVE_NUMBA`` is False.
"""

from __future__ import annotations

try:  # pragma: no cover - exercised through HAVE_NUMBA
    from numba import njit

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    HAVE_NUMBA = False

    def njit(*args, **kwargs):  # type: ignore[no-redef]
        def wrap(fn):
            return fn
        return wrap if not args or not callable(args[0]) else args[0]

__all__ = ["HAVE_NUMBA", "njit"]
