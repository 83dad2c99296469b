"""The kernels compiled ahead of time (scripts/build_kernels.py, surfcli.geometry._kernels)
give numba's arrays, and with them ``localize --input`` runs without importing numba."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from surfcli.geometry import jit

ROOT = Path(__file__).resolve().parents[1]

# Every kernel with an aot signature, through the functions that call it, on one small
# cloud read from a binary_compressed PCD (LZF); the arrays are saved to argv[2], and which
# kernels ran compiled ahead of time is printed.
KERNELS_SCRIPT = r"""
import sys
import numpy as np
from surfcli.geometry import jit
from surfcli.geometry.curvature import surface_variation
from surfcli.geometry.plane_jit import count_within
from surfcli.geometry.voxel_grid import voxel_downsample
from surfcli.runs.clouds import read_cloud
from surfcli.rus.flann_ties import flann_tree
from surfcli.rus.region_growing import knn_graph, region_growing_rgb
from surfcli.geometry.knn_grid import NearestGrid, knn_distances
from surfcli.rus.region_growing_jit import connected_components, knn_rows_brute

c = read_cloud(sys.argv[1])
v = voxel_downsample(c.points, c.colors, 0.005)
knn = knn_graph(v.points, 100, exact_cuts=(30,))
rg = region_growing_rgb(v.points, v.colors, knn=knn, distance_threshold_m=0.05,
                        point_color_threshold=10.0, region_color_threshold=10.0,
                        min_cluster_size=50)
d = v.points[:, :2] @ np.random.default_rng(1).normal(size=(2, 40))
offsets = np.linspace(-0.01, 0.01, 40)
t = flann_tree(v.points.astype(np.float32))
p32 = np.ascontiguousarray(v.points, dtype=np.float32)
rows = np.arange(0, len(p32), 97, dtype=np.int64)
nb = knn.index[:, 1:4].ravel()
near_d, near_j = NearestGrid(v.points, 0.003).query(v.points[::3] + 0.002, 0.004, workers=2)
out = dict(points=c.points, colors=c.colors, index=knn.index, d2=knn.sqdist, segments=rg.segments,
           labels=rg.labels, curvature=surface_variation(v.points, knn.index[:, :30]),
           curvature_wide=surface_variation(v.points, knn.index, k=50),
           within_c=count_within(np.ascontiguousarray(d), offsets, 0.002),
           within_f=count_within(np.asfortranarray(d), offsets, 0.002),
           nn=knn_distances(v.points, v.points, 2), near_d=near_d, near_j=near_j,
           brute=knn_rows_brute(p32, rows, 40),
           comp=connected_components(len(p32), np.repeat(np.arange(len(p32)), 3), nb),
           **{f"tree_{k}": np.asarray(getattr(t, k)) for k in
              ("position", "leaf", "parent", "side", "depth", "divfeat", "divlow", "divhigh")})
np.savez(sys.argv[2], **out)
print("numba" in sys.modules, np.unique(rg.labels).size)
"""


def _compiled_or_skip():
    if jit.compiled_module() is None:
        pytest.skip("surfcli.geometry._kernels is not built from the current sources "
                    "(python scripts/build_kernels.py builds it)")


def _run(args, env_kernels: str | None, timeout=300):
    env = {k: v for k, v in os.environ.items() if k != "SURFCLI_KERNELS"}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in
                                                       [os.environ.get("PYTHONPATH")] if p])
    if env_kernels:
        env["SURFCLI_KERNELS"] = env_kernels
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env,
                          timeout=timeout, cwd=ROOT)


@pytest.fixture(scope="module")
def small_pcd(tmp_path_factory):
    """A grey table with a skin-coloured half cylinder on it, 3 mm sampling, written by
    Open3D as a binary_compressed PCD (the LZF reader's input)."""
    import open3d as o3d

    rng = np.random.default_rng(7)
    table = rng.uniform([-0.3, -0.2], [0.3, 0.2], (12000, 2))
    table = np.column_stack([table, rng.normal(0, 0.0005, len(table))])
    s = rng.uniform(-0.15, 0.15, 5000)
    phi = rng.uniform(0, np.pi, len(s))
    leg = np.column_stack([s, 0.04 * np.cos(phi), -0.04 * np.sin(phi)])  # camera side
    table = table[~((np.abs(table[:, 1]) < 0.04) & (np.abs(table[:, 0]) < 0.15))]
    pts = np.vstack([table, leg]) + [0.0, 0.0, 0.6]
    col = np.vstack([rng.normal((130, 135, 142), 2.0, (len(table), 3)),
                     rng.normal((205, 160, 135), 2.0, (len(leg), 3))])
    pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(pts.astype(np.float32)))
    pcd.point.colors = o3d.core.Tensor(np.clip(np.rint(col), 0, 255).astype(np.uint8))
    path = tmp_path_factory.mktemp("aot") / "scene.pcd"
    o3d.t.io.write_point_cloud(str(path), pcd, write_ascii=False, compressed=True)
    assert b"binary_compressed" in path.read_bytes()[:400]
    return path


