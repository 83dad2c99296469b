"""Next view by predicted coverage gain (surfcli/nbv/gain.py): known answers on a box with a
hidden face, the completion of unknown space and its boundary mesh."""

from __future__ import annotations

import numpy as np
import pytest

from test_nbv_occlusion import _box  # the same box mesh

VOX = 0.003


def _grid(n):
    """n x n cell centres of a VOX grid on [-n VOX / 2, n VOX / 2]^2."""
    c = (np.arange(n) + 0.5) * VOX - n * VOX / 2
    a, b = np.meshgrid(c, c, indexing="ij")
    return a.ravel(), b.ravel()


def _box_scene():
    """A 6 cm cube (centre z = 0.03, on a table at z = 0): its top face recorded and
    covered, its +x face hidden (uncovered, 20 x 20 samples of 3 mm: 36 cm^2)."""
    from surfcli.nbv.gain import SurfaceEstimate
    from surfcli.nbv.occlusion import KnownScene, OcclusionConfig

    a, b = _grid(20)
    top = np.column_stack((a, b, np.full_like(a, 0.06)))
    side = np.column_stack((np.full_like(a, 0.03), a, b + 0.03))
    P = np.vstack((top, side))
    N = np.vstack((np.tile([0.0, 0, 1], (len(top), 1)), np.tile([1.0, 0, 0], (len(side), 1))))
    est = SurfaceEstimate(P, N, np.ones(len(P), bool), np.zeros(len(P), bool))
    covered = np.r_[np.ones(len(top), bool), np.zeros(len(side), bool)]
    ks = KnownScene(np.eye(4), None, OcclusionConfig())
    ks.add_meshes([_box([-0.03, -0.03, 0.0], [0.03, 0.03, 0.06])])
    return est, covered, ks


def _cam():
    from surfcli.nbv.scoring import Camera

    return Camera(np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]), 640, 480, 0.2, 1.5)


def test_predicted_gain_is_the_hidden_face_and_none_through_an_occluder():
    """A view of the hidden face along its normal gains its 400 samples (36 cm^2 at 3 mm);
    the same view behind a plate gains none; a view from above sees only the covered top
    (the side at 90 deg incidence); with an emitter one baseline away whose line of sight a
    plate cuts, none."""
    from surfcli.nbv.gain import best_gain, predicted_visible
    from surfcli.nbv.occlusion import KnownScene, OcclusionConfig
    from surfcli.nbv.voi import camera_looking_along

    est, covered, ks = _box_scene()
    cam = _cam()
    T = camera_looking_along(np.array([[0.6, 0, 0.03], [0.0, 0, 0.66]]),
                             np.array([[-1.0, 0, 0], [0, 0, -1.0]]))
    g = best_gain(T, est, covered, cam, 60.0, ks, batch=1)
    assert g[0] == 400 and g[0] * VOX ** 2 == pytest.approx(0.06 * 0.06)
    assert g[1] < 0                       # not cast: its bound (0 uncovered) cannot win
    vis = predicted_visible(T, est, cam, 60.0, ks)
    assert vis[1, :400].all() and not vis[1, 400:].any()
    # a plate between the camera and the face
    blocked = KnownScene(np.eye(4), None, OcclusionConfig())
    blocked.add_meshes([_box([-0.03, -0.03, 0.0], [0.03, 0.03, 0.06]),
                        _box([0.3, -0.2, -0.2], [0.31, 0.2, 0.3])])
    assert best_gain(T[:1], est, covered, cam, 60.0, blocked)[0] == 0
    # the emitter 10 cm along camera x; a plate at x = 0.45 over 5..20 cm along that axis
    # cuts its lines of sight to the face (they pass 6.6..8.2 cm off axis there), not the
    # camera's (within 0.8 cm)
    u = T[0, :3, 0]
    ax = int(np.argmax(np.abs(u)))
    lo, hi = np.array([0.45, -0.2, -0.2]), np.array([0.46, 0.2, 0.3])
    span = sorted((np.sign(u[ax]) * 0.05, np.sign(u[ax]) * 0.2))
    lo[ax], hi[ax] = span[0] + T[0, ax, 3], span[1] + T[0, ax, 3]
    half = KnownScene(np.eye(4), None, OcclusionConfig())
    half.add_meshes([_box([-0.03, -0.03, 0.0], [0.03, 0.03, 0.06]), _box(lo, hi)])
    assert best_gain(T[:1], est, covered, cam, 60.0, half)[0] == 400      # camera only
    assert best_gain(T[:1], est, covered, cam, 60.0, half, baseline_m=0.1)[0] == 0


