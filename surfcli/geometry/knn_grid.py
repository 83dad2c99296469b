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

import os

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


@njit(**_JIT)
def _face_eps(lo, h, d0, d1, d2):
    """A bound on the rounding of a coordinate's cell near a cell face, with a wide margin."""
    return 1e-12 * (max(abs(lo[0]), max(abs(lo[1]), abs(lo[2]))) + max(d0, max(d1, d2)) * h
                    + h) + 1e-9 * h


@njit(**_JIT)
def _query_cells(qs, lo, h, dims):
    """Each query's cell (clipped to the grid) and the queries in the order of their cells
    (ascending within one): neighbouring queries visit the same cells."""
    nq = qs.shape[0]
    qc = np.empty((nq, 3), np.int64)
    qkey = np.empty(nq, np.int64)
    for q in range(nq):
        for a in range(3):
            qc[q, a] = min(max(np.int64((qs[q, a] - lo[a]) / h), 0), dims[a] - 1)
        qkey[q] = (qc[q, 0] * dims[1] + qc[q, 1]) * dims[2] + qc[q, 2]
    return qc, bucket_order(qkey, dims[0] * dims[1] * dims[2])[1]


@njit(**_JIT)
def _outside(x, y, z, c0, c1, c2, r, lo, h, d0, d1, d2):
    """Distance from the query (x, y, z) in cell (c0, c1, c2) to the outside of the cube of
    cells within ``r`` of it, over the faces that have cells beyond them (inf: none)."""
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
    return g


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
    eps = _face_eps(lo, h, d0, d1, d2)
    qc, qorder = _query_cells(qs, lo, h, dims)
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
                g = _outside(x, y, z, c0, c1, c2, r, lo, h, d0, d1, d2) - eps
                if g == np.inf or (g > 0 and best[k - 1] < g * g * (1.0 - 1e-12)):
                    break
            r += 1
        for t in range(k):
            out[q, t] = np.sqrt(best[t])
    return out


def nearest_index(points: np.ndarray, bound: float):
    """An index of ``points`` for nearest-point queries within ``bound``
    (``.query(x, distance_upper_bound, workers)``, as ``cKDTree.query`` with k = 1): a
    :class:`NearestGrid` with cells of half the bound, or scipy's ``cKDTree`` where the
    grid's cells hold too many points. A query compares the points of its own cell and
    those near it; when the points spread too far for a dense grid of small cells (a dense
    object and a few points metres away) the cells grow and a query compares thousands
    (200k points in 5 cm and two 10 m away: 13.6 s for 100k queries within 1 mm, against
    0.3 s for the tree). The measure is the number of points in a point's cell, averaged
    over the points (sum of squared cell counts / n); beyond ``MAX_CELL_LOAD`` the tree
    answers. On PCL's real table-scene and milk-carton scans (209k-241k points, 1-5 mm)
    it is 60-151 and the two take about the same time; on the clouds of the registration
    bench's 300k-point pair (voxels, polish samples) 2-21."""
    grid = NearestGrid(points, 0.5 * float(bound))
    if grid.n == 0:
        return grid
    counts = np.diff(grid.start).astype(np.float64)
    if float(counts @ counts) / grid.n <= MAX_CELL_LOAD:
        return grid
    return TreeIndex(points)


MAX_CELL_LOAD = 64.0


class NearestIndexes:
    """:func:`nearest_index` of several clouds, each built once and shared by the bounds
    asked of it: an index serves a new bound when it is scipy's tree (which serves any) or a
    grid whose cells are at least a quarter of the bound (a query with no point within the
    bound then visits at most 9 cells a side; one nearer stops sooner). The query time
    hardly depends on the cell within that range (docs/registration.md), and building a grid
    per bound took a quarter of a 209k-point pair's time (PCL's table scene, 16 grids of
    75k-105k points, 20-55 ms each)."""

    def __init__(self):
        self._d: dict = {}

    def get(self, key, points, bound: float):
        """The index of the cloud ``key`` for ``bound``; ``points``: a callable giving the
        cloud's (n, 3) points, called only when an index is built."""
        for ix in self._d.get(key, ()):
            if isinstance(ix, TreeIndex) or ix.h >= 0.25 * float(bound):
                return ix
        ix = nearest_index(points(), bound)
        self._d.setdefault(key, []).append(ix)
        return ix


class TreeIndex:
    """scipy's ``cKDTree`` behind :class:`NearestGrid`'s ``query`` (``workers`` as scipy
    takes it)."""

    def __init__(self, points: np.ndarray):
        from scipy.spatial import cKDTree

        self.tree = cKDTree(np.asarray(points, dtype=np.float64))

    def query(self, x: np.ndarray, distance_upper_bound: float, workers: int = 1):
        return self.tree.query(x, distance_upper_bound=distance_upper_bound, workers=workers)


