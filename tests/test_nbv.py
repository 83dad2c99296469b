"""nbv (Filko §4-§6): known answers per algorithm on synthetic data, the loop on the
simulated venous and pressure ulcers with the issue's targets on ground truth, and bad
input. Runtime: see the report (the two loops dominate)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from surfcli.nbv import classification as cl
from surfcli.nbv.detection import ColorDetector, OnnxDetector, choose_wound, srgb_to_lab
from surfcli.nbv.dplanes import DPlaneConfig, find_dplanes
from surfcli.nbv.hypotheses import frontier_hypotheses, kmeans, n_clusters
from surfcli.nbv.scoring import ScoreConfig, distance_term, score_poses, Camera
from surfcli.nbv.voi import camera_looking_along, volume_of_interest


def test_lab_known_values():
    lab = srgb_to_lab(np.array([[255, 255, 255], [0, 0, 0], [255, 0, 0]], np.uint8))
    assert np.allclose(lab[0], [100, 0, 0], atol=0.1)
    assert np.allclose(lab[1], [0, 0, 0], atol=0.1)
    assert np.allclose(lab[2], [53.24, 80.09, 67.20], atol=0.2)  # sRGB red, D65


def test_colour_detector_finds_two_wounds_and_the_choice():
    img = np.full((200, 300, 3), (225, 190, 165), np.uint8)  # light skin
    img[50:90, 40:100] = (178, 33, 33)      # granulation
    img[120:180, 200:280] = (178, 33, 33)
    img[130:150, 210:240] = (217, 189, 102)  # slough inside the second
    d = ColorDetector().detect(img)
    assert len(d) == 2
    assert d[0].box == (200, 120, 280, 180) and d[1].box == (40, 50, 100, 90)
    assert choose_wound(d, 1)[1].box == (40, 50, 100, 90)
    assert ColorDetector().detect(np.full((50, 50, 3), (225, 190, 165), np.uint8)) == []


def test_onnx_detector_without_onnxruntime_says_so(tmp_path):
    pytest.importorskip  # noqa: B018
    try:
        import onnxruntime  # noqa: F401
        pytest.skip("onnxruntime installed")
    except ImportError:
        pass
    from surfcli.errors import InputError

    with pytest.raises(InputError, match="onnxruntime"):
        OnnxDetector(tmp_path / "m.onnx").detect(np.zeros((8, 8, 3), np.uint8))


def test_edge_points_on_a_step():
    D = np.full((40, 60), 0.60, np.float32)
    D[:, 30:] = 0.63  # 30 mm step between columns 29 and 30
    E = cl.detect_edge_pixels(D, threshold_m=0.015)
    assert set(np.flatnonzero(E.any(axis=0))) == {29, 30}
    D[:, 30:] = 0.61  # 10 mm: below d_thr
    assert not cl.detect_edge_pixels(D, threshold_m=0.015).any()
    D[20, 10] = 0.0  # one dropout: stepped over, no edge
    assert not cl.detect_edge_pixels(D, threshold_m=0.015).any()


def dense_and_sparse_planes():
    """A dense half plane (0.2 mm grid, 10 x 10 mm) next to a sparse one (1 mm grid)."""
    g = np.arange(0, 10, 0.2) * 1e-3
    X, Y = np.meshgrid(g, g)
    dense = np.column_stack((X.ravel(), Y.ravel(), np.zeros(X.size)))
    s = np.arange(10.5, 20, 1.0) * 1e-3
    Xs, Ys = np.meshgrid(s, np.arange(0, 10, 1.0) * 1e-3)
    sparse = np.column_stack((Xs.ravel(), Ys.ravel(), np.zeros(Xs.size)))
    return dense, sparse, np.concatenate([dense, sparse])


def test_density_classes_and_frontier_incremental():
    dense, sparse, P = dense_and_sparse_planes()
    cfg = cl.ClassifyConfig(min_neighbours=60)
    st = cl.classify_points(cl.PointClasses(), P, np.ones(len(P), bool),
                            np.zeros(len(P), bool), 0, cfg)
    c = st.classes()
    far = sparse[:, 0] > 0.012  # beyond 2 mm of the dense half
    assert np.all(c[len(dense):][far] == cl.OUTLIER)
    fx = st.points[c == cl.FRONTIER, 0]
    assert len(fx) and fx.min() > 0.0085 - 1e-9 and fx.max() < 0.0125  # at the border
    # a second, dense recording of the sparse half turns it core and the frontier goes
    Xd, Yd = np.meshgrid(np.arange(10.1, 20, 0.2) * 1e-3, np.arange(0, 10, 0.2) * 1e-3)
    more = np.column_stack((Xd.ravel(), Yd.ravel(), np.zeros(Xd.size)))
    st = cl.classify_points(st, more, np.ones(len(more), bool), np.zeros(len(more), bool), 1,
                            cfg)
    inner = st.points[:, 0] < 0.018  # away from the far border of the patch
    assert not np.any(st.frontier & inner)
    assert np.all(st.label[len(dense):len(P)][sparse[:, 0] < 0.018] == cl.CORE)


def test_kmeans_deterministic_and_recovers_blobs():
    rng = np.random.default_rng(1)
    c = np.array([[0, 0], [5, 5], [0, 5]], float)
    X = np.concatenate([rng.normal(ci, 0.1, (50, 2)) for ci in c])
    C1, l1 = kmeans(X, 3, seed=7)
    C2, l2 = kmeans(X, 3, seed=7)
    assert np.array_equal(l1, l2) and np.allclose(C1, C2)
    assert np.allclose(np.sort(C1, axis=0), np.sort(c, axis=0), atol=0.05)
    assert n_clusters(1000, 1, 200) == 6


def test_frontier_hypotheses_look_back_at_the_points():
    pts = np.array([[0.0, 0, 0], [0.001, 0, 0], [0.0, 0.001, 0]] * 10)
    nrm = np.tile([0, 0, 1.0], (len(pts), 1))
    H, lab = frontier_hypotheses(pts, nrm, 0.65)
    assert len(H) == 1 and H[0].size == 30
    assert np.allclose(H[0].base_T_cam[:3, 2], [0, 0, -1], atol=1e-9)
    assert abs(H[0].base_T_cam[2, 3] - 0.65) < 1e-9


def test_score_reading_is_beta_exp_minus_2d():
    c = ScoreConfig()
    assert distance_term(0.0, c) == pytest.approx(100.0)
    assert distance_term(0.5, c) == pytest.approx(100 * np.exp(-1.0))
    cam = Camera(np.array([[500, 0, 320], [0, 500, 240], [0, 0, 1.0]]), 640, 480, 0.3, 1.2)
    T = camera_looking_along(np.array([[0, 0, 0.65], [0.5, 0, 0.65]]),
                             np.array([[0, 0, -1.0], [0, 0, -1.0]]))
    pts = np.zeros((10, 3))
    nrm = np.tile([0, 0, 1.0], (10, 1))
    s, nv, d = score_poses(T, np.array([5, 5]), np.zeros(3), pts, nrm, np.zeros((0, 3)),
                           np.zeros((0, 3)), np.zeros(0), cam, c)
    assert list(nv) == [10, 0]  # the second looks 0.5 m to the side: outside its frustum
    assert s[0] == pytest.approx(0.8 * 10 + 100 * np.exp(-2 * 0.65) + 0.2 * 5)


def test_dplane_from_a_plane_of_edge_points():
    rng = np.random.default_rng(0)
    # edge points on the plane x = 0.1 (normal +-x), seen from a camera on the +x side
    yz = rng.uniform(-0.02, 0.02, (200, 2))
    P = np.column_stack((np.full(200, 0.1), yz))
    uv = np.column_stack((yz[:, 0] * 1e4, yz[:, 1] * 1e4))
    planes, _ = find_dplanes(uv, P, np.array([0.8, 0.0, 0.0]), None, 0, 0,
                             DPlaneConfig(step_clusters=1000))
    assert len(planes) == 1
    assert np.allclose(planes[0].normal, [1, 0, 0], atol=1e-6)  # toward the camera
    # seen edge-on (80-90 deg): duplicated with both normals
    planes, _ = find_dplanes(uv, P, np.array([0.1, 0.0, 0.8]), None, 0, 0,
                             DPlaneConfig(step_clusters=1000))
    assert len(planes) == 2 and np.allclose(planes[0].normal, -planes[1].normal)


def test_voi_box_inflated():
    K = np.array([[500, 0, 50], [0, 500, 50], [0, 0, 1.0]])
    D = np.full((100, 100), 0.5, np.float32)
    box = volume_of_interest(D, K, np.eye(4), (25, 25, 75, 75))
    # 50 px at 0.5 m / 500 px = 49 mm across, +10 %
    assert np.allclose(np.sort(box.half_size[:2]), [0.049 / 2 * 1.1] * 2, rtol=0.01)


# -- the loop -------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def venous(tmp_path_factory):
    from surfcli.rig.sim.phantoms import make_phantom
    from surfcli.rig.sim.scene import save_scene

    d = tmp_path_factory.mktemp("wv")
    return save_scene(make_phantom("wound-venous", seed=0), d / "scene")


@pytest.fixture
def nbv_cli(cli):
    return cli


def test_nbv_venous_completes_in_two_views_with_coverage(nbv_cli, venous, tmp_path):
    from surfcli.evaluation.accuracy import EvalConfig, evaluate_cloud
    from surfcli.rig.sim.scene import load_scene
    from surfcli.runs.clouds import read_cloud

    run = tmp_path / "run"
    r = nbv_cli("nbv", run, "--scene", venous, "--max-views", "4", "--json")
    assert r.code == 0, r
    s = json.loads(r.out)
    assert 1 <= s["views"] <= 2 and s["stop_reason"] in ("complete", "no reachable hypothesis")
    for f in ("final.ply", "summary.json", "cycle_0/hypotheses.json", "cycle_0/classes.npz",
              "cycle_0/cycle.png", "cycle_0/recording.npz", "cycle_0/dplanes.json"):
        assert (run / "nbv" / f).exists(), f
    man = json.loads((run / "run.json").read_text())
    assert man["commands"][-1]["results"]["robot"] == "ur5e"
    sc = load_scene(venous)
    wound = sc.by_role("wound")[0]
    others = [(m.vertices, m.triangles) for m in sc.meshes if m.role != "wound"]
    T = json.loads((run / "rig/rig_wound.json").read_text())["base_T_scene"]
    P = read_cloud(run / "nbv/final.ply").points
    Ts = np.linalg.inv(np.asarray(T))
    P = P @ Ts[:3, :3].T + Ts[:3, 3]
    ev = evaluate_cloud(P, (wound.vertices, wound.triangles), others,
                        EvalConfig(gt_samples=20000, icp=True, density_min_points=4,
                                   density_radius_m=0.002))
    assert float(np.mean(ev.gt_distances < 0.002)) > 0.95  # wound surface reached
    # The run records its rig as capture does, so `surfcli eval --input nbv/final.ply`
    # places the base-frame cloud in the scene.
    rig = json.loads((run / "rig/rig.json").read_text())
    assert np.allclose(rig["base_T_scene"], T)
    r = nbv_cli("eval", run, "--scene", venous, "--input", run / "nbv/final.ply", "--icp",
                "--json")
    assert r.code == 0, r
    given = json.loads(r.out)
    assert given["cloud_to_mesh"]["mean_m"] < 0.00015
    # without --input, eval of an nbv run takes nbv/final.ply, with the same figures, and
    # its density coverage is measured at the fused cloud's 1 mm voxels (7 points in 2 mm)
    r = nbv_cli("eval", run, "--scene", venous, "--icp", "--name", "default", "--json")
    assert r.code == 0, r
    dflt = json.loads(r.out)
    assert dflt["input"].endswith("final.ply")
    assert dflt["cloud_to_mesh"] == given["cloud_to_mesh"]
    assert dflt["coverage"]["density_requirement"].startswith("7 points")
    assert dflt["coverage"]["density"] > 0.9
    assert not any("pose error" in w for w in dflt["warnings"])
    # without --icp the model is measured where the arm reported its first view: the figure
    # carries the arm's pose error, and eval says so
    r = nbv_cli("eval", run, "--scene", venous, "--name", "no-icp", "--json")
    assert r.code == 0, r
    raw = json.loads(r.out)
    assert any("pose error" in w and "--icp" in w for w in raw["warnings"])
    assert raw["cloud_to_mesh"]["mean_m"] > given["cloud_to_mesh"]["mean_m"]


def test_nbv_plane_scene_no_wound_exit_1(nbv_cli, tmp_path):
    from surfcli.rig.sim.primitives import plane_scene
    from surfcli.rig.sim.scene import save_scene

    scene = save_scene(plane_scene(), tmp_path / "plane")
    r = nbv_cli("nbv", tmp_path / "run", "--scene", scene)
    assert r.code == 1, r
    assert "wound" in r.err and "Traceback" not in r.err
    assert (tmp_path / "run/nbv/summary.json").exists()


def test_nbv_bad_max_views_exit_2(nbv_cli, venous, tmp_path):
    r = nbv_cli("nbv", tmp_path / "run", "--scene", venous, "--max-views", "0")
    assert r.code == 2


# -- added with issue 9 follow-up: fast visibility, retirement, bad input --------------------

def test_visible_matches_per_point_reference():
    from surfcli.nbv.scoring import visible

    rng = np.random.default_rng(3)
    cam = Camera(np.array([[600, 0, 320], [0, 600, 240], [0, 0, 1.0]]), 640, 480, 0.3, 1.2)
    d = rng.normal(size=(40, 3))
    d[:, 2] = np.abs(d[:, 2]) + 0.3
    d /= np.linalg.norm(d, axis=1)[:, None]
    T = camera_looking_along(0.6 * d, -d)
    P = rng.uniform(-0.2, 0.2, (300, 3))
    N = rng.normal(size=(300, 3))
    N /= np.linalg.norm(N, axis=1)[:, None]
    got = visible(T, P, N, cam, 60.0)
    ref = np.zeros_like(got)
    for i, Ti in enumerate(T):  # the textbook test, one pose at a time
        pc = (P - Ti[:3, 3]) @ Ti[:3, :3]
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = 600 * pc[:, 0] / z + 320
            v = 600 * pc[:, 1] / z + 240
        ray = (P - Ti[:3, 3]) / np.linalg.norm(P - Ti[:3, 3], axis=1)[:, None]
        ref[i] = ((z >= 0.3) & (z <= 1.2) & (u >= 0) & (u < 640) & (v >= 0) & (v < 480)
                  & (np.sum(ray * N, axis=1) < -np.cos(np.radians(60))))
    assert got.sum() > 100 and np.array_equal(got, ref)


def test_dplane_retired_once_viewed_along_its_normal():
    from surfcli.nbv.dplanes import DPlane, retire_viewed

    cam = Camera(np.array([[600, 0, 320], [0, 600, 240], [0, 0, 1.0]]), 640, 480, 0.3, 1.2)
    p = DPlane(0, np.zeros(3), np.array([1.0, 0, 0]), np.zeros((20, 3)), np.zeros(20, bool), 0)
    q = DPlane(1, np.zeros(3), np.array([0.0, 0, 1]), np.zeros((20, 3)), np.zeros(20, bool), 0)
    a = np.radians(30)  # a view 30 deg off p's normal, 60 deg off q's
    u = np.array([np.cos(a), 0, np.sin(a)])
    T = camera_looking_along(0.65 * u, -u)[None]
    keep, gone = retire_viewed([p, q], T, cam, DPlaneConfig(retire_viewed_deg=45))
    assert [x.id for x in gone] == [0] and [x.id for x in keep] == [1]
    assert "retired" in p.status and q.status == "active"


def _reach_only(positions):
    """A Reach that accepts only poses at ``positions`` (the survey)."""
    from surfcli.nbv.planner import Reach

    P = np.asarray(positions)

    def check(T):
        d = np.linalg.norm(np.asarray(T)[:, None, :3, 3] - P[None], axis=2).min(axis=1)
        ok = d < 1e-6
        return ok, np.where(ok, "ok", "out_of_reach")
    return Reach(check)


def test_nbv_wound_outside_every_reachable_view_exit_1(nbv_cli, venous, tmp_path,
                                                       monkeypatch):
    import surfcli.nbv.loop as loop

    def fake_reach(model, tool_T_cam, collider, base_T_scene, sensor, q_ref=None):
        cfg = loop.NbvConfig()

        class _R:
            pass
        r = _R()
        r.base_T_scene = base_T_scene
        return _reach_only(loop._survey_poses(r, cfg)[:, :3, 3])

    monkeypatch.setattr(loop, "arm_reach", fake_reach)
    run = tmp_path / "run"
    r = nbv_cli("nbv", run, "--scene", venous, "--max-views", "3")
    assert r.code == 1, r
    assert "outside every reachable view" in r.err and "Traceback" not in r.err
    assert '"failure_kind": "unreachable"' in (run / "nbv/summary.json").read_text()
    assert (run / "nbv/survey.npz").exists()  # the survey recording is kept
    man = json.loads((run / "run.json").read_text())
    assert any(o["path"].endswith("survey.npz") for o in man["commands"][-1]["outputs"])


@pytest.fixture(scope="module")
def pressure(tmp_path_factory):
    from surfcli.rig.sim.phantoms import make_phantom
    from surfcli.rig.sim.scene import save_scene

    d = tmp_path_factory.mktemp("pu")
    return save_scene(make_phantom("wound-pressure", seed=0), d / "scene")


def _empty_captures(monkeypatch, empty):
    """The simulated rig's captures return no depth where ``empty(n)`` (n: the capture's
    number from 1, the survey first)."""
    import surfcli.rig.registry as registry

    real = registry.build_sim

    def build(*a, **kw):
        rig, scale = real(*a, **kw)
        cap = rig.capture
        n = {"calls": 0}

        def capture(*ca, **ck):
            f = cap(*ca, **ck)
            n["calls"] += 1
            if empty(n["calls"]):
                f.depth_m[:] = 0
            return f
        rig.capture = capture
        return rig, scale

    monkeypatch.setattr(registry, "build_sim", build)


def test_nbv_scanner_returns_nothing_goes_on(nbv_cli, pressure, tmp_path,
                                                      monkeypatch):
    _empty_captures(monkeypatch, lambda n: n >= 3)   # survey, view 0, then nothing
    run = tmp_path / "run"
    r = nbv_cli("nbv", run, "--scene", pressure, "--max-views", "4")
    # an empty view is recorded and the loop goes on (it plans around it) to a stop reason
    assert r.code == 0, r
    assert "Traceback" not in r.err
    for f in ("cycle_0/recording.npz", "cycle_1/recording.npz", "final.ply",
              "transforms.json", "summary.json"):
        assert (run / "nbv" / f).exists(), f
    summ = json.loads((run / "nbv" / "summary.json").read_text())
    cyc = summ["cycles"]
    assert not cyc[0]["empty"] and all(c["empty"] for c in cyc[1:]) and len(cyc) >= 2
    assert all(c["points"] == 0 for c in cyc[1:])
    assert summ["stop_reason"] and summ["status"] == "ok"
    man = json.loads((run / "run.json").read_text())
    assert any(o["path"].endswith("final.ply") for o in man["commands"][-1]["outputs"])


def test_nbv_a_view_after_an_empty_one_is_classified(nbv_cli, pressure, tmp_path,
                                                     monkeypatch):
    """One empty view (the second recording) and real ones after it: the views after it
    are classified with every recording's position (the recording index counts the empty
    one), and the run ends with a stop reason."""
    _empty_captures(monkeypatch, lambda n: n == 3)   # survey, view 0, then view 1 empty
    run = tmp_path / "run"
    r = nbv_cli("nbv", run, "--scene", pressure, "--max-views", "4")
    assert r.code == 0, r
    cyc = json.loads((run / "nbv" / "summary.json").read_text())["cycles"]
    assert [c["empty"] for c in cyc[:2]] == [False, True]
    assert len(cyc) >= 3 and not any(c["empty"] for c in cyc[2:])


def test_nbv_a_blocked_path_to_the_first_view_takes_another_first_pose(
        nbv_cli, venous, tmp_path, monkeypatch):
    """The joint-space path to the first view is blocked (a self-collision on the way): the
    loop takes another pose of the first view's sphere slice, clear of the blocked one,
    instead of ending the job with exit 1."""
    import surfcli.rig.registry as registry
    from surfcli.errors import UnreachableError

    real = registry.build_sim
    moves = []

    def build(*a, **kw):
        rig, scale = real(*a, **kw)
        move = rig.move_camera

        def move_camera(T, *ma, **mk):
            moves.append(np.asarray(T, float).copy())
            if len(moves) == 2:   # survey, then the first view
                raise UnreachableError("ur5e: the joint-space path to pose is blocked: "
                                       "self_collision at 34% of the move")
            return move(T, *ma, **mk)
        rig.move_camera = move_camera
        return rig, scale

    monkeypatch.setattr(registry, "build_sim", build)
    run = tmp_path / "run"
    r = nbv_cli("nbv", run, "--scene", venous, "--max-views", "2")
    assert r.code == 0, r
    cyc = json.loads((run / "nbv" / "summary.json").read_text())["cycles"]
    assert len(cyc) >= 1 and not cyc[0]["empty"]
    assert "the path to a pose this close was blocked" in cyc[0]["why_next"]
    assert cyc[0]["why_next"].endswith("(after a blocked path)")
    # the first view was taken at least the planner's proximity away from the blocked pose
    assert np.linalg.norm(moves[2][:3, 3] - moves[1][:3, 3]) >= 0.08 - 1e-9


def test_nbv_corrupt_rig_file_and_scene_exit_2(nbv_cli, venous, tmp_path):
    bad = tmp_path / "rig.json"
    bad.write_text('{"schema": "surfcli/rigfile@1", "body": {"robot": ')
    r = nbv_cli("nbv", tmp_path / "run", "--scene", venous, "--rig-file", bad)
    assert r.code == 2 and "Traceback" not in r.err, r
    sc = tmp_path / "scene"
    sc.mkdir()
    (sc / "scene.json").write_text("not json")
    r = nbv_cli("nbv", tmp_path / "run2", "--scene", sc)
    assert r.code == 2 and "Traceback" not in r.err, r


def test_nbv_venous_targets_on_ground_truth(venous):
    """Issue 9 targets on the venous ulcer (UR5e + phoxi-m): 1-2 views, >= 99 % of the
    reachable-visible and of the whole wound at Alg. 2 density, mean error <= 0.15 mm and
    >= 98.75 % of points < 0.5 mm after alignment to the reference."""
    from surfcli.nbv import classification as cl
    from surfcli.nbv.evaluation import NbvEvalConfig, evaluate_nbv
    from surfcli.nbv.loop import NbvConfig, run_nbv
    from surfcli.nbv.planner import arm_reach
    from surfcli.nbv.rigs import wound_rig_file
    from surfcli.rig.capture import CaptureConfig
    from surfcli.rig.registry import build_sim
    from surfcli.rig.sim.scene import load_scene

    sc = load_scene(venous)
    rig, _ = build_sim(CaptureConfig(sensor="phoxi-m", robot="ur5e", seed=0), scene=sc,
                       rig_file=wound_rig_file("ur5e", "phoxi-m", venous.parent / "rig"))
    cfg = NbvConfig()
    res = run_nbv(rig, cfg)
    assert res.failure is None and 1 <= res.views <= 2 and res.stop_reason == "complete"
    assert res.completeness == "complete", res.unseen  # nothing unseen in the volume
    arm = rig.robot
    reach = arm_reach(arm.model, rig.tool_T_cam, arm.collider, rig.base_T_scene, arm.sensor)
    mn = cl.scaled_min_neighbours(60, float(rig.camera.sensor.K[0, 0]), cfg.d_rec())
    ev = evaluate_nbv(res, sc, rig.base_T_scene, reach.check, rig.camera.sensor, cfg.d_rec(),
                      mn, NbvEvalConfig(gt_samples=10000, azimuths=12, polar_step_deg=20))
    assert ev["coverage_dense_reachable"] >= 0.99 and ev["coverage_dense_all"] >= 0.99, ev
    assert ev["mean_mm"] <= 0.15 and ev["lt_05"] >= 0.9875, ev


def test_nbv_pressure_stops_by_itself_within_five_views(pressure):
    """Issue 9 on the stage-IV pressure ulcer (UR5e + phoxi-m): the loop stops by itself in
    <= 5 views (max_views 8 is not what stops it) and the accuracy targets hold. The
    reachable-visible coverage target (>= 99 %) is NOT met (~83 %; bench_nbv)."""
    from surfcli.nbv import classification as cl
    from surfcli.nbv.evaluation import NbvEvalConfig, evaluate_nbv
    from surfcli.nbv.loop import NbvConfig, run_nbv
    from surfcli.nbv.planner import arm_reach
    from surfcli.nbv.rigs import wound_rig_file
    from surfcli.rig.capture import CaptureConfig
    from surfcli.rig.registry import build_sim
    from surfcli.rig.sim.scene import load_scene

    sc = load_scene(pressure)
    rig, _ = build_sim(CaptureConfig(sensor="phoxi-m", robot="ur5e", seed=0), scene=sc,
                       rig_file=wound_rig_file("ur5e", "phoxi-m", pressure.parent / "rig"))
    cfg = NbvConfig(max_views=8)
    res = run_nbv(rig, cfg)
    assert res.failure is None and 2 <= res.views <= 5, res.summary()
    assert res.stop_reason in ("complete", "no reachable hypothesis") \
        or res.stop_reason.startswith("incomplete: ")
    arm = rig.robot
    reach = arm_reach(arm.model, rig.tool_T_cam, arm.collider, rig.base_T_scene, arm.sensor)
    mn = cl.scaled_min_neighbours(60, float(rig.camera.sensor.K[0, 0]), cfg.d_rec())
    ev = evaluate_nbv(res, sc, rig.base_T_scene, reach.check, rig.camera.sensor, cfg.d_rec(),
                      mn, NbvEvalConfig(gt_samples=10000, azimuths=12, polar_step_deg=20))
    assert ev["mean_mm"] <= 0.15 and ev["lt_05"] >= 0.9875, ev
    assert ev["coverage_dense_reachable"] > 0.7, ev  # regression guard, target not met


# -- exact oracle (MILP) -------------------------------------------------------------------

def _classic_greedy_trap():
    """Six samples; views A = {0,1,2}, B = {3,4,5} and the big middle C = {1,2,3,4}.
    Greedy takes C first and then sees 5 with 2 views; A + B see all 6."""
    M = np.zeros((3, 6), bool)
    M[0, [0, 1, 2]] = True
    M[1, [3, 4, 5]] = True
    M[2, [1, 2, 3, 4]] = True
    return M


def test_exact_max_coverage_beats_greedy_on_the_classic_trap():
    from surfcli.nbv.evaluation import exact_oracle, max_coverage_exact

    M = _classic_greedy_trap()
    cov = np.zeros(6, bool)
    for _ in range(2):  # greedy, as reachable_visible does it
        cov |= M[int(np.argmax((M & ~cov).sum(axis=1)))]
    assert cov.sum() == 5
    for enum in (0, 2):  # the MILP and the enumeration
        r = max_coverage_exact(M, 2, enumerate_up_to=enum)
        assert r.optimal and sorted(r.views.tolist()) == [0, 1] and r.share == 1.0, r
    r = max_coverage_exact(M, 1, enumerate_up_to=0)
    assert r.optimal and r.views.tolist() == [2] and abs(r.share - 4 / 6) < 1e-12
    ex = exact_oracle(M, 3, 1.0)
    assert [round(q["share"], 6) for q in ex["exact"]] == [round(4 / 6, 6), 1.0, 1.0]
    assert ex["min_views"]["views"] == 2 and ex["min_views"]["optimal"]


def test_exact_min_views_for_a_share():
    from surfcli.nbv.evaluation import min_views_exact

    M = _classic_greedy_trap()
    assert min_views_exact(M, 1.0).k == 2  # greedy needs 3 (C, then A, then B)
    assert min_views_exact(M, 0.6).k == 1  # C sees 4/6
    r = min_views_exact(M, 0.8)
    assert r.k == 2 and r.optimal and r.bound == 2 and r.share >= 0.8
    # weights: sample 0 heavy, so A alone meets 60 %
    w = np.array([10.0, 1, 1, 1, 1, 1])
    r = min_views_exact(M, 0.6, weights=w)
    assert r.k == 1 and r.views.tolist() == [0]


def test_exact_signature_collapse_keeps_the_optimum():
    """Weighted signatures give the optimum of the uncollapsed matrix (MILP forced) and of
    brute force over every k-set, with duplicated samples, dominated and equal views."""
    from itertools import combinations

    from surfcli.nbv.evaluation import collapse_signatures, max_coverage_exact

    rng = np.random.default_rng(3)
    base = rng.random((7, 12)) < 0.35
    M = np.hstack([base, base[:, :5], base[:, :2]])  # repeated columns
    M = np.vstack([M, M[0] & M[1], M[3]])  # a dominated view and a copy
    w = rng.uniform(0.5, 2.0, M.shape[1])
    U, W = collapse_signatures(M, w)
    assert U.shape[1] < M.any(axis=0).sum() and abs(W.sum() - w[M.any(axis=0)].sum()) < 1e-9
    tot = w[M.any(axis=0)].sum()
    for k in (1, 2, 3, 4):
        brute = max(w[M[list(c)].any(axis=0)].sum() for c in combinations(range(len(M)), k))
        a = max_coverage_exact(M, k, w, collapse=True, enumerate_up_to=0)
        b = max_coverage_exact(M, k, w, collapse=False, enumerate_up_to=0)
        assert a.optimal and b.optimal
        assert abs(a.share - brute / tot) < 1e-9 and abs(b.share - brute / tot) < 1e-9, k
        assert abs(a.bound - a.share) < 1e-6
        if k <= 2:
            c = max_coverage_exact(M, k, w)
            assert abs(c.share - brute / tot) < 1e-9 and c.status.startswith("optimal")


def test_exact_oracle_rejects_malformed_input():
    from surfcli.nbv.evaluation import (collapse_signatures, exact_oracle, max_coverage_exact,
                                        min_views_exact)

    M = _classic_greedy_trap()
    with pytest.raises(ValueError, match="non-empty"):
        max_coverage_exact(np.zeros((0, 5), bool), 1)
    with pytest.raises(ValueError, match="non-empty"):
        min_views_exact(np.zeros((3, 0), bool))
    with pytest.raises(ValueError, match="2-D"):
        collapse_signatures(np.ones(6, bool))
    with pytest.raises(ValueError, match="one entry per sample"):
        max_coverage_exact(M, 1, weights=np.ones(5))
    with pytest.raises(ValueError, match="non-negative"):
        max_coverage_exact(M, 1, weights=-np.ones(6))
    with pytest.raises(ValueError, match="boolean"):
        max_coverage_exact(M * 2.5, 1)
    with pytest.raises(ValueError, match="positive integer"):
        max_coverage_exact(M, 0)
    with pytest.raises(ValueError, match="share"):
        min_views_exact(M, 1.5)
    with pytest.raises(ValueError, match="no view sees"):
        exact_oracle(np.zeros((2, 4), bool), 2)


def test_a_view_predicted_to_see_nothing_is_not_taken():
    """Eq. 1 gives a hypothesis that sees no deficient point a score from its distance and
    cluster-size terms alone; the planner does not take it (nor a sphere-slice pose that
    sees nothing), unless told to with ``min_visible = 0``."""
    from surfcli.nbv.hypotheses import Hypothesis
    from surfcli.nbv.planner import PlannerConfig, Reach, plan_next_view

    cam = Camera(np.array([[600, 0, 320], [0, 600, 240], [0, 0, 1.0]]), 640, 480, 0.3, 1.2)
    up = np.array([0.0, 0, 1])
    # a frontier patch on the plane z = 0 at x = +0.5; the hypotheses look at x = -0.5
    fp = np.column_stack((np.full(50, 0.5), np.linspace(-0.02, 0.02, 50), np.zeros(50)))
    inputs = dict(previous_position=np.array([0.0, 0, 1.0]), frontier_points=fp,
                  frontier_normals=np.tile(up, (50, 1)), dplane_centres=np.zeros((0, 3)),
                  dplane_normals=np.zeros((0, 3)), dplane_sizes=np.zeros(0, np.int64))

    def hyps():
        T = camera_looking_along(np.array([[-0.5, 0, 0.65], [-0.5, 0.1, 0.65]]), -up[None])
        hs = [Hypothesis(t, "dplane", 40, np.array([-0.5, y, 0.0])) for t, y in zip(T, (0, .1))]
        s, nv, _ = score_poses(T, np.array([40.0, 30.0]), cam=cam, **inputs)
        for h, a, b in zip(hs, s, nv):
            h.score, h.n_visible = float(a), int(b)
        return hs

    every = Reach(lambda X: (np.ones(len(X), bool), np.full(len(X), "ok", object)))
    hs = hyps()
    assert [h.n_visible for h in hs] == [0, 0] and min(h.score for h in hs) > 0
    plan = plan_next_view(hs, np.zeros((0, 3)), every, inputs, cam)
    assert plan.base_T_cam is None and plan.chosen == -1
    assert all("sees 0 deficient points (< 1)" in h.status for h in hs)
    # the hypotheses' own poses out of reach: not replaced by a sphere pose either (with the
    # paper's rule, one of their sphere slice's, which see nothing, is taken)
    own = np.stack([h.base_T_cam[:3, 3] for h in hs])

    def not_own(X):
        ok = np.linalg.norm(X[:, None, :3, 3] - own[None], axis=2).min(axis=1) > 1e-6
        return ok, np.where(ok, "ok", "out_of_reach")
    hs = hyps()
    plan = plan_next_view(hs, np.zeros((0, 3)), Reach(not_own), inputs, cam)
    assert plan.base_T_cam is None and plan.sphere_candidates == 0
    assert all("sees 0 deficient points" in h.status for h in hs)
    plan = plan_next_view(hyps(), np.zeros((0, 3)), Reach(not_own), inputs, cam,
                          PlannerConfig(min_visible=0))
    assert plan.via_sphere and plan.base_T_cam is not None
    assert plan.counts["predicted_visible"] == 0   # the sphere pose's own N_v
    hs = hyps()
    plan = plan_next_view(hs, np.zeros((0, 3)), every, inputs, cam, PlannerConfig(min_visible=0))
    assert plan.chosen == 0 and plan.base_T_cam is not None  # the paper's rule takes it
    # a hypothesis that sees the patch is taken
    T = camera_looking_along(np.array([[0.5, 0, 0.65]]), -up[None])
    h = Hypothesis(T[0], "frontier", 50, np.array([0.5, 0, 0.0]))
    s, nv, _ = score_poses(T, np.array([50.0]), cam=cam, **inputs)
    h.score, h.n_visible = float(s[0]), int(nv[0])
    plan = plan_next_view(hyps() + [h], np.zeros((0, 3)), every, inputs, cam)
    assert h.n_visible == 50 and plan.chosen == 2 and plan.counts["predicted_visible"] == 50
