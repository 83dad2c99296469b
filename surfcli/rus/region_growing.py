"""Colour-based region growing with the semantics of PCL's ``pcl::RegionGrowingRGB``.

The RUS paper (§III-C) clusters the 5 mm voxel cloud with "the color-based region growing
clustering algorithm [16]" (Zhan, Liang and Xiao 2009) as PCL implements it, with a distance
threshold 5, point colour threshold 10 and region colour threshold 10. PCL's algorithm, as
``region_growing_rgb.hpp`` (PCL 1.13) runs it with normals and curvature tests off, has four
steps; this module reproduces each one exactly, vectorised:

1. **Neighbours.** The ``region_neighbours`` (PCL ``setNumberOfRegionNeighbours``, 100)
   nearest neighbours of every point, the point itself included, with squared distances, as
   PCL's FLANN kd-tree returns them: float32 distances summed as FLANN does, and among
   neighbours at exactly the same distance across the 30th or 100th place the ones FLANN's
   search meets first (:func:`knn_graph`, :mod:`surfcli.rus.flann_ties`).
2. **Growing.** Seeds are taken in point-index order; a region grows from a point to those of
   its first ``neighbours`` (``setNumberOfNeighbours``, 30) nearest neighbours whose colour is
   within ``point_color_threshold`` (Euclidean RGB 0..255, ``<=``) of that point's colour.
   No distance limit applies here: PCL's distance threshold is used only in step 3.
   Growth along directed kNN edges from the lowest unlabelled index: each segment is the set
   reachable from its seed minus earlier segments. We compute it with strongly connected
   components (``scipy.sparse.csgraph``): a weakly connected component that is strongly
   connected is one segment, and only the rest are resolved in order on the (small)
   condensation graph, so the result equals PCL's sequential breadth-first search.
3. **Merging by colour.** Segment neighbours are the segments met in the members' 100-NN lists,
   with the smallest squared point distance, the 100 nearest kept per segment. In segment
   order, a segment gives its label to each unlabelled neighbour closer than
   ``distance_threshold_m`` whose mean colour (integer-truncated) differs by less than
   ``region_color_threshold``. Because a segment can only be labelled by an earlier one, the
   labelling is a forest (each segment's parent is the lowest-index segment that claims it)
   and is resolved by pointer jumping.
4. **Small regions.** In region order, a region with fewer than ``min_cluster_size`` points is
   merged into the region of its nearest neighbouring segment (by distance, whatever its
   colour); regions still below the minimum, or above ``max_cluster_size``, are dropped.
   Among segments at exactly the same distance the one PCL takes is the first after its
   ``std::sort`` on the distance alone, which is not stable: we replay GCC's libstdc++
   introsort on the lists PCL builds (:mod:`surfcli.rus.stdsort`), where ties occur.

PCL's remaining freedom is the float32 centroid of a voxel of several points, which it sums
in the order of an unstable sort (``docs/localize.md``, "Agreement with PCL 1.13"); with the
voxel centroids PCL computes, the partition is PCL's exactly on the real clouds we have.

A literal, slow transcription of PCL's loops lives in
:mod:`surfcli.rus.region_growing_reference`; the tests and ``bench/bench_localize.py`` compare
the two partitions.

Units: positions in metres, so ``distance_threshold_m`` is in metres (``docs/localize.md``
explains why the paper's "5" is read as 5 cm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from surfcli import cores
from surfcli.rus.stdsort import std_sort_order


@dataclass
class KnnGraph:
    """k nearest neighbours of every point, the point itself first.

    Attributes
    ----------
    index : (n, k) int32 or int64
        Neighbour indices, nearest first.
    sqdist : (n, k) float32
        Squared distances (m²) as FLANN computes them (float32), non-decreasing along
        each row.
    """

    index: np.ndarray
    sqdist: np.ndarray

    @property
    def k(self) -> int:
        return int(self.index.shape[1])


def knn_graph(points: np.ndarray, k: int, backend: str = "grid",
              exact_cuts: tuple[int, ...] | None = ()) -> KnnGraph:
    """The ``k`` nearest neighbours of each of ``points`` (n, 3), as PCL's ``KdTree`` (FLANN)
    returns them. ``k`` is capped at n (PCL returns all points when k exceeds the cloud).

    - Positions are rounded to float32, as PCL stores them, and squared distances are
      FLANN's ``L2_Simple<float>``: ``(dx² + dy²) + dz²`` in float32. PCL's region growing
      compares these values for equality (which segment is nearest), so they must be the
      same bits, not merely close.
    - Ties: points at exactly the same distance are ordered as FLANN's search meets them
      (:mod:`surfcli.rus.flann_ties`) wherever such a tie straddles one of ``exact_cuts``
      or the k-th place, so that the first c neighbours are FLANN's set for each cut c
      (region growing uses the first ``neighbours`` and all ``k``). ``None``: no tie
      emulation (distance order, then the search backend's). Elsewhere the order of tied
      points is the backend's: region growing does not depend on it.

    ``backend``: ``"grid"`` (the default: an exact search on a uniform grid, compiled, two
    threads, ranked by FLANN's distance directly, :func:`_grid_knn`; no Open3D import),
    ``"open3d"`` (nanoflann in float32, multi-threaded) or ``"scipy"`` (``cKDTree``, all
    cores). All are exact; the kd-tree backends search a margin of 16 extra neighbours and
    re-rank them by FLANN's distance. The backends give the same distances and the same
    neighbour sets at every cut; they differ only in the order of equally distant points
    away from the cuts."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (n, 3), got {points.shape}")
    if backend not in ("grid", "open3d", "scipy"):
        raise ValueError(f"backend must be 'grid', 'open3d' or 'scipy', got {backend!r}")
    if not np.isfinite(points).all():
        raise ValueError("points must be finite (drop NaN and infinite points first)")
    p32 = np.ascontiguousarray(points, dtype=np.float32)
    n = len(points)
    k = max(1, min(int(k), n))
    from surfcli.rus import region_growing_jit as jit

    if backend == "grid" and not jit.HAVE_NUMBA:
        backend = "open3d"
    cuts = None if exact_cuts is None else \
        sorted({int(c) for c in exact_cuts if 0 < int(c) < k} | {k})
    if backend == "grid":
        idx, d2 = _grid_knn_graph(p32, k, cuts)
    else:
        idx, d2 = _kdtree_knn_graph(p32, k, backend, cuts)
    # the query point is its own nearest neighbour; put it first where a duplicate
    # position made the search list another point at distance 0 before it
    own = idx[:, 0] != np.arange(n)
    if own.any():
        rows = np.flatnonzero(own)
        hit = idx[rows] == rows[:, None]
        found = hit.any(axis=1)
        rows, pos = rows[found], np.argmax(hit[found], axis=1)
        idx[rows, pos] = idx[rows, 0]
        idx[rows, 0] = rows
    return KnnGraph(idx, d2)


def _grid_knn_graph(p32: np.ndarray, k: int, cuts: list[int] | None):
    """:func:`knn_graph` by the grid search: (index (n, k) int64, sqdist (n, k) float32).

    The grid ranks by FLANN's distance itself (equal distances in index order) and also
    finds the (k + 1)-th distance, to see a tie that straddles the k-th place: those rows
    are searched again wider (:func:`_wide_rows`). FLANN's order is then given to the ties
    that straddle a cut."""
    n = len(p32)
    if k + 1 >= n:  # the whole cloud is every list: no place beyond the k-th to search
        idx, d2, _ = _grid_knn(p32, n)
        if cuts is not None:
            _flann_tie_order(p32, idx, d2, [c for c in cuts if c < n])
        return np.ascontiguousarray(idx[:, :k]), np.ascontiguousarray(d2[:, :k])
    idx, d2, tail = _grid_knn(p32, k)
    wide = np.flatnonzero(tail == d2[:, k - 1])
    tree = None
    if cuts is not None:
        tree = _flann_tie_order(p32, idx, d2, [c for c in cuts if c < k], skip=wide)
    if wide.size:
        w_i, w_d = _wide_rows(p32, wide, k, cuts, tree)
        idx[wide], d2[wide] = w_i, w_d
    return idx, d2


def _wide_rows(p32, rows, k, cuts, tree=None):
    """The first k neighbours of ``rows``, whose distance plateau reaches past the k-th
    place, from an exact search (:func:`_exact_knn_rows`) wide enough to hold the whole
    plateau, ranked by FLANN's distance (stable: equal distances in the search's order)
    and with FLANN's tie order at the cuts; (index, sqdist) of shape (len(rows), k)."""
    n = len(p32)
    kk = min(n, 2 * (k + 1))
    idx, d2 = _rank_by_flann_distance(p32, _exact_knn_rows(p32, kk, rows), rows=rows)
    while kk < n:
        w = np.flatnonzero(d2[:, kk - 1] <= d2[:, k - 1])
        if w.size == 0:
            break
        kk = min(n, 2 * kk)
        idx_w, d2_w = _rank_by_flann_distance(p32, _exact_knn_rows(p32, kk, rows[w]),
                                              rows=rows[w])
        m = len(rows)
        idx = np.concatenate([idx, np.zeros((m, kk - idx.shape[1]), idx.dtype)], axis=1)
        d2 = np.concatenate([d2, np.full((m, kk - d2.shape[1]), np.inf, np.float32)], axis=1)
        idx[w], d2[w] = idx_w, d2_w
    if cuts is not None:
        _flann_tie_order(p32, idx, d2, [c for c in cuts if c < idx.shape[1]], qrows=rows,
                         tree=tree)
    return idx[:, :k], d2[:, :k]


def _kdtree_knn_graph(p32: np.ndarray, k: int, backend: str, cuts: list[int] | None):
    """:func:`knn_graph` by a kd-tree (``"open3d"`` or ``"scipy"``): the tree ranks by its
    own float32 distance, which may differ from FLANN's in the last bit, so a margin of 16
    extra neighbours is re-ranked by FLANN's distance; (index, sqdist) as
    :func:`_grid_knn_graph`."""
    from surfcli.rus import region_growing_jit as jit

    n = len(p32)
    kk = min(n, k + 16)
    idx = _knn_search(p32, kk, backend)
    if jit.HAVE_NUMBA:
        idx, d2 = jit.rank_by_flann_distance(p32, idx)
    else:
        idx, d2 = _rank_by_flann_distance(p32, idx)
    # A plateau of equal distances may reach beyond the margin: search those rows wider.
    while kk < n:
        wide = np.flatnonzero(d2[:, kk - 1] <= d2[:, k - 1])
        if wide.size == 0:
            break
        kk = min(n, 2 * kk)
        idx_w, d2_w = _rank_by_flann_distance(p32, _knn_search(p32, kk, backend, rows=wide),
                                              rows=wide)
        idx = np.concatenate([idx, np.zeros((n, kk - idx.shape[1]), idx.dtype)], axis=1)
        d2 = np.concatenate([d2, np.full((n, kk - d2.shape[1]), np.inf, np.float32)], axis=1)
        idx[wide], d2[wide] = idx_w, d2_w
    if cuts is not None:
        _flann_tie_order(p32, idx, d2, [c for c in cuts if c < idx.shape[1]])
    return np.ascontiguousarray(idx[:, :k]), np.ascontiguousarray(d2[:, :k])


_GRID_SAMPLE = 64
"""Points whose k-th neighbour distance sets the grid's cell size (:func:`_grid_knn`)."""


def _grid_knn(p32: np.ndarray, k: int, threads: int | None = None):
    """(n, k) neighbour indices and FLANN float32 squared distances, nearest first (equal
    distances: lower index first), by an exact search on a uniform grid, and (n,) the
    distance of the (k + 1)-th neighbour (inf when k = n).

    The cell size is the 90th percentile of the (k + 1)-th neighbour distance of 64 points
    spread evenly over the index range (found by brute force), so that the 27 cells around
    most points hold their k + 1 nearest. Each point is compared with every point of those
    cells; its list is kept where it is provably exact (the (k + 1)-th distance is less than
    the distance from the point to the outside of the cells searched, see
    :func:`surfcli.rus.region_growing_jit.grid_knn_cells`); the other rows are searched
    again over the 125 cells around them, and what remains (isolated points) by
    :func:`_exact_knn_rows`, ranked the same way. Two threads (fewer under
    ``SURFCLI_THREADS``, ``surfcli.cores``) share the cells (the compiled loop releases the
    GIL); each row is computed by one thread alone, so the result does not depend on their
    timing."""
    from concurrent.futures import ThreadPoolExecutor

    from surfcli import cores
    from surfcli.rus import region_growing_jit as jit

    threads = cores.threads(2) if threads is None else int(threads)
    n = len(p32)
    kr = min(n, k + 1)
    out_i = np.empty((n, k), np.int64)
    out_d = np.empty((n, k), np.float32)
    tail = np.full(n, np.inf, np.float32)
    p64 = p32.astype(np.float64)
    sample = np.unique(np.linspace(0, n - 1, min(n, _GRID_SAMPLE)).astype(np.int64))
    d_k = np.sqrt(jit.kth_sqdist(p32, sample, kr))
    size = float(np.quantile(d_k, 0.9)) * 1.05
    origin = p64.min(axis=0)
    span = p64.max(axis=0) - origin
    if not size > 0 or np.any(span / size > 1.0e6):  # degenerate or absurdly fine grid
        _fill_ranked_by_index(p32, np.arange(n), kr, out_i, out_d, tail)
        return out_i, out_d, tail
    cell = np.floor((p64 - origin) / size).astype(np.int64)
    dims = cell.max(axis=0) + 1
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    order = np.argsort(key, kind="stable")
    ucell, ustart, ucount = np.unique(key[order], return_index=True, return_counts=True)
    ok = np.zeros(n, np.bool_)
    # split the cells into parts of about equal work (points x candidates ~ points²)
    w = np.cumsum(ucount.astype(np.float64) ** 2)
    bounds = sorted({0, len(ucell)} | {int(np.searchsorted(w, w[-1] * t / threads))
                                       for t in range(1, threads)})
    args = (p32, order, ucell, ustart.astype(np.int64), ucount.astype(np.int64),
            dims.astype(np.int64), origin, size, kr)
    todo = np.ones(n, np.bool_)
    for ring in (1, 2):
        with ThreadPoolExecutor(max_workers=len(bounds) - 1) as ex:
            list(ex.map(lambda b: jit.grid_knn_cells(*args, ring, b[0], b[1], todo, out_i,
                                                     out_d, tail, ok),
                        zip(bounds[:-1], bounds[1:])))
        todo = ~ok
        if not todo.any():
            break
    bad = np.flatnonzero(todo)
    if bad.size:
        _fill_ranked_by_index(p32, bad, kr, out_i, out_d, tail)
    return out_i, out_d, tail


def _fill_ranked_by_index(p32, rows, kr, out_i, out_d, tail):
    """Rows ``rows`` of ``out_i``, ``out_d`` (their first k neighbours) and ``tail`` (the
    (k + 1)-th distance, when ``kr`` = k + 1) by :func:`_ranked_by_index`."""
    k = out_i.shape[1]
    bi, bd = _ranked_by_index(p32, rows, kr)
    out_i[rows], out_d[rows] = bi[:, :k], bd[:, :k]
    if kr > k:
        tail[rows] = bd[:, k]


def _ranked_by_index(p32: np.ndarray, rows: np.ndarray, k: int):
    """The k nearest neighbours of ``rows`` by :func:`_exact_knn_rows`, ranked by FLANN's
    distance with equal distances in index order (as :func:`_grid_knn` ranks them);
    (index, d2)."""
    bi, bd = _rank_by_flann_distance(p32, _exact_knn_rows(p32, k, rows), rows=rows)
    o = np.lexsort((bi, bd))
    return np.take_along_axis(bi, o, 1), np.take_along_axis(bd, o, 1)


def _exact_knn_rows(p32: np.ndarray, k: int, rows: np.ndarray) -> np.ndarray:
    """(len(rows), k) int64 indices of the k nearest points of ``rows``, nearest first by
    the float64 distance cKDTree ranks by (over ``p32`` widened to float64), equal distances
    in index order: a compiled brute force
    (:func:`surfcli.rus.region_growing_jit.knn_rows_brute`), for the few rows the grid
    search leaves (isolated points, distance plateaus past the k-th place)."""
    from surfcli.rus import region_growing_jit as jit

    rows = np.ascontiguousarray(rows, dtype=np.int64)
    if not jit.HAVE_NUMBA:
        return _knn_search(p32, k, "scipy", rows=rows)
    return jit.knn_rows_brute(np.ascontiguousarray(p32, dtype=np.float32), rows, int(k))


def _knn_search(p32: np.ndarray, k: int, backend: str,
                rows: np.ndarray | None = None) -> np.ndarray:
    """(n or len(rows), k) int64 neighbour indices of the (query) points, nearest first."""
    q = p32 if rows is None else p32[rows]
    if backend == "open3d":
        import open3d as o3d

        nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(p32))
        nns.knn_index()
        idx, _ = nns.knn_search(o3d.core.Tensor(np.ascontiguousarray(q)), k)
        return idx.numpy().reshape(len(q), k).astype(np.int64)
    from scipy.spatial import cKDTree

    tree = cKDTree(p32.astype(np.float64))
    _, i = tree.query(q.astype(np.float64), k=k, workers=cores.scipy_workers())
    return np.asarray(i, np.int64).reshape(len(q), k)