class NearestGrid:
    """The nearest of ``points`` within a distance bound, as scipy's
    ``cKDTree(points).query(queries, distance_upper_bound=bound)`` answers it (the distance
    bit for bit, ``inf`` and index ``n`` where no point is nearer than the bound; of two
    points at exactly the same distance, the lower index), by a compiled search of a uniform
    grid of cells built once. ICP asks this of the same target cloud at every step with a
    gate of a few point spacings; there a cell holds a point or two, a match is found within
    the cells around the query's, and a query with no point within the gate visits only the
    cells the gate reaches. ``cell_m``: the cells' edge (doubled until the dense grid has
    at most max(8 n, 65536) cells)."""

    def __init__(self, points: np.ndarray, cell_m: float):
        pts = np.ascontiguousarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError("points must be (n, 3)")
        self.n = n = len(pts)
        self.lo = pts.min(axis=0) if n else np.zeros(3)
        ext = (pts.max(axis=0) - self.lo) if n else np.zeros(3)
        self.h, self.dims = _dense_grid(ext, float(cell_m), max(n, 1))
        c = np.minimum(((pts - self.lo) / self.h).astype(np.int64), self.dims - 1)
        key = (c[:, 0] * self.dims[1] + c[:, 1]) * self.dims[2] + c[:, 2]
        # bucket_order's arrays, by numpy (a kernel called from Python without an ``aot``
        # signature would load numba)
        self.order = np.argsort(key, kind="stable")
        self.start = np.zeros(int(np.prod(self.dims)) + 1, np.int64)
        np.cumsum(np.bincount(key, minlength=len(self.start) - 1), out=self.start[1:])
        self.sorted = np.ascontiguousarray(pts[self.order])

    def query(self, x: np.ndarray, distance_upper_bound: float,
              workers: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """(distance, index) of the nearest point of each of ``x`` (q, 3) nearer than
        ``distance_upper_bound`` (``cKDTree.query``'s names for k = 1); ``workers`` threads
        search parts of the queries at once (the loop releases the GIL; -1: one per core)."""
        q = np.ascontiguousarray(x, dtype=np.float64)
        bound = distance_upper_bound
        threads = (os.cpu_count() or 1) if workers == -1 else int(workers)
        if q.ndim != 2 or q.shape[1] != 3:
            raise ValueError("queries must be (n, 3)")
        dist = np.full(len(q), np.inf)
        idx = np.full(len(q), self.n, np.int64)
        if self.n == 0 or len(q) == 0 or not bound > 0:
            return dist, idx
        ub2 = float(bound) * float(bound)
        parts = max(1, min(int(threads), len(q) // 4096))
        cuts = np.linspace(0, len(q), parts + 1).astype(np.int64)

        def run(i):
            a, b = cuts[i], cuts[i + 1]
            _nearest(self.sorted, self.order, self.start, self.lo, self.h, self.dims,
                     q[a:b], ub2, dist[a:b], idx[a:b])

        if parts == 1:
            run(0)
        else:
            from concurrent.futures import ThreadPoolExecutor

            with ThreadPoolExecutor(max_workers=parts) as ex:
                list(ex.map(run, range(parts)))
        return dist, idx


@njit(**_JIT, aot="void(f8[:, ::1], i8[::1], i8[::1], f8[::1], f8, i8[::1], f8[:, ::1], f8, "
                  "f8[::1], i8[::1])")
def _nearest(sp, order, start, lo, h, dims, qs, ub2, dist, idx):
    d0, d1, d2 = dims[0], dims[1], dims[2]
    rmax = max(d0, max(d1, d2))
    # a point's cell may be off by one where it lies within rounding of a cell face: every
    # bound below is lowered by far more than that error (as in _knn)
    eps = _face_eps(lo, h, d0, d1, d2)
    qc, qorder = _query_cells(qs, lo, h, dims)
    for qi in range(qs.shape[0]):
        q = qorder[qi]
        x, y, z = qs[q, 0], qs[q, 1], qs[q, 2]
        c0, c1, c2 = qc[q, 0], qc[q, 1], qc[q, 2]
        best = ub2
        bj = -1
        r = 0
        while True:
            for a in range(max(c0 - r, 0), min(c0 + r, d0 - 1) + 1):
                ea = abs(a - c0) == r
                ga = max(max(lo[0] + a * h - x, x - (lo[0] + (a + 1) * h)) - eps, 0.0)
                ga = ga * ga
                if ga >= best:
                    continue
                for b in range(max(c1 - r, 0), min(c1 + r, d1 - 1) + 1):
                    eb = ea or abs(b - c1) == r
                    gb = max(max(lo[1] + b * h - y, y - (lo[1] + (b + 1) * h)) - eps, 0.0)
                    gb = ga + gb * gb
                    if gb >= best:
                        continue
                    base = (a * d1 + b) * d2
                    for c in range(max(c2 - r, 0), min(c2 + r, d2 - 1) + 1):
                        if not (eb or abs(c - c2) == r):
                            continue   # inside the shell: visited
                        gc = max(max(lo[2] + c * h - z, z - (lo[2] + (c + 1) * h)) - eps,
                                 0.0)
                        if gb + gc * gc >= best:
                            continue
                        cc = base + c
                        for j in range(start[cc], start[cc + 1]):
                            dx = x - sp[j, 0]
                            dy = y - sp[j, 1]
                            dz = z - sp[j, 2]
                            s = 0.0 + dx * dx
                            s = s + dy * dy
                            s = s + dz * dz
                            if s < best or (s == best and bj >= 0 and order[j] < bj):
                                best = s
                                bj = order[j]
            if r >= rmax:
                break
            g = _outside(x, y, z, c0, c1, c2, r, lo, h, d0, d1, d2) - eps
            if g == np.inf or (g > 0 and best < g * g * (1.0 - 1e-12)):
                break
            r += 1
        if bj >= 0:
            dist[q] = np.sqrt(best)
            idx[q] = bj
