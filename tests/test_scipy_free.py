"""The scipy-free pieces of ``localize --input`` give scipy's answers: the nearest-neighbour
spacing (cKDTree), the exact kNN of the rows the grid search leaves (cKDTree), connected
components (scipy.sparse.csgraph) and the 2-d hull (ConvexHull's vertices, counter-clockwise)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components as scipy_components
from scipy.spatial import ConvexHull, cKDTree

from surfcli.geometry.knn_grid import knn_distances
from surfcli.geometry.hull import convex_hull_xy
from surfcli.runs.clouds import median_spacing
from surfcli.rus import region_growing as rg
from surfcli.rus.region_growing_jit import connected_components, knn_rows_brute
from surfcli.rus.sweep_endpoints import convex_hull_2d, sweep_endpoints


def _quantised_cloud(rng, n, step=0.01):
    """A surface-like cloud on a grid of ``step``: many equal distances and duplicates."""
    xy = rng.uniform(0, 1, (n, 2))
    z = 0.1 * np.sin(6 * xy[:, 0]) * np.cos(4 * xy[:, 1])
    return np.round(np.column_stack([xy, z]) / step) * step


def _scipy_spacing(points):
    d, _ = cKDTree(points).query(points, k=2)
    nn = d[:, 1]
    nn = nn[nn > 0]
    return float(np.median(nn)) if nn.size else 0.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_nearest_distances_and_median_spacing_are_ckdtrees(seed):
    rng = np.random.default_rng(seed)
    for pts in (_quantised_cloud(rng, 3000), _quantised_cloud(rng, 5000, 0.003),
                rng.normal(size=(4000, 3)) * [0.2, 0.1, 0.01]):
        d = knn_distances(pts, pts, 2)
        np.testing.assert_array_equal(d, cKDTree(pts).query(pts, k=2)[0])
        assert median_spacing(pts) == _scipy_spacing(pts)
    base = _quantised_cloud(rng, 600, 0.002)
    dup = np.vstack([base, base[:200]])  # a third of the points twice: their 0 is dropped
    assert median_spacing(dup) == _scipy_spacing(dup) > 0
    assert median_spacing(np.repeat(base, 2, axis=0)) == 0.0  # all twice: no spacing left
    flat = _quantised_cloud(rng, 2000)[:, :2]  # 2-d points: the same distances
    assert median_spacing(flat) == _scipy_spacing(flat)
    assert median_spacing(np.zeros((5, 3))) == 0.0  # all duplicates: no spacing


def test_median_spacing_known_grid():
    g = np.stack(np.meshgrid(np.arange(30), np.arange(40), indexing="ij"), -1).reshape(-1, 2)
    pts = np.column_stack([g * 0.002, np.zeros(len(g))])
    assert median_spacing(pts) == pytest.approx(0.002, rel=1e-12)


def test_brute_knn_rows_match_ckdtree_up_to_the_order_of_ties():
    rng = np.random.default_rng(3)
    p32 = np.ascontiguousarray(_quantised_cloud(rng, 4000, 0.004), dtype=np.float32)
    rows = np.sort(rng.choice(len(p32), 150, replace=False))
    p64 = p32.astype(np.float64)
    for k in (1, 31, 101, 202):
        mine = knn_rows_brute(p32, rows, k)
        dref, iref = cKDTree(p64).query(p64[rows], k=k)
        dref, iref = dref.reshape(len(rows), k), iref.reshape(len(rows), k)
        dmine = np.sqrt(((p64[rows, None, :] - p64[mine]) ** 2).sum(-1))
        np.testing.assert_allclose(dmine, dref, rtol=0, atol=1e-12)
        e = p64[rows][:, None, :] - p64[mine]
        d2 = ((0.0 + e[..., 0] ** 2) + e[..., 1] ** 2) + e[..., 2] ** 2  # cKDTree's sum
        # ascending, and equal distances in index order
        assert np.all(np.diff(d2, axis=1) >= 0)
        tie = np.diff(d2, axis=1) == 0
        assert np.all(np.diff(mine, axis=1)[tie] > 0)
        # the same sets where no tie straddles the k-th place
        full = cKDTree(p64).query(p64[rows], k=min(k + 1, len(p64)))[0].reshape(len(rows), -1)
        clear = full[:, k - 1] < full[:, k] if k < len(p64) else np.ones(len(rows), bool)
        assert clear.any()
        np.testing.assert_array_equal(np.sort(mine[clear], 1), np.sort(iref[clear], 1))
    assert tie.any()  # the quantised cloud has ties to order


def test_exact_rows_rank_like_the_scipy_backend():
    """Ranked by FLANN's distance with ties in index order (the isolated rows' ranking), the
    brute force and scipy's kd-tree give the same lists where no tie straddles the end."""
    rng = np.random.default_rng(4)
    p32 = np.ascontiguousarray(_quantised_cloud(rng, 3000, 0.005), dtype=np.float32)
    rows = np.arange(0, len(p32), 7)
    k = 101
    a_i, a_d = rg._rank_by_flann_distance(p32, rg._exact_knn_rows(p32, k, rows), rows=rows)
    b_i, b_d = rg._rank_by_flann_distance(p32, rg._knn_search(p32, k, "scipy", rows=rows),
                                          rows=rows)
    o_a, o_b = np.lexsort((a_i, a_d)), np.lexsort((b_i, b_d))
    a_i, b_i = np.take_along_axis(a_i, o_a, 1), np.take_along_axis(b_i, o_b, 1)
    # rows whose k-th and (k+1)-th float64 distances differ: the k nearest are one set
    p64 = p32.astype(np.float64)
    d64 = cKDTree(p64).query(p64[rows], k=k + 1)[0]
    clear = d64[:, k - 1] < d64[:, k]
    assert clear.mean() > 0.5
    np.testing.assert_array_equal(a_d[clear], b_d[clear])
    np.testing.assert_array_equal(a_i[clear], b_i[clear])