def _rank_by_flann_distance(p32, idx, rows=None, chunk=32768):
    """Rows of ``idx`` re-sorted (stably) by FLANN's float32 squared distance; (idx, d2)."""
    out_i = np.empty_like(idx)
    out_d = np.empty(idx.shape, np.float32)
    q_all = np.arange(len(idx)) if rows is None else np.asarray(rows)
    for lo in range(0, len(idx), chunk):
        sl = slice(lo, lo + chunk)
        nb, q = idx[sl], p32[q_all[sl]]
        d2 = np.zeros(nb.shape, np.float32)
        for c in range(3):  # ((0 + dx²) + dy²) + dz², in float32 as FLANN sums
            dc = q[:, c, None] - p32[nb, c]
            d2 += dc * dc
        o = np.argsort(d2, axis=1, kind="stable")
        out_i[sl] = np.take_along_axis(nb, o, 1)
        out_d[sl] = np.take_along_axis(d2, o, 1)
    return out_i, out_d


def _flann_tie_order(p32, idx, d2, cuts, qrows=None, tree=None, skip=None):
    """Reorder, in place, the groups of equal distance that straddle a cut (positions c-1
    and c equal) into the order FLANN's search meets their points. Row r of ``idx`` lists
    the neighbours of point ``qrows[r]`` (default r); rows ``skip`` are left as they are.
    ``tree``: FLANN's tree of ``p32`` if already built. Returns the tree (None when no tie
    needed it)."""
    from surfcli.rus.flann_ties import flann_tree, flann_visit_keys

    tied = [np.flatnonzero(d2[:, c - 1] == d2[:, c]) for c in cuts]
    cand = np.unique(np.concatenate(tied)) if tied else np.zeros(0, np.int64)
    if skip is not None and len(skip):
        cand = np.setdiff1d(cand, skip)
    if cand.size == 0:
        return tree
    # the entries equal to the distance at a cut, in the rows where that tie straddles it
    sub = d2[cand]
    mask = np.zeros(sub.shape, bool)
    for c, r in zip(cuts, tied):
        r = np.flatnonzero(np.isin(cand, r))
        mask[r] |= sub[r] == sub[r, c - 1, None]
    rows, cols = np.nonzero(mask)
    rows = cand[rows]
    val = d2[rows, cols]
    if tree is None:
        tree = flann_tree(p32)
    query = rows if qrows is None else np.asarray(qrows)[rows]
    keys = flann_visit_keys(tree, p32, query, idx[rows, cols])
    order = np.lexsort(tuple(keys[::-1]) + (val, rows))
    slots = np.lexsort((cols, val, rows))
    idx[rows[slots], cols[slots]] = idx[rows[order], cols[order]]
    return tree


