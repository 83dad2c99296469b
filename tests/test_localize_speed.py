"""The fast paths of ``localize --input``: the compiled LZF/PCD reader, the numpy PLY writer
and the grid kNN give what Open3D's reader, Open3D's writer and a kd-tree give."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from surfcli.runs.clouds import Cloud, read_cloud, write_cloud
from surfcli.runs.lzf import lzf_decompress
from surfcli.runs.pcd import read_pcd_xyzrgb
from surfcli.rus.region_growing import knn_graph

from conftest import needs_pcl


@pytest.mark.parametrize("name", ["table_scene_mug_stereo_textured.pcd",
                                  "milk_cartoon_all_small_clorox.pcd"])
def test_compressed_pcd_reads_as_open3d_reads_it(name):
    import open3d as o3d

    path = needs_pcl(name)
    pts, rgb = read_pcd_xyzrgb(path)
    ref = o3d.t.io.read_point_cloud(str(path), remove_nan_points=False,
                                    remove_infinite_points=False)
    np.testing.assert_array_equal(pts, ref.point.positions.numpy())  # NaN pixels included
    np.testing.assert_array_equal(rgb, ref.point.colors.numpy())
    assert np.isnan(pts[:, 0]).sum() == 307200 - {"table": 209280, "milk_": 241407}[name[:5]]


@pytest.mark.parametrize("compressed", [False, True])
def test_pcd_written_by_open3d_reads_back_the_same(tmp_path, rng, compressed):
    import open3d as o3d

    p = rng.normal(size=(500, 3)).astype(np.float32)
    c = rng.integers(0, 256, (500, 3), dtype=np.uint8)
    pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(p))
    pcd.point.colors = o3d.core.Tensor(c)
    path = tmp_path / "c.pcd"
    o3d.t.io.write_point_cloud(str(path), pcd, write_ascii=False, compressed=compressed)
    got = read_pcd_xyzrgb(path)
    assert got is not None
    np.testing.assert_array_equal(got[0], p)
    np.testing.assert_array_equal(got[1], c)
    cloud = read_cloud(path)
    np.testing.assert_array_equal(cloud.points, p.astype(np.float64))
    np.testing.assert_array_equal(cloud.colors, c)


def test_pcd_with_other_fields_is_left_to_open3d(tmp_path):
    path = tmp_path / "n.pcd"
    path.write_bytes(b"VERSION 0.7\nFIELDS x y z normal_x\nSIZE 4 4 4 4\nTYPE F F F F\n"
                     b"COUNT 1 1 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n1 2 3 0\n")
    assert read_pcd_xyzrgb(path) is None


def test_lzf_decodes_literals_and_overlapping_references():
    # literal run "ab" (ctrl 1), then a reference of length 7 - 1 + 2 ... : ctrl = (L << 5) |
    # high offset bits, next byte low offset bits; offset 1 back repeats "b" 5 times
    data = np.array([1, ord("a"), ord("b"), (3 << 5) | 0, 0], np.uint8)
    out = lzf_decompress(data, 7)
    assert bytes(out) == b"abbbbbb"
    assert lzf_decompress(data, 8) is None  # expands to 7 bytes, not 8
    assert lzf_decompress(np.array([(3 << 5) | 0, 5], np.uint8), 5) is None  # before start
    assert lzf_decompress(np.array([4, 1], np.uint8), 5) is None  # literal past the end


def test_ply_is_byte_for_byte_open3ds(tmp_path, rng):
    """localize's clouds (colour and int/float attributes in the order Open3D writes them)."""
    import open3d as o3d

    n = 300
    c = Cloud(rng.normal(size=(n, 3)), rng.integers(0, 256, (n, 3), dtype=np.uint8), None,
              {"label": rng.integers(-1, 9, n).astype(np.int32), "curvature": rng.random(n),
               "subject": (rng.random(n) < 0.3).astype(np.int32)})
    ours = write_cloud(tmp_path / "a.ply", c)
    pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(c.points))
    pcd.point.colors = o3d.core.Tensor(c.colors)
    for k, v in c.attributes.items():
        arr = v.astype(np.int32) if v.dtype.kind in "iub" else v.astype(np.float32)
        pcd.point[k] = o3d.core.Tensor(arr.reshape(-1, 1))
    o3d.t.io.write_point_cloud(str(tmp_path / "b.ply"), pcd, write_ascii=False)
    assert ours.read_bytes() == (tmp_path / "b.ply").read_bytes()
    back = read_cloud(ours)
    np.testing.assert_array_equal(back.points, c.points)
    np.testing.assert_array_equal(back.attributes["label"], c.attributes["label"])


