"""Region growing against PCL 1.13 itself: the checked-in label dumps of PCL's output on the
real clouds (tests/data/pcl_reference/README.md), and the two sources of PCL's tie order,
libstdc++'s ``std::sort`` and FLANN's kd-tree, checked against known answers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from conftest import needs_pcl
from surfcli.geometry.voxel_grid import voxel_downsample
from surfcli.rus.flann_ties import flann_tree, flann_visit_keys
from surfcli.rus.region_growing import knn_graph, region_growing_rgb
from surfcli.rus.region_growing_reference import (adjusted_rand_index,
                                                  region_growing_rgb_reference)
from surfcli.rus.stdsort import std_sort_order

REF = Path(__file__).parent / "data" / "pcl_reference"


@pytest.mark.parametrize("case", ["random", "ties", "adversary"])
def test_std_sort_order_is_gccs(case):
    """The permutation GCC 12's std::sort applied to these keys (README: how it was made);
    "adversary" reaches introsort's heapsort fallback."""
    d = np.load(REF / "gcc12_std_sort.npz")
    keys, order = d[f"keys_{case}"], d[f"order_{case}"]
    got = std_sort_order(keys)
    np.testing.assert_array_equal(got, order)
    assert np.all(np.diff(keys[got]) >= 0)
    if case == "ties":
        # ties are not kept in input order: a stable sort would be a different answer
        assert not np.array_equal(got, np.argsort(keys, kind="stable"))


def test_std_sort_order_short_sequences_are_stable():
    """Up to 16 elements libstdc++ runs insertion sort only, which keeps ties in order."""
    keys = np.array([3.0, 1.0, 3.0, 1.0, 2.0, 1.0])
    np.testing.assert_array_equal(std_sort_order(keys), [1, 3, 5, 4, 0, 2])
    with pytest.raises(ValueError):
        std_sort_order(np.zeros((2, 2)))


def _grid(nx, ny, nz, step=0.005):
    g = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1)
    return (g.reshape(-1, 3) * step).astype(np.float32)


def test_flann_tree_partitions_and_visits_the_query_leaf_first(rng):
    pts = rng.random((3000, 3)).astype(np.float32)
    t = flann_tree(pts)
    # a permutation; leaves of at most 15 points, contiguous in tree order
    assert np.array_equal(np.sort(t.position), np.arange(3000))
    sizes = np.bincount(t.leaf)
    assert sizes[sizes > 0].max() <= 15
    order = np.argsort(t.position)
    assert np.count_nonzero(np.diff(t.leaf[order])) == len(np.unique(t.leaf)) - 1
    # every internal node splits its points: child1's at most divlow <= divhigh, child2's
    # at least divhigh on the split dimension
    internal = np.flatnonzero(t.divfeat >= 0)
    assert np.all(t.divlow[internal] <= t.divhigh[internal])
    # from its own position, FLANN's search starts in the point's own leaf: all keys 0
    q = np.arange(3000)
    keys = flann_visit_keys(t, pts, q, q)
    assert all(np.all(k == 0) for k in keys[:-1])
    # another point of the same leaf is met later than the leaf's first point
    other = rng.integers(0, 3000, 3000)
    k2 = flann_visit_keys(t, pts, q, other)
    same_leaf = t.leaf[other] == t.leaf[q]
    assert all(np.all(k[same_leaf] == 0) for k in k2[:-1])


def test_knn_graph_takes_flann_distances_and_tie_order(rng):
    """On an exact grid many neighbours tie at the cut; the first c neighbours must be the
    c smallest by (FLANN's float32 distance, FLANN's visiting order), found here by brute
    force over all points."""
    pts = _grid(7, 6, 3)
    n = len(pts)
    knn = knn_graph(pts.astype(np.float64), 40, exact_cuts=(12,))
    d = pts[None, :, :] - pts[:, None, :]
    sq = d * d
    d2 = (sq[..., 0] + sq[..., 1]) + sq[..., 2]  # float32, FLANN's order of the sum
    np.testing.assert_array_equal(knn.sqdist.astype(np.float32),
                                  np.take_along_axis(d2, knn.index, 1))
    t = flann_tree(pts)
    q = np.repeat(np.arange(n), n)
    c = np.tile(np.arange(n), n)
    keys = flann_visit_keys(t, pts, q, c)
    rank = np.lexsort(tuple(keys[::-1]) + (d2.ravel(), q)).reshape(n, n) % n
    for cut in (12, 40):
        np.testing.assert_array_equal(np.sort(knn.index[:, :cut], 1),
                                      np.sort(rank[:, :cut], 1))
    assert np.any(d2[np.arange(n), rank[:, 11]] == d2[np.arange(n), rank[:, 12]])


