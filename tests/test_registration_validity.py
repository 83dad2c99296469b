"""Registration that knows when it failed: a small, fast subset of the known-answer suite
(surfcli/registration/validity_suite.py; the 200-case run is bench/bench_registration_suite.py),
the real-scan case of the report, the validity checks themselves, and bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import PCL, needs_pcl
from surfcli.geometry.transforms import make_pose
from surfcli.runs.clouds import Cloud, read_cloud, write_cloud


@pytest.fixture(scope="module")
def mug_small():
    from surfcli.registration.validity_suite import load_scans

    needs_pcl("table_scene_mug_stereo_textured.pcd")
    return load_scans(PCL, ("table_scene_mug_stereo_textured.pcd",), max_points=12_000)[
        "table_scene_mug_stereo_textured.pcd"]


def test_exact_copies_are_ok_and_accurate(mug_small):
    """Exact copies moved by up to 30 deg come back within 0.05 deg and 0.5 mm, and ok."""
    from surfcli.registration.validity_suite import Case, run_case

    for seed, angle in [(1, 8.0), (2, 29.0)]:
        r = run_case(mug_small, Case("mug", seed, angle, 0.08, 1.0))
        assert r.status == "ok", r.reasons
        assert r.rotation_error_deg <= 0.05 and r.displacement_error_m <= 0.0005, r


def test_hard_cases_are_never_ok_and_wrong(mug_small):
    """Large motions, 30-50 % overlaps, noise and outliers: each result is either ok and
    within 1 deg / 5 mm, or failed (the suite's target of zero false ok)."""
    from surfcli.registration.validity_suite import Case, run_case

    cases = [Case("mug", 11, 170.0, 0.25, 0.5, 0.001, 0.02),
             Case("mug", 12, 95.0, 0.3, 0.3, 0.0, 0.05),
             Case("mug", 13, 40.0, 0.1, 0.4, 0.0005, 0.0)]
    results = [run_case(mug_small, c) for c in cases]
    assert not any(r.false_ok for r in results), [r.row() for r in results]


def test_the_reported_real_scan_case_is_ok_and_right_or_failed():
    """The whole mug scan against a copy moved 26 deg / 41 mm (the report's motion)."""
    from surfcli.registration.features import prepare
    from surfcli.registration.pairwise import align_pair
    from surfcli.registration.validity_suite import errors

    c = read_cloud(needs_pcl("table_scene_mug_stereo_textured.pcd"))
    T = make_pose(Rotation.from_rotvec(np.radians(26) * np.array([0.6, 0.64, 0.48])).as_matrix(),
                  [0.041, 0, 0])
    r = align_pair(prepare(Cloud(c.points @ T[:3, :3].T + T[:3, 3], c.colors)), prepare(c))
    rot, disp = errors(r.target_T_source, T, c.points)
    assert r.ok == (not r.reasons)
    if r.ok:
        assert rot <= 0.05 and disp <= 0.0005, (rot, disp)
    names = [ch.name for ch in r.checks]
    assert {"overlap", "noise", "degenerate", "agreement", "ambiguous",
            "forward_backward"} <= set(names)


def test_a_plane_is_degenerate():
    """A noisy plane slides under point-to-plane ICP: its Hessian has three free directions."""
    from surfcli.registration.validity import conditioning

    rng = np.random.default_rng(0)
    p = np.column_stack([rng.uniform(-0.1, 0.1, (5000, 2)), np.zeros(5000)])
    n = np.tile([0.0, 0.0, 1.0], (5000, 1))
    cond, w = conditioning(p, n)
    assert cond < 1e-12 and np.sum(w < 1e-12) == 3
    # a corner of three planes fixes everything
    q = np.vstack([p, p[:, [2, 0, 1]] + [0, 0, 0], p[:, [0, 2, 1]]])
    m = np.vstack([n, n[:, [2, 0, 1]], n[:, [0, 2, 1]]])
    assert conditioning(q, m)[0] > 1e-2


def test_a_cylinder_is_flagged_and_not_ok():
    """A bare cylinder: rotation about and sliding along its axis are free; never ok."""
    from surfcli.registration.features import FeatureConfig, prepare
    from surfcli.registration.pairwise import align_pair

    rng = np.random.default_rng(1)
    a = rng.uniform(0, 2 * np.pi, 40_000)
    z = rng.uniform(-0.15, 0.15, 40_000)
    pts = np.column_stack([0.05 * np.cos(a), 0.05 * np.sin(a), z])
    T = make_pose(Rotation.from_euler("z", 20, degrees=True).as_matrix(), [0, 0, 0.03])
    fc = FeatureConfig(drop_support_plane=False)
    r = align_pair(prepare(Cloud(pts @ T[:3, :3].T + T[:3, 3]), fc), prepare(Cloud(pts), fc))
    assert not r.ok and ("degenerate" in r.reasons or "ambiguous" in r.reasons), r.reasons


def test_transforms_json_keeps_the_evidence(cli, tmp_path):
    c = read_cloud(needs_pcl("bun0.pcd"))
    T = make_pose(Rotation.from_euler("xyz", [10, -15, 20], degrees=True).as_matrix(),
                  [0.03, -0.02, 0.05])
    a = write_cloud(tmp_path / "a.ply", c)
    b = write_cloud(tmp_path / "b.ply", Cloud(c.points @ T[:3, :3].T + T[:3, 3]))
    r = cli("register", tmp_path / "run", "--input", a, "--input", b, "--coarse-voxel", "0.005")
    assert r.code == 0, r
    e = json.loads((tmp_path / "run" / "register" / "inputs" / "transforms.json").read_text())[
        "edges"][0]
    assert e["status"] == "ok" and e["reasons"] == []
    assert all(ch["passed"] for ch in e["checks"]) and len(e["checks"]) >= 7
    assert e["evidence"]["independent_agreeing"] >= 2 and len(e["information"]) == 6


# -- bad input --------------------------------------------------------------------------

def test_degenerate_inputs_give_one_line_and_the_documented_code(cli, tmp_path):
    """A single point and identical points are refused (exit 2); clouds that share a single
    point fail (exit 1)."""
    good = read_cloud(needs_pcl("bun0.pcd"))
    g = write_cloud(tmp_path / "g.ply", good)
    one = tmp_path / "one.npz"
    np.savez(one, points=np.array([[0.1, 0.2, 0.3]]))
    same = tmp_path / "same.npz"
    np.savez(same, points=np.tile([[0.1, 0.2, 0.3]], (500, 1)))
    rng = np.random.default_rng(0)
    far = good.points[:1] + np.vstack([[0, 0, 0], rng.uniform(0.5, 0.6, (400, 3))])
    touch = write_cloud(tmp_path / "touch.ply", Cloud(far))
    for i, (other, code, msg) in enumerate([(one, 2, "points"), (same, 2, "points"),
                                            (touch, 1, "failed")]):
        run = tmp_path / f"run{i}"
        r = cli("register", run, "--input", g, "--input", other, "--coarse-voxel", "0.005")
        assert r.code == code, (other, r)
        assert msg in r.err and "Traceback" not in r.err
        assert len([ln for ln in r.err.strip().splitlines() if "error" in ln.lower()]) <= 1


def test_icp_takes_open3ds_steps_and_recovers_a_known_motion():
    """pairwise._icp (grids built once, knn_grid.NearestGrid) against Open3D's registration_icp on a wavy
    surface moved 3 deg / 5 mm: the same pose after the same steps, and the motion undone."""
    import open3d as o3d

    from surfcli.registration.pairwise import _icp, _Trees

    rng = np.random.default_rng(3)
    xy = rng.uniform(-0.1, 0.1, (2500, 2))
    z = 0.02 * np.sin(25 * xy[:, 0]) * np.cos(18 * xy[:, 1])
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.column_stack([xy, z])))
    tgt.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
    T = make_pose(Rotation.from_rotvec(np.radians(3) * np.array([0.3, -0.5, 0.81])).as_matrix(),
                  [0.005, -0.002, 0.001])
    src = o3d.geometry.PointCloud(tgt).transform(T)
    reg = o3d.pipelines.registration
    for it in (3, 40):
        ref = reg.registration_icp(src, tgt, 0.01, np.eye(4),
                                   reg.TransformationEstimationPointToPlane(),
                                   reg.ICPConvergenceCriteria(1e-7, 1e-7, it))
        mine = _icp(src, tgt, 0.01, np.eye(4), it, 1e-7, _Trees())
        np.testing.assert_allclose(mine.transformation, ref.transformation, atol=1e-9)
        assert abs(mine.fitness - ref.fitness) < 1e-12
        assert len(mine.correspondence_set) == len(ref.correspondence_set)
    np.testing.assert_allclose(mine.transformation @ T, np.eye(4), atol=1e-6)