def _brute_force(p32, k):
    d = p32[None, :, :] - p32[:, None, :]
    sq = d * d
    d2 = (sq[..., 0] + sq[..., 1]) + sq[..., 2]  # FLANN's float32 sum
    return np.sort(d2, axis=1)[:, :k], d2


@pytest.mark.parametrize("kind", ["surface", "grid_with_outliers"])
def test_grid_knn_equals_brute_force(rng, kind):
    """The grid search's distances are the k smallest of all, its neighbour sets at each
    cut are the kd-tree backend's (ties at a cut resolved in FLANN's order by both), and the
    sparse rows it cannot prove exact from its cells (outliers) are still right."""
    if kind == "surface":
        u = rng.random((1500, 2))
        pts = np.column_stack([u, 0.1 * np.sin(6 * u[:, 0]) * u[:, 1]])
    else:  # exact ties everywhere, and a few far points
        g = np.stack(np.meshgrid(np.arange(30), np.arange(30), [0, 1]), -1).reshape(-1, 3)
        pts = np.concatenate([g * 0.005, rng.uniform(1, 3, (8, 3))])
    p32 = pts.astype(np.float32)
    k = 60
    knn = knn_graph(pts, k, backend="grid", exact_cuts=(20, 50))
    ref = knn_graph(pts, k, backend="scipy", exact_cuts=(20, 50))
    want, d2 = _brute_force(p32, k)
    np.testing.assert_array_equal(knn.sqdist.astype(np.float32), want)
    np.testing.assert_array_equal(np.take_along_axis(d2, knn.index, 1).astype(np.float64),
                                  knn.sqdist)
    assert np.array_equal(knn.index[:, 0], np.arange(len(pts)))
    for cut in (20, 50, k):
        np.testing.assert_array_equal(np.sort(knn.index[:, :cut], 1),
                                      np.sort(ref.index[:, :cut], 1))


def test_corrupt_compressed_block_is_a_clear_error_and_writes_nothing(tmp_path, cli):
    """A binary_compressed PCD whose header is sound but whose LZF block is damaged: the
    compiled reader declines it (None), and the command says the file holds no readable
    points with exit 2, leaving no run files behind."""
    src = needs_pcl("table_scene_mug_stereo_textured.pcd").read_bytes()
    i = src.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n")
    bad = bytearray(src)
    for k in range(i + 8 + 100, i + 8 + 4000, 7):  # inside the block, past its two sizes
        bad[k] = 0xFF
    path = tmp_path / "corrupt.pcd"
    path.write_bytes(bytes(bad))
    assert read_pcd_xyzrgb(path) is None
    assert lzf_decompress(np.frombuffer(bytes(bad[i + 8:i + 4008]), np.uint8), 10 ** 6) is None
    run = tmp_path / "run"
    r = cli("localize", run, "--input", path)
    assert r.code == 2, r.err
    assert "corrupt.pcd" in r.err and "Traceback" not in r.err
    assert not (run / "localize").exists()