def test_gain_planner_chooses_the_view_of_the_hidden_face_and_stops():
    """On the hemisphere about the cube, the planner takes a view from the +x side; once
    the face is covered, the best gain is 0 and it stops."""
    from surfcli.nbv.gain import GainConfig, GainPlanner
    from surfcli.nbv.occlusion import OcclusionConfig
    from surfcli.nbv.planner import Reach
    from surfcli.nbv.voi import OrientedBox

    est, covered, ks = _box_scene()
    reach = Reach(lambda X: (np.ones(len(X), bool), np.full(len(X), "ok", object)))

    class _S:
        params = {"grazing_start_deg": 60.0}
        baseline_m = 0.0

    for look in (1, 2):
        gp = GainPlanner(GainConfig(enabled=True, lookahead=look), _cam(), _S(), reach,
                         np.eye(4), OcclusionConfig(), 0.6, 0.08)
        gp.est, gp.covered, gp.occluder = est, covered.copy(), ks
        gp.voi = OrientedBox(np.array([0.0, 0, 0.03]), np.eye(3), np.full(3, 0.03))
        pl = gp.plan(np.array([[0.0, 0, 0.63]]))
        assert pl.base_T_cam is not None
        c = pl.base_T_cam[:3, 3]
        assert c[0] > 0.3 and abs(c[1]) < 0.25          # on the +x side of the cube
        assert pl.counts["predicted_gain"] >= 300       # most of the 400 samples
        gp.covered[:] = True
        stop = gp.plan(np.array([[0.0, 0, 0.63]]))
        assert stop.base_T_cam is None and stop.counts["predicted_gain"] == 0
        assert "predicted gain" in stop.why and stop.stop == "complete"


def test_completion_samples_and_unknown_mesh_of_a_half_carved_box():
    """A 4 x 5 x 6 map, the top 3 layers free, the bottom 3 unknown: the completion is the
    4 x 5 unknown cells under the free space, normals +z (with the cameras above, only
    those under a recorded cell); the unknown boundary mesh is the
    interface (20 quads) and the unknown block's outer faces (bottom 20, sides 2 (4 + 5) 3
    = 54): 94 quads, 188 triangles, all inside the box."""
    from surfcli.nbv.gain import completion_samples, unknown_mesh
    from surfcli.nbv.unknown_space import FREE, OCCUPIED, VoxelMap
    from surfcli.nbv.voi import OrientedBox

    box = OrientedBox(np.array([0.1, 0.2, 0.3]), np.eye(3), np.array([0.02, 0.025, 0.03]))
    vm = VoxelMap(box, 0.01)
    assert vm.shape == (4, 5, 6)
    vm.state[:, :, 3:] = FREE
    C, N = completion_samples(vm)
    assert len(C) == 20
    assert np.allclose(C[:, 2], 0.3 - 0.005) and np.allclose(N, [0, 0, 1])
    # a recorded rim over the first two rows (top layer occupied there): with the
    # cameras above, only the 2 x 5 cells under it are completion; from below, none
    vm.state[:2, :, 5] = OCCUPIED
    assert len(completion_samples(vm)[0]) == 20
    C, _ = completion_samples(vm, up=np.array([0.0, 0, 1]))
    assert len(C) == 10 and np.all(C[:, 0] < 0.1)
    assert len(completion_samples(vm, up=np.array([0.0, 0, -1]))[0]) == 0
    V, T = unknown_mesh(vm)
    assert len(T) == 2 * 94
    assert np.all(V >= box.centre - box.half_size - 1e-6)
    assert np.all(V <= box.centre + box.half_size + 1e-6)
    # the interface quads lie in the plane between the layers (z = 0.3)
    tri_z = V[T][:, :, 2]
    assert np.sum(np.all(np.isclose(tri_z, 0.3, atol=1e-6), axis=1)) == 2 * 20


def test_loop_gain_planner_switch_in_config():
    """The planner is a switch of the loop's config (Filko's Eq. 1 planner stays)."""
    from surfcli.fields import config_from_dict
    from surfcli.nbv.loop import NbvConfig

    cfg = config_from_dict(NbvConfig, {**NbvConfig().to_dict(),
                                       "gain": {"enabled": False, "lookahead": 1}})
    assert cfg.gain.enabled is False and cfg.gain.lookahead == 1


