"""The fast paths of nbv's planning step (issue 9, "one view on 1M points < 1 s"): the
density grid of Alg. 2 against brute force, the cropped trees and normals against full
trees, the subsampled k-means / frontier and their weights. Known answers, no timing (timing
is in bench/bench_nbv.py)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from surfcli.nbv import classification as cl
from surfcli.nbv.hypotheses import (estimate_normals, frontier_hypotheses, kmeans,
                                    points_near)


def _brute_digital_ball(P: np.ndarray, r: float, R: int) -> np.ndarray:
    """Per point: points whose cell centre lies within R cells of the point's cell centre,
    on the same lattice as DensityGrid (origin at the cloud's minimum)."""
    h = r / R
    I = np.floor((P - P.min(axis=0)) / h).astype(np.int64)
    d = I[:, None, :] - I[None, :, :]
    return np.sum(np.sum(d * d, axis=2) <= R * R, axis=1)


@pytest.mark.parametrize("R", [1, 2, 3])
def test_density_grid_counts_are_the_digital_ball(R):
    rng = np.random.default_rng(0)
    P = np.concatenate([rng.uniform(0, 0.006, (700, 3)),            # a dense lump
                        rng.uniform(0.02, 0.03, (150, 3))])          # and a sparse one
    ref = _brute_digital_ball(P, 0.002, R)
    dense = cl.DensityGrid(P, 0.002, R)
    hashed = cl.DensityGrid(P, 0.002, R, max_dense_blocks=0)         # the sort path
    assert np.array_equal(dense.counts(), ref)
    assert np.array_equal(hashed.counts(), ref)
    # counts of a subset (mask), e.g. outliers only
    m = np.arange(len(P)) % 3 == 0
    I = np.floor((P - P.min(axis=0)) / (0.002 / R)).astype(np.int64)
    d = I[:, None, :] - I[None, m, :]
    assert np.array_equal(dense.counts(m), np.sum(np.sum(d * d, axis=2) <= R * R, axis=1))


def test_density_grid_any_near_matches_brute_force():
    rng = np.random.default_rng(1)
    P = rng.uniform(0, 0.02, (1500, 3))
    flag = rng.random(len(P)) < 0.05
    q = np.flatnonzero(~flag)
    g = cl.DensityGrid(P, 0.002, 2)
    I = np.floor((P - P.min(axis=0)) / 0.001).astype(np.int64)
    d = I[q][:, None, :] - I[None, flag, :]
    ref = np.any(np.sum(d * d, axis=2) <= 4, axis=1)
    got = g.any_near(flag, q)
    assert ref.any() and not ref.all() and np.array_equal(got, ref)
    assert not g.any_near(np.zeros(len(P), bool), q).any()


def test_density_grid_close_to_the_exact_ball_on_a_surface():
    # a noisy, nearly axis-aligned plane, 4 points/mm^2 (the exact ball holds ~50): the
    # grid's mean count is within 6 % of the ball's (its section in the plane of the
    # centre cell is 13 cells of 1 mm^2 against pi r^2 = 12.6 mm^2; over all orientations
    # the mean section is 0.952 of the disc, docs/nbv.md), and no point is near 30 or 80
    rng = np.random.default_rng(2)
    n = 40_000
    xy = rng.uniform(0, 0.1, (n, 2))
    P = np.column_stack((xy, 0.02 * xy[:, 0] + rng.normal(0, 2e-5, n)))
    exact = cKDTree(P).query_ball_point(P, 0.002, return_length=True)
    grid = cl.DensityGrid(P, 0.002, 2).counts()
    inner = np.all((xy > 0.003) & (xy < 0.097), axis=1)
    ratio = grid[inner].mean() / exact[inner].mean()
    assert 0.94 < ratio < 1.06, ratio
    assert np.mean(grid[inner] >= 30) > 0.99 and np.mean(grid[inner] >= 80) < 0.01


@pytest.mark.parametrize("density", ["grid", "kdtree"])
def test_classes_dense_sparse_and_bad_method(density):
    from test_nbv import dense_and_sparse_planes

    dense, sparse, P = dense_and_sparse_planes()
    cfg = cl.ClassifyConfig(min_neighbours=60, density=density)
    st = cl.classify_points(cl.PointClasses(), P, np.ones(len(P), bool),
                            np.zeros(len(P), bool), 0, cfg)
    c = st.classes()
    inner = (dense[:, 0] > 0.002) & (dense[:, 0] < 0.006) & (dense[:, 1] > 0.002) \
        & (dense[:, 1] < 0.008)
    assert np.all(c[:len(dense)][inner] == cl.CORE)
    assert np.all(c[len(dense):][sparse[:, 0] > 0.013] == cl.OUTLIER)
    fx = st.points[c == cl.FRONTIER, 0]
    assert len(fx) and fx.min() > 0.0075 and fx.max() < 0.0125
    with pytest.raises(ValueError, match="density"):
        cl.classify_points(cl.PointClasses(), P, np.ones(len(P), bool),
                           np.zeros(len(P), bool), 0, cl.ClassifyConfig(density="octree"))


def test_points_near_is_a_superset_and_near_tree_answers_the_same():
    from surfcli.nbv.dplanes import near_tree

    rng = np.random.default_rng(3)
    P = rng.uniform(0, 0.2, (60_000, 3))
    Q = rng.uniform(0.05, 0.1, (300, 3))
    r = 0.004
    within = np.unique(np.concatenate(cKDTree(P).query_ball_point(Q, r)).astype(np.int64))
    sel = points_near(P, Q, r)
    assert set(within) <= set(sel) and len(sel) < len(P) / 3
    full = cKDTree(P).query(Q, k=1, distance_upper_bound=r)[0]
    part = near_tree(P, Q, r).query(Q, k=1, distance_upper_bound=r)[0]
    assert np.array_equal(np.isfinite(full), np.isfinite(part))
    assert np.allclose(full[np.isfinite(full)], part[np.isfinite(part)])
    assert near_tree(P, Q + 5.0, r) is None and near_tree(P, np.zeros((0, 3)), r) is None


def test_estimate_normals_cropped_equals_full_tree():
    rng = np.random.default_rng(4)
    n = 80_000  # > 50k: the cropped path
    xy = rng.uniform(0, 0.2, (n, 2))
    z = 0.03 * np.sin(20 * xy[:, 0]) + rng.normal(0, 1e-5, n)
    P = np.column_stack((xy, z))
    qi = rng.choice(n, 500, replace=False)
    vp = P[qi] + [0, 0, 0.6]
    a = estimate_normals(P, P[qi], vp)                       # cropped (3.5 mm)
    b = estimate_normals(P, P[qi], vp, crop_m=None)          # one tree of all points
    c = estimate_normals(P, P[qi], vp, crop_m=0.0005)        # crop too small: re-asked
    assert np.allclose(a, b) and np.allclose(c, b)
    assert np.all(a[:, 2] > 0.8)                             # toward the viewpoints


def test_kmeans_subsampled_is_deterministic_and_labels_all_rows():
    rng = np.random.default_rng(5)
    c = np.array([[0, 0], [5, 5], [0, 5], [5, 0]], float)
    X = np.concatenate([rng.normal(ci, 0.2, (3000, 2)) for ci in c])
    C1, l1 = kmeans(X, 4, seed=3, max_points=256)
    C2, l2 = kmeans(X, 4, seed=3, max_points=256)
    assert np.array_equal(l1, l2) and np.allclose(C1, C2)
    assert np.allclose(np.sort(C1, axis=0), np.sort(c, axis=0), atol=0.05)
    assert len(l1) == len(X) and np.all(np.bincount(l1) > 2900)
    # below the cap it is the plain Lloyd's
    Cf, lf = kmeans(X[:200], 4, seed=3)
    Cs, ls = kmeans(X[:200], 4, seed=3, max_points=256)
    assert np.array_equal(lf, ls) and np.allclose(Cf, Cs)


def test_frontier_hypotheses_on_a_subset_scale_to_the_whole_frontier():
    from surfcli.nbv.loop import subsample_frontier

    idx = np.arange(100, 10_100)
    sub, w = subsample_frontier(idx, 2_000, seed=7)
    assert len(sub) == 2_000 and w == pytest.approx(5.0) and set(sub) <= set(idx)
    assert np.array_equal(sub, np.sort(sub))
    same, w1 = subsample_frontier(idx, None, seed=7)
    assert same is not None and len(same) == len(idx) and w1 == 1.0
    pts = np.column_stack((np.repeat([0.0, 0.2], 1000), np.zeros(2000), np.zeros(2000)))
    nrm = np.tile([0, 0, 1.0], (2000, 1))
    H, _ = frontier_hypotheses(pts, nrm, 0.65, n_total=10_000)
    # noc = 1 + 10000 // 200 = 51 from |F|, clipped to the 2 distinct sub-hypotheses
    assert len(H) == 2 and sum(h.size for h in H) == 10_000


def test_score_frontier_weight_scales_n_visible():
    from surfcli.nbv.scoring import Camera, score_poses
    from surfcli.nbv.voi import camera_looking_along

    cam = Camera(np.array([[500, 0, 320], [0, 500, 240], [0, 0, 1.0]]), 640, 480, 0.3, 1.2)
    T = camera_looking_along(np.array([[0, 0, 0.65]]), np.array([[0, 0, -1.0]]))
    pts, nrm = np.zeros((10, 3)), np.tile([0, 0, 1.0], (10, 1))
    z3 = np.zeros((0, 3))
    _, nv1, _ = score_poses(T, np.zeros(1), np.zeros(3), pts, nrm, z3, z3, np.zeros(0), cam)
    _, nv4, _ = score_poses(T, np.zeros(1), np.zeros(3), pts, nrm, z3, z3, np.zeros(0), cam,
                            frontier_weight=4.0)
    assert nv1[0] == 10 and nv4[0] == 40


def test_one_blas_thread_restores_the_thread_count():
    from threadpoolctl import threadpool_info

    from surfcli.nbv._blas import one_blas_thread

    def blas():
        return [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]

    before = blas()
    with one_blas_thread():
        assert blas() and all(n == 1 for n in blas())
        x = np.ones((50, 50)) @ np.ones((50, 50))

    @one_blas_thread()
    def inside():
        return blas()

    assert all(n == 1 for n in inside())
    assert blas() == before and x[0, 0] == 50