@pytest.mark.parametrize("kind", ["normal", "grid", "duplicates"])
def test_compiled_flann_tree_is_the_numpy_tree(rng, kind):
    """FLANN's tree by its compiled sequential loops and by the level-by-level numpy
    construction: the same permutation, leaves, links and split planes (ties on split
    planes and repeated positions included)."""
    from surfcli.rus.flann_ties import flann_tree

    if kind == "normal":
        p = rng.normal(size=(4000, 3)).astype(np.float32)
    elif kind == "grid":
        g = np.stack(np.meshgrid(np.arange(13), np.arange(9), np.arange(5)), -1)
        p = (g.reshape(-1, 3) * 0.005).astype(np.float32)
    else:
        p = rng.integers(0, 3, (2500, 3)).astype(np.float32)
    a, b = flann_tree(p), flann_tree(p, compiled=False)
    for name in ("position", "leaf", "parent", "side", "depth", "divfeat", "divlow",
                 "divhigh"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert len(a.parent) > len(p) // 15  # a tree of many levels, not one leaf


def test_compiled_covariances_give_numpys_curvature_bits(rng):
    """surface_variation with the compiled covariance loop and with numpy's gather, centring
    and einsum: the same float64 values, bit for bit, for several neighbourhood sizes."""
    from surfcli.geometry.curvature import surface_variation

    u = rng.random((3000, 2))
    pts = np.column_stack([u, 0.05 * np.sin(5 * u[:, 0]) + 0.002 * rng.normal(size=3000)])
    wide = knn_graph(pts, 60).index
    for k in (3, 13, 50):
        nb = knn_graph(pts, k).index
        a = surface_variation(pts, nb)
        b = surface_variation(pts, nb, compiled=False)
        assert np.array_equal(a, b)
        assert 0 < a.mean() < 1 / 3
        # the first k of a wider list, read in place: the same bits as the k-column copy
        assert np.array_equal(surface_variation(pts, wide, k=k), surface_variation(pts, nb))
        assert np.array_equal(surface_variation(pts, wide, k=k, compiled=False), a)
    with pytest.raises(ValueError, match="k must be"):
        surface_variation(pts, wide, k=61)


def test_grid_knn_ties_at_the_kth_place_and_whole_cloud_lists(rng):
    """Rows whose equal distances straddle the k-th place (a lattice) are searched wider and
    get FLANN's order at every cut; k = n - 1 and k = n list the whole cloud: the kd-tree
    backend's neighbour sets at each cut, and the distances of all pairs by brute force."""
    g = np.stack(np.meshgrid(np.arange(9), np.arange(8), np.arange(3)), -1).reshape(-1, 3)
    pts = g * 0.005
    p32 = pts.astype(np.float32)
    for k, cuts in ((26, (6, 18)), (len(pts) - 1, (30,)), (len(pts), (30, 100))):
        knn = knn_graph(pts, k, backend="grid", exact_cuts=cuts)
        ref = knn_graph(pts, k, backend="scipy", exact_cuts=cuts)
        want, _ = _brute_force(p32, k)
        np.testing.assert_array_equal(knn.sqdist, want)
        assert knn.sqdist.dtype == np.float32
        for cut in tuple(c for c in cuts if c < k) + (k,):
            np.testing.assert_array_equal(np.sort(knn.index[:, :cut], 1),
                                          np.sort(ref.index[:, :cut], 1))
    tied = knn_graph(pts, 26, backend="grid").sqdist
    assert np.sum(tied[:, 25] == _brute_force(p32, 27)[0][:, 26]) > 50


def test_kth_sqdist_is_the_kth_smallest_of_all(rng):
    """The grid's cell size comes from the k-th neighbour distance of sample points, found
    among the points within four times the previous sample's (or all of them): on a cloud of
    two densities 20x apart it is numpy's k-th smallest squared distance exactly."""
    from surfcli.rus.region_growing_jit import kth_sqdist

    p = rng.normal(size=(3000, 3)) * np.where(rng.random((3000, 1)) < 0.5, 1.0, 20.0)
    p32 = p.astype(np.float32)
    rows = np.arange(0, 3000, 37)
    e = p32[rows][:, None, :] - p32[None]  # float32, summed in the loop's order
    sq = e * e
    want = np.partition((sq[..., 0] + sq[..., 1]) + sq[..., 2], 49, axis=1)[:, 49]
    np.testing.assert_array_equal(kth_sqdist(p32, rows, 50), want)


def test_knn_graph_refuses_non_finite_points(rng):
    p = rng.random((500, 3))
    p[7] = np.nan
    with pytest.raises(ValueError, match="finite"):
        knn_graph(p, 20)
    p[7] = [0.5, np.inf, 0.5]
    with pytest.raises(ValueError, match="finite"):
        knn_graph(p, 20, backend="scipy")
