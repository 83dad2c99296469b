"""Compiled neighbourhood covariances for :func:`surfcli.geometry.curvature.surface_variation`.

numpy forms them as ``points[neighbours]`` (an (n, k, 3) copy), the centred copy and an
``einsum``: three passes over n·k·3 values and two temporaries of that size. This loop reads
each neighbourhood once and does the same float64 operations in the same order (the mean as
the sum over the neighbours in list order divided by k, then each product summed in list
order and divided by k), so the matrices are the numpy expression's bit for bit.
"""

from __future__ import annotations

import numpy as np

from surfcli.geometry.jit import njit


def covariances(points: np.ndarray, neighbours: np.ndarray, threads: int | None = None,
                k: int | None = None) -> np.ndarray:
    """(n, 3, 3) float64 covariance (divided by k) of each row's neighbourhood, the first
    ``k`` (all when None) of the row's ``neighbours``, computed in ``threads`` contiguous
    parts of the rows (default two, fewer under ``SURFCLI_THREADS``: ``surfcli.cores``; the
    loop releases the GIL). The columns are read in place, so a neighbour list wider than
    ``k`` is not copied."""
    from concurrent.futures import ThreadPoolExecutor

    from surfcli import cores

    threads = cores.threads(2) if threads is None else int(threads)
    pts = np.ascontiguousarray(points, dtype=np.float64)
    nb = np.ascontiguousarray(neighbours, dtype=np.int64)
    k = nb.shape[1] if k is None else int(k)
    if not 1 <= k <= nb.shape[1]:
        raise ValueError(f"k must be in [1, {nb.shape[1]}], got {k}")
    n = len(nb)
    out = np.empty((n, 3, 3))
    bounds = np.linspace(0, n, max(1, int(threads)) + 1).astype(np.int64)
    parts = [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]
    if len(parts) <= 1:
        _covariances(pts, nb, k, 0, n, out)
    else:
        with ThreadPoolExecutor(max_workers=len(parts)) as ex:
            list(ex.map(lambda ab: _covariances(pts, nb, k, ab[0], ab[1], out), parts))
    return out


@njit(cache=True, nogil=True, aot="none(f8[:, ::1], i8[:, ::1], i8, i8, i8, f8[:, :, ::1])")
def _covariances(pts, nb, k, lo, hi, out):
    g = np.empty((k, 3))
    for r in range(lo, hi):
        for j in range(k):
            p = nb[r, j]
            g[j, 0] = pts[p, 0]
            g[j, 1] = pts[p, 1]
            g[j, 2] = pts[p, 2]
        for c in range(3):
            s = 0.0
            for j in range(k):
                s += g[j, c]
            m = s / k
            for j in range(k):
                g[j, c] = g[j, c] - m
        for a in range(3):
            for b in range(3):
                s = 0.0
                for j in range(k):
                    s += g[j, a] * g[j, b]
                out[r, a, b] = s / k
