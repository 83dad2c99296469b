"""Compiled inlier count of the RANSAC plane hypotheses (``geometry.support_plane``).

``(np.abs(d + offsets) <= distance).sum(axis=0)`` over a (points, hypotheses) block of
signed products ``d`` takes four passes over the block and a temporary of each; this loop
does the same float64 addition, absolute value and comparison in one pass, so the counts
are the numpy expression's exactly (``d`` itself is still the BLAS product).
"""

from __future__ import annotations

import numpy as np

from surfcli.geometry.jit import njit


def count_within(d: np.ndarray, offsets: np.ndarray, distance: float) -> np.ndarray:
    """(h,) int64: per column j of the (n, h) ``d``, the rows i with
    ``|d[i, j] + offsets[j]| <= distance``; read in ``d``'s memory order."""
    offsets = np.ascontiguousarray(offsets, dtype=np.float64)
    if d.flags.f_contiguous and not d.flags.c_contiguous:
        return _count_rows(d.T, offsets, float(distance))
    return _count_cols(np.ascontiguousarray(d), offsets, float(distance))


@njit(cache=True, nogil=True, aot="i8[::1](f8[:, ::1], f8[::1], f8)")
def _count_cols(d, offsets, distance):
    n, h = d.shape
    counts = np.zeros(h, np.int64)
    for i in range(n):
        for j in range(h):
            if abs(d[i, j] + offsets[j]) <= distance:
                counts[j] += 1
    return counts


@njit(cache=True, nogil=True, aot="i8[::1](f8[:, ::1], f8[::1], f8)")
def _count_rows(dt, offsets, distance):
    h, n = dt.shape
    counts = np.zeros(h, np.int64)
    for j in range(h):
        o = offsets[j]
        c = 0
        for i in range(n):
            if abs(dt[j, i] + o) <= distance:
                c += 1
        counts[j] = c
    return counts