def test_icp_in_a_cycle_ends_where_open3ds_steps_end_without_taking_them():
    """Two noisy samples of one wavy surface, a 1 mm gate: near convergence one
    correspondence flips in and out, the pose alternates for ever and Open3D's stop rule never
    fires. pairwise._icp recognises the cycle and returns the state Open3D's last step lands
    on (its phase depends on the step budget: 99, 100 and 101 tried), after a few queries."""
    import open3d as o3d

    from surfcli.registration.pairwise import _icp, _Trees

    rng = np.random.default_rng(5)

    def surface(n):
        xy = rng.uniform(-0.1, 0.1, (n, 2))
        z = 0.02 * np.sin(25 * xy[:, 0]) * np.cos(18 * xy[:, 1]) + rng.normal(0, 3e-4, n)
        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.column_stack([xy, z])))

    tgt, src = surface(20000), surface(20000)
    tgt.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(20))
    reg = o3d.pipelines.registration

    for it in (99, 100, 101):
        ref = reg.registration_icp(src, tgt, 0.001, np.eye(4),
                                   reg.TransformationEstimationPointToPlane(),
                                   reg.ICPConvergenceCriteria(1e-7, 1e-7, it))
        trees = _Trees()
        index, queries = trees.nearest(tgt, 0.001), []
        index.query = lambda *a, q=index.query, **k: (queries.append(1), q(*a, **k))[1]
        mine = _icp(src, tgt, 0.001, np.eye(4), it, 1e-7, trees)
        np.testing.assert_allclose(mine.transformation, ref.transformation, atol=1e-12)
        assert abs(mine.fitness - ref.fitness) < 1e-12
        assert len(mine.correspondence_set) == len(ref.correspondence_set)
        assert mine.iterations == it and len(queries) < 30