def test_knn_graph_grid_equals_the_scipy_backend_on_ties():
    rng = np.random.default_rng(5)
    pts = _quantised_cloud(rng, 2500, 0.006)
    pts = np.vstack([pts, [[5.0, 5.0, 5.0], [5.0, 5.0, 5.01]]])  # an isolated pair
    a = rg.knn_graph(pts, 60, exact_cuts=(30,))
    b = rg.knn_graph(pts, 60, exact_cuts=(30,), backend="scipy")
    np.testing.assert_array_equal(a.sqdist, b.sqdist)
    for cut in (30, 60):
        np.testing.assert_array_equal(np.sort(a.index[:, :cut], 1), np.sort(b.index[:, :cut], 1))


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_connected_components_label_like_csgraph(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(50, 400))
    m = int(rng.integers(0, n))
    rows = rng.integers(0, n, m)
    cols = rng.integers(0, n, m)
    rows = np.concatenate([rows, rows[:5], [0]])  # duplicate edges and a self loop
    cols = np.concatenate([cols, cols[:5], [0]])
    g = csr_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n, n))
    ncomp, ref = scipy_components(g, directed=False)
    mine = connected_components(n, rows.astype(np.int64), cols.astype(np.int64))
    np.testing.assert_array_equal(mine, ref)
    assert mine.max() + 1 == ncomp


def test_connected_components_known_graph():
    # 0-3-5 chain, 1-2 pair, 4 and 6 isolated, edges given out of order and reversed
    rows = np.array([5, 2, 3], np.int64)
    cols = np.array([3, 1, 0], np.int64)
    np.testing.assert_array_equal(connected_components(7, rows, cols), [0, 1, 1, 0, 2, 0, 3])
    np.testing.assert_array_equal(connected_components(3, np.zeros(0, np.int64),
                                                       np.zeros(0, np.int64)), [0, 1, 2])


