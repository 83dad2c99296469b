"""numba's ``njit`` for the compiled loops (the sensor model's kernels, PCL's region growing).

numba is a dependency, so there is no fallback decorator. Each compiled loop keeps a numpy path
with the same results, chosen by its own switch (``use_kernels``, ``compiled``) so the two can
be compared; ``HAVE_NUMBA`` stays True and is what those switches default from.
"""

from __future__ import annotations

from numba import njit

HAVE_NUMBA = True

__all__ = ["HAVE_NUMBA", "njit"]