@dataclass
class RegionGrowingResult:
    """The partition of a cloud by :func:`region_growing_rgb`.

    Attributes
    ----------
    labels : (n,) int64
        Cluster of each point, 0..n_clusters-1 in the order of each cluster's lowest point
        index; -1 for points of dropped regions (below the minimum size with no neighbour to
        join, or above the maximum).
    n_clusters : int
    segments : (n,) int64
        The segment of each point after step 2 (growing), numbered by seed order.
    n_segments : int
        Segments after growing.
    n_regions : int
        Homogeneous regions after colour merging (step 3), before the size rule.
    """

    labels: np.ndarray
    n_clusters: int
    segments: np.ndarray
    n_segments: int
    n_regions: int

    def sizes(self) -> np.ndarray:
        """(n_clusters,) int64 points per cluster."""
        return np.bincount(self.labels[self.labels >= 0], minlength=self.n_clusters)


def color_sqdist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared Euclidean RGB distance of (..., 3) colours (0..255), as int64."""
    d = a.astype(np.int64) - b.astype(np.int64)
    return np.einsum("...k,...k->...", d, d)


def region_growing_rgb(points: np.ndarray, colors: np.ndarray, *,
                       distance_threshold_m: float = 0.05,
                       point_color_threshold: float = 10.0,
                       region_color_threshold: float = 10.0,
                       min_cluster_size: int = 50,
                       max_cluster_size: int | None = None,
                       neighbours: int = 30,
                       region_neighbours: int = 100,
                       knn: KnnGraph | None = None,
                       compiled: bool = True) -> RegionGrowingResult:
    """Partition a coloured cloud as PCL's ``RegionGrowingRGB`` does (see module docstring).

    Parameters
    ----------
    points : (n, 3) float
        Positions in metres.
    colors : (n, 3) uint8
        sRGB colours 0..255.
    distance_threshold_m : float
        ``setDistanceThreshold``: largest distance between two segments' nearest points for
        them to be merged by colour (step 3). Metres.
    point_color_threshold : float
        ``setPointColorThreshold``: largest RGB distance between a point and its neighbour
        for the region to grow (step 2).
    region_color_threshold : float
        ``setRegionColorThreshold``: segments whose mean colours differ by less merge (step 3).
    min_cluster_size, max_cluster_size : int
        ``setMinClusterSize`` / ``setMaxClusterSize`` (step 4); None: no maximum.
    neighbours : int
        ``setNumberOfNeighbours``: neighbours examined while growing (PCL default 30).
    region_neighbours : int
        ``setNumberOfRegionNeighbours``: size of each point's kNN list and of each segment's
        neighbour list (PCL default 100).
    knn : KnnGraph, optional
        Precomputed neighbours with at least ``region_neighbours`` columns (or all n points);
        computed when omitted.
    compiled : bool
        Run steps 2-4 as PCL's loops compiled by numba
        (:mod:`surfcli.rus.region_growing_jit`, the default when numba is installed) or as
        the whole-array numpy steps below; both give the same partition.

    Raises
    ------
    ValueError
        Shapes or parameters are invalid, or the cloud is empty.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (n, 3), got {points.shape}")
    n = len(points)
    if n == 0:
        raise ValueError("region growing needs at least one point")
    colors = np.asarray(colors)
    if colors.shape != (n, 3):
        raise ValueError(f"colors must be ({n}, 3), got {colors.shape}")
    if min(point_color_threshold, region_color_threshold, distance_threshold_m) < 0:
        raise ValueError("thresholds must be >= 0")
    if neighbours < 1 or region_neighbours < 1:
        raise ValueError("neighbour counts must be >= 1")
    k_list = min(region_neighbours, n)
    if knn is None:
        knn = knn_graph(points, k_list, exact_cuts=(neighbours,))
    elif knn.index.shape[0] != n or knn.k < k_list:
        raise ValueError(f"knn must have {n} rows and at least {k_list} columns")
    nb_idx = knn.index[:, :k_list]
    nb_d2 = knn.sqdist[:, :k_list]
    col = colors.astype(np.int64)

    from surfcli.rus import region_growing_jit as jit

    if jit.HAVE_NUMBA and compiled:
        segments, n_seg, region, n_reg = jit.grow_and_merge(
            nb_idx, nb_d2, col, neighbours, point_color_threshold, region_color_threshold,
            distance_threshold_m, region_neighbours, min_cluster_size)
    else:
        segments, n_seg, region, n_reg = _grow_and_merge_numpy(
            nb_idx, nb_d2, col, neighbours, point_color_threshold, region_color_threshold,
            distance_threshold_m, region_neighbours, min_cluster_size)

    # Clusters: live regions within the size bounds, numbered by their lowest point index.
    point_region = region[segments]
    reg_size = np.bincount(point_region, minlength=n_reg)
    keep = reg_size >= min_cluster_size
    if max_cluster_size is not None:
        keep &= reg_size <= max_cluster_size
    first = np.full(n_reg, n, np.int64)
    np.minimum.at(first, point_region, np.arange(n))
    kept = np.flatnonzero(keep)
    order = kept[np.argsort(first[kept], kind="stable")]
    cluster_of_region = np.full(n_reg, -1, np.int64)
    cluster_of_region[order] = np.arange(len(order))
    labels = cluster_of_region[point_region]
    return RegionGrowingResult(labels, len(order), segments, n_seg, n_reg)