class _Sensor:
    params = {"grazing_start_deg": 60.0}
    baseline_m = 0.0


def _strip_planner(joint: bool, max_views: int = 6):
    """A 60 cm strip of 200 samples (3 mm) at z = 0.05, none covered, and three downward
    candidate views (no occluder): A sees samples 0-99, B 100-199, C (higher, between
    them) 33-166, the most of the three. Greedy takes C, then A or B (167 of 200); the
    best pair is {A, B} (all 200)."""
    from surfcli.nbv.gain import GainConfig, GainPlanner, SurfaceEstimate
    from surfcli.nbv.occlusion import OcclusionConfig
    from surfcli.nbv.planner import Reach
    from surfcli.nbv.voi import OrientedBox, camera_looking_along

    x = (np.arange(200) + 0.5) * VOX
    P = np.column_stack((x, np.zeros_like(x), np.full_like(x, 0.05)))
    est = SurfaceEstimate(P, np.tile([0.0, 0, 1], (200, 1)), np.ones(200, bool),
                          np.zeros(200, bool))
    C = np.array([[0.15, 0, 0.05 + 0.149 / 0.64], [0.45, 0, 0.05 + 0.149 / 0.64],
                  [0.3, 0, 0.05 + 0.2 / 0.64]])
    T = camera_looking_along(C, np.tile([0.0, 0, -1], (3, 1)))
    reach = Reach(lambda X: (np.ones(len(X), bool), np.full(len(X), "ok", object)))
    gp = GainPlanner(GainConfig(enabled=True, joint=joint, joint_max_views=max_views,
                                refine_top=0), _cam(), _Sensor(), reach, np.eye(4),
                     OcclusionConfig(), 0.3, 0.08)
    gp.est, gp.covered, gp.occluder = est, np.zeros(200, bool), None
    gp.voi = OrientedBox(np.array([0.3, 0, 0.05]), np.eye(3), np.array([0.3, 0.01, 0.01]))
    gp._hemi = T
    return gp, T


def test_joint_step_takes_a_view_of_the_optimal_pair_not_greedys():
    """Greedy (joint off) records C (134 samples); the joint step plans {A, B} and records
    A or B (100); after A is recorded, it takes B (the other 100): all 200 in two views,
    where greedy's two reach 167. With a set of one (joint_max_views = 1) it is greedy."""
    gp, T = _strip_planner(joint=False)
    far = np.array([[5.0, 5, 5]])
    pl = gp.plan(far)
    assert np.allclose(pl.base_T_cam, T[2]) and pl.counts["predicted_gain"] == 134
    assert "joint_set" not in pl.counts
    gp, T = _strip_planner(joint=True)
    pl = gp.plan(far)
    assert pl.counts["joint_set"] == 2 and pl.counts["predicted_gain"] == 100
    a = 0 if np.allclose(pl.base_T_cam, T[0]) else 1
    assert np.allclose(pl.base_T_cam, T[a]) and "joint set of 2" in pl.why
    assert pl.stop is None
    gp.covered[a * 100:(a + 1) * 100] = True
    pl2 = gp.plan(np.vstack((far, T[a:a + 1, :3, 3])))
    assert np.allclose(pl2.base_T_cam, T[1 - a]) and pl2.counts["predicted_gain"] == 100
    gp, T = _strip_planner(joint=True, max_views=1)
    assert np.allclose(gp.plan(far).base_T_cam, T[2])


def test_gain_planner_says_why_it_chose_no_view():
    """``PlanResult.stop``: "complete" below the gain threshold, "no candidate" when every
    candidate is within the proximity of an earlier recording, "no estimate" without one."""
    gp, T = _strip_planner(joint=True)
    gp.covered[:] = True
    pl = gp.plan(np.array([[5.0, 5, 5]]))
    assert pl.base_T_cam is None and pl.stop == "complete"
    gp.covered[:] = False
    pl = gp.plan(T[:, :3, 3])
    assert pl.base_T_cam is None and pl.stop == "no candidate"
    gp.est = None
    assert gp.plan(np.array([[5.0, 5, 5]])).stop == "no estimate"