def test_signatures_parse_to_dtypes_dimensions_and_c_order():
    checks = jit._parse_args("Tuple((i8[::1], i8))(i8[:, ::1], f4[::1], f8, i8, b1[::1])")
    assert checks == [(np.dtype(np.int64), 2), (np.dtype(np.float32), 1), (np.float64, None),
                      (np.int64, None), (np.dtype(np.bool_), 1)]
    a = np.zeros((3, 2), np.int64)
    ok = (a, np.zeros(2, np.float32), 1.5, 3, np.zeros(4, bool))
    assert jit._args_match(checks, ok)
    for bad in [(a.astype(np.int32),) + ok[1:], (np.asfortranarray(np.zeros((3, 2), np.int64)),)
                + ok[1:], (a[:, :1],) + ok[1:], ok[:1] + (np.zeros((2, 1), np.float32),) + ok[2:],
                ok[:3] + (3.0,) + ok[4:], ok[:2] + ("1.5",) + ok[3:], ok[:4]]:
        assert not jit._args_match(checks, bad)
    with pytest.raises(ValueError, match="C-contiguous"):
        jit._parse_args("none(f8[:, :])")


def test_every_aot_kernel_is_in_the_extension():
    _compiled_or_skip()
    mod = jit.compiled_module()
    for name in jit.AOT_MODULES:
        __import__(name)
    aot = [k for k in jit._kernels if k.aot is not None]
    assert len(aot) == 15
    assert all(callable(getattr(mod, jit._symbol(k), None)) for k in aot)
    assert mod.source_hash() == jit.kernels_hash()


def test_compiled_and_numba_kernels_give_the_same_arrays(small_pcd, tmp_path):
    _compiled_or_skip()
    res = {}
    for mode in ("aot", "jit"):
        r = _run(["-c", KERNELS_SCRIPT, str(small_pcd), str(tmp_path / f"{mode}.npz")],
                 None if mode == "aot" else "jit")
        assert r.returncode == 0, r.stderr[-2000:]
        numba_loaded, n_labels = r.stdout.split()
        # ahead of time: every kernel ran from the extension (numba never imported)
        assert numba_loaded == {"aot": "False", "jit": "True"}[mode]
        assert int(n_labels) == 2  # the table and the half cylinder
        res[mode] = dict(np.load(tmp_path / f"{mode}.npz"))
    assert res["aot"].keys() == res["jit"].keys()
    for k in res["aot"]:
        np.testing.assert_array_equal(res["aot"][k], res["jit"][k], err_msg=k)
        assert res["aot"][k].dtype == res["jit"][k].dtype, k


def test_localize_input_does_not_import_numba_or_scipy(small_pcd, tmp_path):
    _compiled_or_skip()
    wrapper = ("import runpy, sys\nsys.argv = ['surfcli'] + sys.argv[1:]\n"
               "try:\n    runpy.run_module('surfcli', run_name='__main__')\n"
               "finally:\n    print('NUMBA', 'numba' in sys.modules, 'SCIPY', 'scipy' in "
               "sys.modules, file=sys.stderr)\n")
    r = _run(["-c", wrapper, "localize", str(tmp_path / "run"), "--input", str(small_pcd),
              "--json"], None)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "NUMBA False SCIPY False" in r.stderr  # neither is imported
    out = json.loads(r.stdout)
    assert out["n_clusters"] == 2  # the table and the half cylinder, which is the subject
    subject = [c for c in out["clusters"] if c["selected"]]
    assert len(subject) == 1 and subject[0]["mean_color"] == [205, 160, 135]
    assert abs(out["sweep_length_m"] - 0.30) < 0.01  # the cylinder's 0.30 m length
    assert {"clusters.ply", "subject.ply"} <= {p.name for p in (tmp_path / "run" /
                                                                "localize").iterdir()}


def test_an_extension_built_from_other_sources_or_switched_off_is_not_used(monkeypatch):
    _compiled_or_skip()
    now = jit.kernels_hash()
    assert jit._load_aot() is not None
    monkeypatch.setattr(jit, "kernels_hash", lambda: now ^ 1)  # a kernel source edited since
    assert jit._load_aot() is None
    monkeypatch.setattr(jit, "kernels_hash", lambda: now)
    monkeypatch.setenv("SURFCLI_KERNELS", "jit")
    assert jit._load_aot() is None