def test_bounded_nearest_grid_answers_as_ckdtree_does():
    """knn_grid.NearestGrid, the ICP's correspondence search, against scipy's cKDTree with
    the same bound: the same distances bit for bit and the same indices (of points at exactly
    one distance, the lowest), inf and n beyond the bound, on random points, a wavy surface,
    a lattice (equal distances), duplicates, queries outside the cloud, several cell sizes
    and two threads; a known answer on a plane; malformed input refused; scipy's tree where
    the points spread too far for the grid."""
    from scipy.spatial import cKDTree

    from surfcli.geometry.knn_grid import NearestGrid, TreeIndex, nearest_index

    rng = np.random.default_rng(11)
    xy = rng.random((4000, 2))
    clouds = [rng.random((3000, 3)),
              np.column_stack([xy, 0.05 * np.sin(9 * xy[:, 0])]),
              np.indices((12, 12, 12)).reshape(3, -1).T * 0.05,
              np.repeat(rng.random((500, 3)), 3, axis=0),
              rng.random((1, 3))]
    for p in clouds:
        tree = cKDTree(p)
        q = np.r_[p[rng.choice(len(p), min(len(p), 500), replace=False)]
                  + rng.normal(0, 0.01, (min(len(p), 500), 3)),
                  rng.uniform(-0.5, 1.5, (9000, 3))]
        for bound in (0.004, 0.03, 0.3, 5.0):
            d0, j0 = tree.query(q, distance_upper_bound=bound)
            for cell in (0.5 * bound, 0.01, 0.2):
                d, j = NearestGrid(p, cell).query(q, bound, workers=2)
                assert np.array_equal(d, d0), (len(p), bound, cell)
                far = ~np.isfinite(d0)
                assert np.all(j[far] == len(p))
                # the lowest index among the points at exactly that distance
                near = np.flatnonzero(~far)[:200]
                dd = np.sqrt(((q[near, None, :] - p[None, :, :]) ** 2).sum(-1))
                lowest = np.argmax(dd == d0[near, None], axis=1)
                assert np.array_equal(j[near], lowest), (len(p), bound, cell)
    # a plane of points 1 mm apart; a query 3 mm above the point (0.02, 0.03, 0)
    g = np.indices((50, 50)).reshape(2, -1).T * 0.001
    plane = np.column_stack([g, np.zeros(len(g))])
    grid = NearestGrid(plane, 0.0025)
    d, j = grid.query(np.array([[0.02, 0.03, 0.003], [0.02, 0.03, 0.006]]), 0.005)
    assert d[0] == pytest.approx(0.003, abs=1e-15) and np.allclose(plane[j[0]], [0.02, 0.03, 0])
    assert d[1] == np.inf and j[1] == len(plane)
    d, j = NearestGrid(plane[:0], 0.001).query(plane[:3], 0.01)
    assert np.all(d == np.inf) and np.all(j == 0)
    with pytest.raises(ValueError):
        NearestGrid(plane[:, :2], 0.001)
    # points too spread for a dense grid of cells near the bound: scipy's tree, same answers
    spread = np.r_[plane, plane + 100.0]
    index = nearest_index(spread, 0.005)
    assert isinstance(index, TreeIndex)
    assert isinstance(nearest_index(plane, 0.005), NearestGrid)
    q = spread[::7] + 0.001
    assert np.array_equal(index.query(q, 0.005)[0],
                          cKDTree(spread).query(q, distance_upper_bound=0.005)[0])
    # one index per cloud serves the bounds its cells suit: a grid built for 10 mm (5 mm
    # cells) answers 5 and 2.5 mm; one built for 1 mm (0.5 mm cells) does not answer 10 mm
    from surfcli.geometry.knn_grid import NearestIndexes

    built = []
    indexes = NearestIndexes()
    get = lambda key, b: indexes.get(key, lambda: (built.append(key), plane)[1], b)  # noqa
    g10 = get("a", 0.01)
    assert get("a", 0.005) is g10 and get("a", 0.0025) is g10 and built == ["a"]
    g1 = get("b", 0.001)
    assert get("b", 0.01) is not g1 and built == ["a", "b", "b"]
    q = plane[::5] + 0.0007
    for b in (0.01, 0.005, 0.0025, 0.001):
        assert np.array_equal(get("a", b).query(q, b)[0],
                              cKDTree(plane).query(q, distance_upper_bound=b)[0])
    with pytest.raises(ValueError):
        grid.query(plane[:, :2], 0.01)