def _grow_and_merge_numpy(nb_idx, nb_d2, col, neighbours, point_color_threshold,
                          region_color_threshold, distance_threshold_m, region_neighbours,
                          min_cluster_size):
    """Steps 2-4 as whole-array numpy steps (without numba; the same partition as
    :func:`surfcli.rus.region_growing_jit.grow_and_merge`). Returns (segments, n_segments,
    region of each segment, n_regions after colour merging)."""
    segments = _grow(nb_idx[:, :min(neighbours, nb_idx.shape[1])], col,
                     np.float32(point_color_threshold) ** 2)
    n_seg = int(segments.max()) + 1
    seg_size = np.bincount(segments, minlength=n_seg)

    src, tgt, d2 = _segment_neighbours(segments, n_seg, nb_idx, nb_d2, region_neighbours)

    # Step 3: mean colours as PCL computes them: float division, truncated to unsigned.
    sums = np.column_stack([np.bincount(segments, col[:, c], minlength=n_seg)
                            for c in range(3)]).astype(np.float32)
    seg_color = np.floor(sums / seg_size[:, None].astype(np.float32)).astype(np.int64)
    region = _merge_by_colour(src, tgt, d2, seg_color, n_seg,
                              np.float32(distance_threshold_m) ** 2,
                              np.float32(region_color_threshold) ** 2)
    n_reg = int(region.max()) + 1

    region = _merge_small(region, seg_size, src, tgt, d2, n_reg, int(min_cluster_size))
    return segments, n_seg, region, n_reg


