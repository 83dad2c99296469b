"""Occlusion-aware NBV pieces (surfcli/nbv/occlusion.py, planner.local_candidates,
loop.pose_disagreement) and the wound-undercut phantom with its mesher (marching_tets.py)."""

from __future__ import annotations

import numpy as np
import pytest


def _box(lo, hi):
    """Closed outward-oriented box mesh."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = np.array([[lo[0], lo[1], lo[2]], [hi[0], lo[1], lo[2]], [hi[0], hi[1], lo[2]],
                  [lo[0], hi[1], lo[2]], [lo[0], lo[1], hi[2]], [hi[0], lo[1], hi[2]],
                  [hi[0], hi[1], hi[2]], [lo[0], hi[1], hi[2]]])
    t = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                  [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])
    return v, t


class _Frame:
    def __init__(self, depth, K):
        self.depth_m, self.K = depth, K


def _plate_frame():
    """A camera 0.5 m above (scene z = 0.6) looking down at a plate at z = 0.1: its
    depth image (every pixel 0.5 m), intrinsics and pose."""
    from surfcli.nbv.voi import camera_looking_along

    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    T = camera_looking_along(np.array([0.0, 0, 0.6]), np.array([0.0, 0, -1]))
    return _Frame(np.full((48, 64), 0.5), K), T


def test_range_image_mesh_plate_and_depth_jump():
    from surfcli.nbv.occlusion import range_image_mesh

    f, T = _plate_frame()
    v, t = range_image_mesh(f.depth_m, f.K, T, stride=1)
    assert np.allclose(v[:, 2], 0.1, atol=1e-6)
    assert len(t) == 2 * 47 * 63
    d = f.depth_m.copy()
    d[:, 32:] = 0.3                         # a 0.2 m jump between two columns: not joined
    v, t = range_image_mesh(d, f.K, T, stride=1)
    assert len(t) == 2 * 47 * 62
    d[5, 5] = 0                             # an invalid pixel drops its 6 triangles
    assert len(range_image_mesh(d, f.K, T, stride=1)[1]) == 2 * 47 * 62 - 6


def test_known_scene_occludes_through_recorded_surface_and_support():
    from surfcli.nbv.occlusion import KnownScene, OcclusionConfig

    f, T = _plate_frame()
    ks = KnownScene(np.eye(4), None, OcclusionConfig())
    ks.set_recordings([(f, T)])
    cam = np.array([[0.0, 0, 1.0]] * 3)
    pts = np.array([[0.0, 0, 0.05],         # under the recorded plate: hidden
                    [0.0, 0, 0.1],          # on the plate itself: its own surface, seen
                    [0.0, 0, 0.2]])         # above it: seen
    assert ks.occluded(cam, pts).tolist() == [True, False, False]
    # from below the table top (scene z = 0) the support plane hides a point above it
    assert ks.occluded(np.array([[1.0, 0, -0.2]]), np.array([[1.0, 0, 0.3]])).tolist() == [True]
    # off the plate, from above: nothing in the way
    assert ks.occluded(np.array([[1.0, 0, 1.0]]), np.array([[1.0, 0, 0.3]])).tolist() == [False]


def test_score_poses_does_not_count_a_point_under_an_overhang():
    """The frustum-and-normal test sees a point facing the camera under a flap; the ray cast
    against the known flap (the patient surface) does not."""
    from surfcli.nbv.occlusion import KnownScene
    from surfcli.nbv.scoring import Camera, score_poses
    from surfcli.nbv.voi import camera_looking_along
    from surfcli.robot.collision import SceneCollider

    flap = _box([-0.05, -0.05, 0.20], [0.05, 0.05, 0.21])     # a 1 cm skin flap
    col = SceneCollider([flap], table_boxes=None)
    ks = KnownScene(np.eye(4), col)
    cam = Camera(np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]), 640, 480, 0.2, 1.5)
    T = camera_looking_along(np.array([[0.0, 0, 0.8], [0.6, 0, 0.15]]),
                             np.array([[0.0, 0, -1], [-1.0, 0, 0]]))
    p = np.array([[0.0, 0, 0.15]])
    # normal toward both cameras (45 deg between them): within the incidence limit of each
    n = np.array([[1.0, 0, 1.0]]) / np.sqrt(2)
    args = dict(sizes=np.zeros(2), previous_position=np.zeros(3), frontier_points=p,
                frontier_normals=n, dplane_centres=np.zeros((0, 3)),
                dplane_normals=np.zeros((0, 3)), dplane_sizes=np.zeros(0, int), cam=cam)
    _, nv_plain, _ = score_poses(T, **args)
    _, nv_known, _ = score_poses(T, known=ks, **args)
    assert nv_plain.tolist() == [1, 1]
    assert nv_known.tolist() == [0, 1]          # through the flap: not seen; from the side: seen


def test_view_guard_rejects_below_support_and_inside_body_with_counts():
    from surfcli.nbv.occlusion import KnownScene, ViewGuard
    from surfcli.nbv.planner import Reach
    from surfcli.nbv.voi import camera_looking_along
    from surfcli.robot.collision import SceneCollider

    body = _box([-0.1, -0.1, 0.0], [0.1, 0.1, 0.15])
    base_T_scene = np.eye(4)
    base_T_scene[:3, 3] = [0.3, 0.0, -0.2]          # robot base elsewhere: frames matter
    g = ViewGuard(KnownScene(base_T_scene, SceneCollider([body])))
    scene_pos = np.array([[0.0, 0, 0.7], [0.5, 0, -0.1], [0.5, 0, 0.02], [0.0, 0, 0.09]])
    T = camera_looking_along(scene_pos + base_T_scene[:3, 3], np.array([0.0, 0, -1]))
    ok, why = g.check(T)
    assert ok.tolist() == [True, False, False, False]
    assert why[1] == why[2] == "below the support surface" and why[3] == "inside the body"
    assert g.counts == {"below the support surface": 2, "inside the body": 1}
    calls = []
    wrapped = g.wrap(Reach(lambda X: (calls.append(len(X)) or np.ones(len(X), bool),
                                      np.full(len(X), "ok", object))))
    ok2, _ = wrapped.check(T)
    assert ok2.tolist() == [True, False, False, False] and calls == [1]


def test_local_candidates_aim_at_the_target():
    from surfcli.nbv.hypotheses import Hypothesis
    from surfcli.nbv.planner import RefineConfig, local_candidates
    from surfcli.nbv.voi import camera_looking_along

    tgt = np.array([0.1, -0.2, 0.05])
    h = Hypothesis(camera_looking_along(tgt + [0, 0, 0.65], np.array([0.0, 0, -1])),
                   "frontier", 10, tgt)
    c = RefineConfig(polar_deg=(10.0, 20.0), azimuths=6, distance_factors=(0.9, 1.0))
    S = local_candidates(h, c)
    assert len(S) == 2 * (1 + 12) - 1
    d = tgt - S[:, :3, 3]
    r = np.linalg.norm(d, axis=1)
    assert np.allclose(np.einsum("ij,ij->i", S[:, :3, 2], d / r[:, None]), 1.0)   # aimed
    assert set(np.round(r, 6)) == {round(0.9 * 0.65, 6), 0.65}
    ang = np.degrees(np.arccos(np.clip(-S[:, 2, 2], -1, 1)))
    assert set(np.round(ang[r > 0.6], 6)) == {10.0, 20.0}                        # own excluded


def test_pose_disagreement_known_answer():
    from surfcli.nbv.loop import pose_disagreement

    a = np.tile(np.eye(4), (2, 1, 1))
    b = a.copy()
    b[1, :3, 3] = [0.003, 0.004, 0.0]
    th = np.radians(1.5)
    b[1, :3, :3] = [[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]]
    m, deg = pose_disagreement(a, b)
    assert m == pytest.approx(0.005) and deg == pytest.approx(1.5)


def test_marching_tetrahedra_sphere_closed_oriented_volume():
    from surfcli.rig.sim.phantoms.marching_tets import marching_tetrahedra, sample_grid

    xs = np.linspace(-1.2, 1.2, 41)
    ys = np.concatenate((np.linspace(-1.2, 0, 15), np.linspace(0.05, 1.2, 30)))  # graded
    zs = np.linspace(-1.2, 1.2, 37)
    v, t = marching_tetrahedra(sample_grid(lambda p: np.linalg.norm(p, axis=1) - 1.0,
                                           xs, ys, zs), xs, ys, zs)
    e = np.concatenate((t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]))
    _, cnt = np.unique(np.sort(e, axis=1), axis=0, return_counts=True)
    assert np.all(cnt == 2)                                   # closed
    assert len(np.unique(e, axis=0)) == len(e)                # consistently oriented
    vol = np.einsum("ij,ij->i", v[t[:, 0]], np.cross(v[t[:, 1]], v[t[:, 2]])).sum() / 6
    assert vol == pytest.approx(4 / 3 * np.pi, rel=0.01)      # outward (positive), accurate
    assert np.abs(np.linalg.norm(v, axis=1) - 1).max() < 0.01
    with pytest.raises(ValueError):
        marching_tetrahedra(np.zeros((3, 3)), xs, ys, zs)


@pytest.fixture(scope="module")
def undercut():
    from surfcli.rig.sim.phantoms import make_phantom

    return make_phantom("wound-undercut", 1, voxel=0.008, wound_voxel=0.002)


def test_wound_undercut_ground_truth(undercut):
    from surfcli.rig.sim.phantoms.wound_undercut import UndercutParams

    p = UndercutParams()
    gt = undercut.generator["ground_truth"]
    assert undercut.generator["kind"] == "wound-undercut"
    assert {m.role for m in undercut.meshes} == {"table", "subject", "wound"}
    assert gt["overhung_share"] > 0.6                         # the walls overhang
    assert gt["undermining_m"] == pytest.approx(p.undermining, abs=0.003)
    assert gt["tunnel_length_m"] == pytest.approx(p.tunnel_length, abs=0.002)
    assert gt["undercut_m"] == pytest.approx(p.cavity_radius - p.opening_radius, abs=0.004)
    assert gt["opening_area_m2"] == pytest.approx(np.pi * p.opening_radius ** 2, rel=0.2)
    assert p.wound_depth <= gt["max_depth_m"] < p.wound_depth + 0.02
    # missing tissue: more than the opening's cylinder, less than the widest one + pocket
    # + tunnel
    lo = np.pi * p.opening_radius ** 2 * p.wound_depth
    hi = np.pi * p.cavity_radius ** 2 * p.wound_depth + 0.02 * 0.036 * 0.06 * 2
    assert lo < gt["volume_m3"] < hi
    # skin and wound together are closed (they share the rim)
    v = np.concatenate([m.vertices for m in undercut.meshes if m.role != "table"])
    q = np.ascontiguousarray(np.round(v * 1e8).astype(np.int64))
    _, inv = np.unique(q.view(np.dtype((np.void, 24))).ravel(), return_inverse=True)
    off = 0
    tris = []
    for m in undercut.meshes:
        if m.role == "table":
            continue
        tris.append(inv.ravel()[m.triangles + off])
        off += len(m.vertices)
    t = np.concatenate(tris)
    e = np.sort(np.concatenate((t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]])), axis=1)
    _, cnt = np.unique(e[:, 0] * (off + 1) + e[:, 1], return_counts=True)
    assert np.all(cnt == 2)


def test_wound_undercut_bad_parameters_exit_2():
    from surfcli.errors import InputError
    from surfcli.rig.sim.phantoms import make_phantom

    with pytest.raises(InputError, match="cavity-radius"):
        make_phantom("wound-undercut", 0, opening_radius=0.03, cavity_radius=0.02)
    with pytest.raises(InputError, match="wound-depth"):
        make_phantom("wound-undercut", 0, wound_depth=0.5)
    with pytest.raises(InputError, match="takes no parameter"):
        make_phantom("wound-undercut", 0, wound_size=0.1)


def test_voxel_map_plate_free_occupied_unknown_and_gain():
    """A plate at z = 0.1 filling the view of a camera 0.5 m above: in a 10 cm x 10 cm x
    6 cm box of 1 cm cells about z = 0.105, the 3 layers above the plate are free, the
    plate's layer occupied, the 2 below unknown; a fully seen plate has no frontier. A
    4 cm hole in the recording leaves the column over its centre unknown and makes
    frontier around it. Unknown
    cells under the plate: a view from above reaches none (the recorded plate is in the
    way), a view from below all that are in its frustum."""
    from surfcli.nbv.occlusion import KnownScene, OcclusionConfig
    from surfcli.nbv.scoring import Camera
    from surfcli.nbv.unknown_space import (FREE, OCCUPIED, UNKNOWN, UnknownSpaceConfig,
                                           build_map, unknown_gain)
    from surfcli.nbv.voi import OrientedBox, camera_looking_along

    f, T = _plate_frame()
    box = OrientedBox(np.array([0.0, 0, 0.105]), np.eye(3), np.array([0.05, 0.05, 0.03]))
    cfg = UnknownSpaceConfig(voxel_m=0.01, margin_m=0.0, ray_stride_px=1)
    vm = build_map([(f, T)], box, cfg)
    assert vm.shape == (10, 10, 6)
    assert np.all(vm.state[:, :, 3:] == FREE) and np.all(vm.state[:, :, 2] == OCCUPIED)
    assert np.all(vm.state[:, :, :2] == UNKNOWN)
    assert vm.counts() == {"unknown": 200, "free": 300, "occupied": 100}
    assert len(vm.frontier()) == 0 and len(vm.unknown_near_frontier()) == 0
    # a hole: pixels looking at x, y in [-0.02, 0.02) return nothing (fx = 100 at 0.5 m:
    # 5 mm a pixel, so columns/rows 28..35 / 20..27)
    d = f.depth_m.copy()
    d[20:28, 28:36] = 0
    f2 = type(f)(d, f.K)
    vm2 = build_map([(f2, T)], box, cfg)
    assert np.all(vm2.state[4:6, 4:6, 2:] == UNKNOWN)     # the hole's inner column
    assert len(vm2.frontier()) > 0 and len(vm2.unknown_near_frontier()) > 0
    # gain: the 200 unknown cells under the plate
    cells = vm.centres(np.argwhere(vm.state == UNKNOWN))
    ks = KnownScene(np.eye(4), None, OcclusionConfig())
    ks.set_recordings([(f, T)])
    cam = Camera(f.K, 64, 48, 0.02, 1.0)
    above = camera_looking_along(np.array([0.0, 0, 0.6]), np.array([0.0, 0, -1]))
    below = camera_looking_along(np.array([0.0, 0, 0.03]), np.array([0.0, 0, 1]))
    g = unknown_gain(np.stack([above, below]), cells, cam, ks, end_tolerance_m=0.005)
    in_view = unknown_gain(below[None], cells, cam, None)[0]
    assert g[0] == 0 and g[1] == in_view > 0


def test_unseen_audit_counts_the_hole_and_what_the_arm_reaches():
    """The end-of-run audit on the plate: fully recorded, nothing unseen; with the 4 cm
    hole, the unknown cells beside the free space are counted (their volume at 1 cm cells);
    an arm that reaches no view leaves all of it unreachable, one that reaches every view
    reaches some of it through the hole."""
    from surfcli.nbv.occlusion import KnownScene, OcclusionConfig
    from surfcli.nbv.planner import Reach
    from surfcli.nbv.scoring import Camera
    from surfcli.nbv.unknown_space import UnknownSpaceConfig, unseen_audit
    from surfcli.nbv.voi import OrientedBox

    f, T = _plate_frame()
    box = OrientedBox(np.array([0.0, 0, 0.105]), np.eye(3), np.array([0.05, 0.05, 0.03]))
    cfg = UnknownSpaceConfig(voxel_m=0.01, margin_m=0.02, ray_stride_px=1)
    cam = Camera(f.K, 64, 48, 0.02, 1.0)
    every = Reach(lambda P: (np.ones(len(P), bool), np.array([""] * len(P))))
    none = Reach(lambda P: (np.zeros(len(P), bool), np.array(["no"] * len(P))))
    ks = KnownScene(np.eye(4), None, OcclusionConfig())
    ks.set_recordings([(f, T)])
    full = unseen_audit([(f, T)], box, cfg, cam, ks, every, np.array([0.0, 0, 1]), 0.5)
    assert full["cells"] == 0 and full["volume_cm3"] == 0.0
    d = f.depth_m.copy()
    d[20:28, 28:36] = 0
    f2 = type(f)(d, f.K)
    ks.set_recordings([(f2, T)])
    holed = unseen_audit([(f2, T)], box, cfg, cam, ks, every, np.array([0.0, 0, 1]), 0.5)
    assert holed["cells"] > 0
    assert holed["volume_cm3"] == pytest.approx(holed["cells"] * 1.0)  # 1 cm^3 cells
    assert holed["opening_cm2"] == pytest.approx(100.0)  # the 10 x 10 cm box
    assert holed["unseen_depth_mm"] == pytest.approx(10 * holed["cells"] / 100.0)
    assert holed["views_checked"] > 0 and 0 < holed["reachable_share"] <= 1
    blocked = unseen_audit([(f2, T)], box, cfg, cam, ks, none, np.array([0.0, 0, 1]), 0.5)
    assert blocked["cells"] == holed["cells"]
    assert blocked["views_checked"] == 0 and blocked["reachable_share"] == 0.0
    # below the reporting depth the views are not checked (a complete run does not need them)
    quick = unseen_audit([(f2, T)], box, cfg, cam, ks, every, np.array([0.0, 0, 1]), 0.5,
                         reach_above_mm=1e3)
    assert quick["cells"] == holed["cells"] and quick["reachable_share"] is None
    assert quick["views_checked"] == 0