def test_fast_region_growing_equals_literal_transcription_on_tied_grid(rng):
    """A sensor-like grid (exact equal distances everywhere) with colour noise: the
    small-region merging meets exact ties, which PCL breaks with std::sort."""
    pts = _grid(40, 30, 1).astype(np.float64)
    col = np.where(pts[:, :1] < 0.1, [[200, 40, 40]], [[40, 40, 200]])
    col = np.clip(col + rng.integers(-9, 10, col.shape), 0, 255).astype(np.uint8)
    knn = knn_graph(pts, 100, exact_cuts=(30,))
    for min_size in (50, 200):
        fast = region_growing_rgb(pts, col, knn=knn, min_cluster_size=min_size)
        ref = region_growing_rgb_reference(pts, col, knn=knn, min_cluster_size=min_size)
        np.testing.assert_array_equal(fast.labels, ref)


@pytest.mark.parametrize("name", ["table_scene_mug_stereo_textured",
                                  "milk_cartoon_all_small_clorox", "bun0", "bun4"])
def test_region_growing_matches_pcl_label_dump(name):
    """PCL 1.13's own partition of each shared cloud (5 mm VoxelGrid, distance 0.05, colour
    10/10, minimum 50): the same cluster count and ARI >= 0.9999. The remaining difference
    on the mug (ARI 0.99992) comes from voxel centroids that differ from PCL's in the last
    float32 bit (docs/localize.md)."""
    from surfcli.runs.clouds import read_cloud

    ref = np.load(REF / f"{name}.npz")
    c = read_cloud(needs_pcl(f"{name}.pcd"))
    c = c.select(np.all(np.isfinite(c.points), axis=1))
    assert len(c) == int(ref["points_in"])
    colors = c.colors if c.colors is not None else np.zeros((len(c), 3), np.uint8)
    v = voxel_downsample(c.points, colors, 0.005)
    assert len(v.points) == len(ref["labels"])
    r = region_growing_rgb(v.points, v.colors, distance_threshold_m=0.05,
                           point_color_threshold=10, region_color_threshold=10,
                           min_cluster_size=50)
    assert r.n_clusters == int(ref["n_clusters"])
    assert adjusted_rand_index(r.labels, ref["labels"]) >= 0.9999


@pytest.mark.parametrize("case", ["random", "ties", "adversary"])
def test_compiled_std_sort_is_gccs(case):
    """The compiled sort of the region-merging loop (region_growing_jit) moves ties as
    GCC 12's std::sort does, heapsort fallback included."""
    from surfcli.rus.region_growing_jit import std_sort_order_jit

    d = np.load(REF / "gcc12_std_sort.npz")
    np.testing.assert_array_equal(std_sort_order_jit(d[f"keys_{case}"]), d[f"order_{case}"])


def test_compiled_and_numpy_region_growing_agree_on_tied_grid(rng):
    """Steps 2-4 compiled (PCL's loops) and as numpy steps: the same segments, regions and
    clusters, on a grid where growing, merging and the small-region sort all meet ties."""
    pts = _grid(40, 30, 2).astype(np.float64)
    col = np.where(pts[:, :1] < 0.1, [[200, 40, 40]], [[40, 40, 200]])
    col = np.clip(col + rng.integers(-9, 10, col.shape), 0, 255).astype(np.uint8)
    knn = knn_graph(pts, 100, exact_cuts=(30,))
    for min_size in (20, 50, 400):
        a = region_growing_rgb(pts, col, knn=knn, min_cluster_size=min_size)
        b = region_growing_rgb(pts, col, knn=knn, min_cluster_size=min_size, compiled=False)
        np.testing.assert_array_equal(a.labels, b.labels)
        np.testing.assert_array_equal(a.segments, b.segments)
        assert (a.n_segments, a.n_regions, a.n_clusters) == (b.n_segments, b.n_regions,
                                                             b.n_clusters)
        assert a.n_segments > a.n_regions > a.n_clusters >= 1