# ---------------------------------------------------------------------------------------------
# Step 2: growing


def _grow(nb: np.ndarray, col: np.ndarray, thr2: np.float32) -> np.ndarray:
    """Segments of PCL's sequential growth (module docstring, step 2), numbered by seed."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    n, k = nb.shape
    c32 = col.astype(np.int32)
    dist2 = np.zeros(nb.shape, np.int32)
    for c in range(3):  # per channel: no (n, k, 3) temporary
        diff = c32[nb, c] - c32[:, c, None]
        dist2 += diff * diff
    ok = dist2 <= thr2
    ok &= nb != np.arange(n)[:, None]
    # Rows are already in order: build the CSR arrays directly, no COO sort.
    indptr = np.concatenate(([0], np.cumsum(ok.sum(axis=1))))
    cols = nb[ok].astype(np.int32)
    rows = np.repeat(np.arange(n, dtype=np.int32), np.diff(indptr))
    g = csr_matrix((np.ones(len(cols), np.int8), cols, indptr), shape=(n, n))
    n_weak, weak = connected_components(g, directed=True, connection="weak")
    n_strong, strong = connected_components(g, directed=True, connection="strong")
    # Weak components that hold a single strongly connected component are single segments.
    scc_per_weak = np.bincount(weak[np.unique(strong, return_index=True)[1]], minlength=n_weak)
    simple = scc_per_weak[weak] == 1
    unit = np.where(simple, weak, -1).astype(np.int64)  # provisional segment id per point
    if not simple.all():
        unit = _grow_sequential(rows, cols, strong, n_strong, ~simple, unit, n_weak)
    # Number segments by their lowest point index (PCL's seed order).
    _, first_idx, inv = np.unique(unit, return_index=True, return_inverse=True)
    rank = np.empty(len(first_idx), np.int64)
    rank[np.argsort(first_idx, kind="stable")] = np.arange(len(first_idx))
    return rank[inv.ravel()]


def _grow_sequential(rows, cols, strong, n_strong, hard, unit, next_id):
    """Exact sequential growth on the condensation graph of the strongly connected
    components of the points in ``hard`` (weak components with more than one SCC)."""
    from scipy.sparse import csr_matrix

    n = len(strong)
    # Condensation edges among SCCs of hard points.
    e = hard[rows] & (strong[rows] != strong[cols])
    a, b = strong[rows[e]], strong[cols[e]]
    cond = csr_matrix((np.ones(len(a), np.int8), (a, b)), shape=(n_strong, n_strong))
    cond.sum_duplicates()
    indptr, indices = cond.indptr, cond.indices
    hard_pts = np.flatnonzero(hard)
    scc_first = np.full(n_strong, n, np.int64)
    np.minimum.at(scc_first, strong[hard_pts], hard_pts)
    sccs = np.flatnonzero(scc_first < n)
    sccs = sccs[np.argsort(scc_first[sccs], kind="stable")]
    scc_label = np.full(n_strong, -1, np.int64)
    for s in sccs:  # one iteration per SCC of a non-trivial component, not per point
        if scc_label[s] >= 0:
            continue
        scc_label[s] = next_id
        frontier = np.array([s])
        while frontier.size:
            starts, stops = indptr[frontier], indptr[frontier + 1]
            if frontier.size == 1:
                nxt = indices[starts[0]:stops[0]]
            else:
                nxt = indices[_ranges(starts, stops)]
            nxt = nxt[scc_label[nxt] < 0]
            if nxt.size:
                nxt = np.unique(nxt)
                scc_label[nxt] = next_id
            frontier = nxt
        next_id += 1
    unit = unit.copy()
    unit[hard_pts] = scc_label[strong[hard_pts]]
    return unit


def _ranges(starts: np.ndarray, stops: np.ndarray) -> np.ndarray:
    """Concatenation of ``arange(start, stop)`` for each pair, vectorised."""
    lens = stops - starts
    total = int(lens.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    offs = np.repeat(starts - np.concatenate(([0], np.cumsum(lens)[:-1])), lens)
    return np.arange(total) + offs


# ---------------------------------------------------------------------------------------------
# Step 3: segment neighbours and merging by colour


def _segment_neighbours(segments, n_seg, nb_idx, nb_d2, max_neighbours):
    """Directed segment-neighbour lists (PCL ``findRegionsKNN``): for every pair of segments
    (a, b) where a member of a has a member of b in its kNN list, the smallest squared
    distance; the ``max_neighbours`` nearest b kept per a (ties: lower index first, as
    PCL's priority queue of (distance, index) pairs keeps). Sorted by (a, d2, b)."""
    import pandas as pd

    seg32 = segments.astype(np.int32)
    nb_seg = seg32[nb_idx]
    cross = nb_seg != seg32[:, None]
    a = np.broadcast_to(seg32[:, None], nb_seg.shape)[cross].astype(np.int64)
    if a.size == 0:
        z = np.zeros(0, np.int64)
        return z, z, np.zeros(0, np.float32)
    key = a * n_seg + nb_seg[cross]
    d2 = nb_d2[cross].astype(np.float32)
    # Minimum distance per (a, b): a hash group-by is several times faster than sorting.
    mins = pd.Series(d2, copy=False).groupby(key, sort=True).min()
    key = mins.index.to_numpy()
    d2 = mins.to_numpy().astype(np.float32)
    a, b = key // n_seg, key % n_seg
    # Order by (a, d2, b): the input is sorted by (a, b), so a stable sort on (a, d2) keeps
    # equal distances in b order. Non-negative float32 order equals its bit pattern's order.
    order = np.argsort((a << 32) | d2.view(np.int32).astype(np.int64), kind="stable")
    a, b, d2 = a[order], b[order], d2[order]
    counts = np.bincount(a, minlength=n_seg)
    if counts.max() > max_neighbours:
        start = np.concatenate(([0], np.cumsum(counts)[:-1]))
        rank = np.arange(len(a)) - np.repeat(start, counts)
        keep = rank < max_neighbours
        a, b, d2 = a[keep], b[keep], d2[keep]
    return a, b, d2


def _merge_by_colour(src, tgt, d2, seg_color, n_seg, dist_thr2, color_thr2):
    """Homogeneous region of each segment (PCL ``applyRegionMergingAlgorithm``, first part).

    In segment order PCL labels each unlabelled neighbour j of segment i (distance and
    colour within the thresholds) with i's label; j > i always, so j's label comes from the
    lowest such i: a forest whose roots, in index order, are the regions."""
    valid = (d2 <= dist_thr2) & (tgt > src)
    valid &= color_sqdist(seg_color[src], seg_color[tgt]) < color_thr2
    parent = np.arange(n_seg)
    if valid.any():
        cand = np.full(n_seg, n_seg, np.int64)
        np.minimum.at(cand, tgt[valid], src[valid])
        has = cand < n_seg
        parent[has] = cand[has]
        while True:  # pointer jumping: parents have lower indices, so this terminates
            nxt = parent[parent]
            if np.array_equal(nxt, parent):
                break
            parent = nxt
    roots = parent == np.arange(n_seg)
    region_of_root = np.cumsum(roots) - 1
    return region_of_root[parent]


# ---------------------------------------------------------------------------------------------
# Step 4: small regions


def _merge_small(region, seg_size, src, tgt, d2, n_reg, min_size):
    """Merge regions below ``min_size`` into the region of their nearest neighbouring
    segment, in region order, as PCL's loop in ``applyRegionMergingAlgorithm`` does.

    PCL keeps, per region, a list of (distance, segment) pairs: the outward entries of its
    segments (each segment's list in PCL's order, largest distance first), ordered by
    ``std::sort`` on the distance alone. A small region merges into the region of the first
    entry; the target's list then has its entries that now point inside set to
    (FLT_MAX, 0), receives the small region's outward entries, and is sorted again. Which of
    several segments at exactly the same distance comes first is decided by libstdc++'s
    unstable sort (:mod:`surfcli.rus.stdsort`); sensor grids produce such ties.

    Work is kept to the lists that can still be read: a list is read only when its region
    is reached as a small region, so a merge target that is already behind in the loop or
    reaches ``min_size`` never needs its list again. The first entry of an untouched
    region's list is found for all regions at once; the loop (once per small region, never
    per point) sorts a list only where exact ties make the order matter."""
    reg_size = np.bincount(region, weights=seg_size, minlength=n_reg).astype(np.int64)
    small = np.flatnonzero(reg_size < min_size)
    if small.size == 0 or src.size == 0:
        return region
    n_seg = len(region)
    # Initial region lists, in PCL's sequence: regions' segments ascending, each segment's
    # entries from the largest distance down (``src, tgt, d2`` come sorted by (a, d2, b)).
    ext = np.flatnonzero(region[src] != region[tgt])
    e_src = src[ext]
    seq = ext[np.lexsort((-ext, e_src, region[e_src]))]
    l_reg = region[src[seq]]
    l_tgt = tgt[seq].astype(np.int64)
    l_d = d2[seq].astype(np.float64)
    lptr = np.searchsorted(l_reg, np.arange(n_reg + 1))
    # First entry of every untouched list: the smallest distance, unique unless several
    # segments share it ("tie": then the sort's order decides).
    has = lptr[1:] > lptr[:-1]
    min_d = np.full(n_reg, np.inf)
    np.minimum.at(min_d, l_reg, l_d)
    at_min = l_d == min_d[l_reg]
    t_lo = np.full(n_reg, n_seg, np.int64)
    t_hi = np.full(n_reg, -1, np.int64)
    np.minimum.at(t_lo, l_reg[at_min], l_tgt[at_min])
    np.maximum.at(t_hi, l_reg[at_min], l_tgt[at_min])
    tie = has & (t_lo != t_hi)

    def initial(r):
        a, b = lptr[r], lptr[r + 1]
        return _sorted_list(l_d[a:b], l_tgt[a:b])

    reg = region.copy()
    size = reg_size.tolist()
    order = np.argsort(region, kind="stable")
    bounds = np.searchsorted(region[order], np.arange(n_reg + 1))
    members: dict[int, list[int]] = {}
    live: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # lists that may still be read
    has_l, tie_l, t_lo_l = has.tolist(), tie.tolist(), t_lo.tolist()
    for r in small.tolist():
        if size[r] >= min_size:
            continue
        lst = live.pop(r, None)
        if lst is not None:
            if len(lst[0]) == 0 or lst[0][0] == _FLT_MAX:
                continue
            nearest = int(lst[1][0])
        elif not has_l[r]:
            continue
        elif tie_l[r]:
            lst = initial(r)
            nearest = int(lst[1][0])
        else:
            nearest = t_lo_l[r]
        dest = int(reg[nearest])
        segs = members.pop(r, None)
        if segs is None:
            segs = order[bounds[r]:bounds[r + 1]].tolist()
        dest_segs = members.get(dest)
        if dest_segs is None:
            dest_segs = members[dest] = order[bounds[dest]:bounds[dest + 1]].tolist()
        dest_segs.extend(segs)
        reg[segs] = dest
        size[dest] += size[r]
        size[r] = 0
        if dest < r or size[dest] >= min_size:
            live.pop(dest, None)  # never read again
            continue
        # dest will be reached later as a small region: keep its list exactly as PCL does.
        dk, dt = live.pop(dest, None) or initial(dest)
        inside = reg[dt] == dest
        dk, dt = dk.copy(), dt.copy()
        dk[inside], dt[inside] = _FLT_MAX, 0
        rk, rt = lst if lst is not None else initial(r)
        out = reg[rt] != dest
        live[dest] = _sorted_list(np.concatenate([dk, rk[out]]), np.concatenate([dt, rt[out]]))
    return reg


_FLT_MAX = float(np.finfo(np.float32).max)


def _sorted_list(keys: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(keys, targets) in the order ``std::sort`` by key leaves them. Where no two entries
    share a key unless they are the same pair, every sort gives that order: numpy's."""
    o = np.argsort(keys, kind="stable")
    k, t = keys[o], targets[o]
    if np.any((k[1:] == k[:-1]) & (t[1:] != t[:-1])):
        o = std_sort_order(keys)
        k, t = keys[o], targets[o]
    return k, t
