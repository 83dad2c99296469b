"""Distances to the k nearest neighbours by a compiled search on a uniform grid of cells,
the same numbers as scipy's ``cKDTree.query(..., k)[0]`` (p = 2), bit for bit.

cKDTree computes a squared distance as ``((0 + dx*dx) + dy*dy) + dz*dz`` with
``dx = query - point`` in float64 (``sqeuclidean_distance_double``) and returns its
``sqrt``; the search here computes the same values, keeps the k smallest in ascending order
and takes the same square root, so the rows are identical (a tie at the k-th place is the
same value whichever point holds it). The search visits shells of cells around the query's
cell, nearest first, and stops once the k-th distance is below the distance to every
unvisited cell. The statistical outlier filter of Eq. 3 (``rus.evaluation_score``) asks
for 51 neighbours of every subject point; there this takes about half the CPU of cKDTree's
query.
"""

from __future__ import annotations

import numpy as np

from surfcli.geometry.jit import bucket_order, njit

_JIT = dict(cache=True, nogil=True)


def knn_distances(points: np.ndarray, queries: np.ndarray, k: int, tree=None) -> np.ndarray:
    """(q, k) ascending distances from each of ``queries`` (q, 3) to its ``k`` nearest
    ``points`` (n, 3), n >= k >= 1 (a query that is one of the points has distance 0 first),
    as ``cKDTree(points).query(queries, k)[0]``. ``tree``: a cKDTree of ``points``, if one
    exists (it sizes the cells); without it the cells are sized by a first, coarse grid
    search of the sample (no scipy import)."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    queries = np.ascontiguousarray(queries, dtype=np.float64)
    n, k = len(points), int(k)
    if points.ndim != 2 or points.shape[1] != 3 or queries.ndim != 2 or queries.shape[1] != 3:
        raise ValueError("points and queries must be (n, 3)")
    if not 1 <= k <= n:
        raise ValueError(f"k must be in [1, {n}], got {k}")
    if len(queries) == 0:
        return np.zeros((0, k))
    lo = points.min(axis=0)
    ext = points.max(axis=0) - lo
    # cell edge: 0.6 times the median k-th neighbour distance of a seeded sample of points,
    # so that a search ends after a shell or two (the result does not depend on it)
    sample = points[np.random.default_rng(0).choice(n, min(n, 256), replace=False)]
    if tree is not None:
        dk = np.asarray(tree.query(sample, k)[0]).reshape(len(sample), -1)[:, -1]
    else:  # the same distances by a grid of about one point per cell
        h0 = float(ext.max()) / max(n, 1) ** (1.0 / 3.0)
        dk = _knn(points, sample, k, lo, *_dense_grid(ext, h0, n))[:, -1]
    h = 0.6 * float(np.median(dk))
    return _knn(points, queries, k, lo, *_dense_grid(ext, h, n))


def _dense_grid(ext: np.ndarray, h: float, n: int) -> tuple[float, np.ndarray]:
    """(cell edge, cells per axis) of a dense grid of edge ``h`` over the extent ``ext``
    (a degenerate ``h``: 1/64 of the largest side), doubled until it has at most
    max(8 n, 65536) cells."""
    if not h > 0:
        h = float(ext.max()) / 64 if ext.max() > 0 else 1.0
    while np.prod(np.floor(ext / h) + 1) > max(8 * n, 1 << 16):  # a dense grid of cells
        h *= 2.0
    return h, (np.floor(ext / h) + 1).astype(np.int64)


@njit(**_JIT, aot="f8[:, ::1](f8[:, ::1], f8[:, ::1], i8, f8[::1], f8, i8[::1])")
def _knn(pts, qs, k, lo, h, dims):
    n = pts.shape[0]
    d0, d1, d2 = dims[0], dims[1], dims[2]
    ncell = d0 * d1 * d2
    cell = np.empty(n, np.int64)
    ci = np.empty((n, 3), np.int64)
    for i in range(n):
        for a in range(3):
            c = np.int64((pts[i, a] - lo[a]) / h)
            if c < 0:
                c = 0
            if c >= dims[a]:
                c = dims[a] - 1
            ci[i, a] = c
        cell[i] = (ci[i, 0] * d1 + ci[i, 1]) * d2 + ci[i, 2]
    start, order = bucket_order(cell, ncell)
    px = np.empty(n)
    py = np.empty(n)
    pz = np.empty(n)
    for j in range(n):
        px[j] = pts[order[j], 0]
        py[j] = pts[order[j], 1]
        pz[j] = pts[order[j], 2]
    nq = qs.shape[0]
    out = np.empty((nq, k))
    best = np.empty(k)
    rmax = max(d0, max(d1, d2))
    # a point's cell may be off by one where it lies within rounding of a cell face: the
    # stopping bound is lowered by far more than that error
    eps = 1e-12 * (max(abs(lo[0]), max(abs(lo[1]), abs(lo[2]))) + max(d0, max(d1, d2)) * h
                   + h) + 1e-9 * h
    # queries in the order of their cells: neighbouring queries share the cells they visit
    qc = np.empty((nq, 3), np.int64)
    qstart = np.zeros(ncell + 1, np.int64)
    for q in range(nq):
        for a in range(3):
            qc[q, a] = min(max(np.int64((qs[q, a] - lo[a]) / h), 0), dims[a] - 1)
        qstart[(qc[q, 0] * d1 + qc[q, 1]) * d2 + qc[q, 2] + 1] += 1
    for c in range(ncell):
        qstart[c + 1] += qstart[c]
    qorder = np.empty(nq, np.int64)
    for q in range(nq):
        cc = (qc[q, 0] * d1 + qc[q, 1]) * d2 + qc[q, 2]
        qorder[qstart[cc]] = q
        qstart[cc] += 1
    for qi in range(nq):
        q = qorder[qi]
        x, y, z = qs[q, 0], qs[q, 1], qs[q, 2]
        c0, c1, c2 = qc[q, 0], qc[q, 1], qc[q, 2]
        m = 0
        r = 0
        while True:
            for a in range(max(c0 - r, 0), min(c0 + r, d0 - 1) + 1):
                ea = abs(a - c0) == r
                for b in range(max(c1 - r, 0), min(c1 + r, d1 - 1) + 1):
                    eb = ea or abs(b - c1) == r
                    base = (a * d1 + b) * d2
                    for c in range(max(c2 - r, 0), min(c2 + r, d2 - 1) + 1):
                        if not (eb or abs(c - c2) == r):
                            continue   # inside the shell: visited
                        cc = base + c
                        for j in range(start[cc], start[cc + 1]):
                            dx = x - px[j]
                            dy = y - py[j]
                            dz = z - pz[j]
                            s = 0.0 + dx * dx
                            s = s + dy * dy
                            s = s + dz * dz
                            if m < k:
                                t = m
                                m += 1
                            elif s < best[k - 1]:
                                t = k - 1
                            else:
                                continue
                            while t > 0 and best[t - 1] > s:  # insertion: ascending
                                best[t] = best[t - 1]
                                t -= 1
                            best[t] = s
            if r >= rmax:
                break
            if m == k:
                # distance from the query to the outside of the cube of cells visited
                g = np.inf
                if c0 - r > 0:
                    g = min(g, x - (lo[0] + (c0 - r) * h))
                if c0 + r < d0 - 1:
                    g = min(g, lo[0] + (c0 + r + 1) * h - x)
                if c1 - r > 0:
                    g = min(g, y - (lo[1] + (c1 - r) * h))
                if c1 + r < d1 - 1:
                    g = min(g, lo[1] + (c1 + r + 1) * h - y)
                if c2 - r > 0:
                    g = min(g, z - (lo[2] + (c2 - r) * h))
                if c2 + r < d2 - 1:
                    g = min(g, lo[2] + (c2 + r + 1) * h - z)
                g -= eps
                if g == np.inf or (g > 0 and best[k - 1] < g * g * (1.0 - 1e-12)):
                    break
            r += 1
        for t in range(k):
            out[q, t] = np.sqrt(best[t])
    return out