def test_the_bunny_pair_lands_on_stanfords_published_alignment(cli, tmp_path):
    """PCL's bun0.pcd and bun4.pcd are Stanford's bun000 and bun045 scans, 397 and 5k points
    about 5 mm apart. Stanford's bun.conf gives bun045's alignment to bun000: translation
    (-0.0520211, -0.000383981, -0.0109223) m, a turn of 34.27 deg about the vertical (y)
    axis (quaternion (0.00548449, -0.294635, -0.0038555, 0.955586)). The pair registers, every
    check passes, and the pose is that one."""
    r = cli("register", tmp_path / "run", "--input", needs_pcl("bun0.pcd"), "--input",
            needs_pcl("bun4.pcd"), "--coarse-voxel", "0.005", "--json")
    assert r.code == 0, r
    edge, = json.loads(r.out)["edges"]
    assert edge["status"] == "ok" and all(c["passed"] for c in edge["checks"])
    T = np.asarray(edge["target_T_source"])
    rotvec = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    assert np.degrees(np.linalg.norm(rotvec)) == pytest.approx(34.27, abs=1.0)
    assert abs(rotvec[1]) / np.linalg.norm(rotvec) > 0.99  # about the vertical axis
    assert np.linalg.norm(T[:3, 3] - (-0.0520211, -0.000383981, -0.0109223)) < 0.003


@pytest.mark.parametrize("n, seed", [(2500, 0), (5000, 1)])
def test_an_exact_copy_of_a_sparse_noisy_scan_converges_to_zero(n, seed):
    """A wavy surface sampled at random about as sparsely as the 2 mm fine voxel, with
    0.6 mm noise (so the 1 mm polish step does not run), and its exact copy moved 20 deg /
    37 mm: the voxel grid samples the two differently (their answer alone stopped
    0.10-0.18 deg off), the last refinement on the input's own points does not, and the
    copy comes back within 0.05 deg / 0.5 mm (in fact to rounding), ok."""
    from surfcli.registration.features import prepare
    from surfcli.registration.pairwise import align_pair
    from surfcli.registration.validity_suite import errors

    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.05, 0.05, (n, 2))
    z = 0.012 * np.sin(60 * xy[:, 0] + 1) * np.cos(45 * xy[:, 1]) + \
        0.01 * np.exp(-((xy[:, 0] - 0.02) ** 2 + (xy[:, 1] + 0.01) ** 2) / 0.0004)
    P = np.column_stack([xy, z]) + rng.normal(0.0, 0.0006, (n, 3))
    T = make_pose(Rotation.from_rotvec(np.radians(20) * np.array([0.48, 0.6, 0.64])).as_matrix(),
                  [0.03, -0.02, 0.01])
    r = align_pair(prepare(Cloud(P @ T[:3, :3].T + T[:3, 3])), prepare(Cloud(P)))
    rot, disp = errors(r.target_T_source, T, P)
    assert r.ok, r.reasons
    assert r.evidence["sample_polish_used"]
    assert rot <= 0.05 and disp <= 0.0005, (rot, disp)
    assert rot < 1e-3 and disp < 1e-5, (rot, disp)