def _hull_cases(rng):
    for t in range(120):
        n = int(rng.integers(3, 600))
        kind = t % 6
        if kind == 0:
            yield rng.normal(size=(n, 2))
        elif kind == 1:  # a thin diagonal band: Qhull's initial triangle searched over all
            u = rng.uniform(-1, 1, n)
            v = rng.normal(size=n) * 10 ** rng.uniform(-6, -3)
            yield np.column_stack([u + v, u - v])
        elif kind == 2:  # a ring: most points are vertices
            a = rng.uniform(0, 2 * np.pi, n)
            yield np.column_stack([np.cos(a), np.sin(a)]) * 0.1 + [-0.2, 0.5]
        elif kind == 3:  # duplicated rows
            xy = rng.normal(size=(n, 2))
            yield np.vstack([xy, xy[rng.integers(0, n, n // 2 + 1)]])
        elif kind == 4:  # quantised: collinear points and ties (Qhull's merges)
            yield np.round(rng.normal(size=(n, 2)) * 4) / 4
        else:  # a flattened subject, metres
            yield rng.uniform(0, 1, (n, 2)) * [0.1, 0.05] + [-0.26, 0.52]


def test_hull_vertices_are_qhulls_counter_clockwise_from_the_lowest_point():
    for xy in _hull_cases(np.random.default_rng(11)):
        v = convex_hull_xy(xy)
        ref = ConvexHull(xy).vertices
        assert {tuple(p) for p in xy[v]} == {tuple(p) for p in xy[ref]}
        h = xy[v]
        area2 = np.sum(h[:, 0] * np.roll(h[:, 1], -1) - np.roll(h[:, 0], -1) * h[:, 1])
        assert area2 > 0                                   # counter-clockwise
        assert v[0] == np.lexsort((xy[:, 1], xy[:, 0]))[0]  # from the smallest (x, y)
        np.testing.assert_array_equal(convex_hull_2d(xy), h)
    assert len(convex_hull_xy(np.zeros((6, 2)))) < 3        # coincident points: no hull


def test_hull_with_collinear_points_known_answer():
    # a 5 x 4 grid: only the 4 corners are vertices; counter-clockwise
    g = np.stack(np.meshgrid(np.arange(5.0), np.arange(4.0), indexing="ij"), -1).reshape(-1, 2)
    h = convex_hull_2d(g)
    assert {tuple(p) for p in h} == {(0.0, 0.0), (4.0, 0.0), (4.0, 3.0), (0.0, 3.0)}
    area2 = np.sum(h[:, 0] * np.roll(h[:, 1], -1) - np.roll(h[:, 0], -1) * h[:, 1])
    assert area2 == pytest.approx(24.0)  # twice the area, positive: counter-clockwise
    np.testing.assert_array_equal(h, [[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.0]])
    # a triangle with points on its edges and inside, in general position otherwise
    rng = np.random.default_rng(2)
    tri = np.array([[0.0, 0.0], [1.0, 0.1], [0.3, 0.9]])
    w = rng.dirichlet([1, 1, 1], 300)
    xy = np.vstack([w @ tri, tri])
    h = convex_hull_2d(xy)
    assert {tuple(p) for p in h} == {tuple(p) for p in tri}


def test_sweep_endpoints_are_the_same_as_with_qhull():
    """The end points are the axis' crossings of the hull's edges: the same edges give the
    same numbers, bit for bit, whichever vertex the hull's list starts at."""
    from surfcli.rus.sweep_endpoints import line_hull_intersections, principal_axis_2d

    rng = np.random.default_rng(6)
    for _ in range(30):
        xy = rng.normal(size=(int(rng.integers(20, 600)), 2)) * [0.08, 0.02]
        ep = sweep_endpoints(xy)
        c, u, _ = principal_axis_2d(xy)
        t0, t1 = line_hull_intersections(xy[ConvexHull(xy).vertices], c, u)
        np.testing.assert_array_equal(ep.start, c + t0 * u)
        np.testing.assert_array_equal(ep.end, c + t1 * u)
    with pytest.raises(ValueError, match="collinear"):
        sweep_endpoints(np.column_stack([np.arange(5.0), np.arange(5.0)]))
