"""Adult-sized bodies: the adult-leg phantom's shape and placement, the clinical region of the
sweep, reachable segments, and ``plan-placement`` (a proposal that reaches, exit 1 naming the
nearest placement when none does), plus localize's results mapped to the scene frame."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from surfcli.errors import InputError, NoAnswerError, UnreachableError
from surfcli.geometry.transforms import make_pose
from surfcli.rig.sim.phantoms import make_phantom
from surfcli.rus.localize_frame import ends_in_scene, hull_in_scene, to_scene
from surfcli.rus.optimize import SweepTask
from surfcli.rus.sweep_extent import RegionConfig, choose_extent, clinical_region
from surfcli.rus.sweep_segments import plan_task_sweep, segment_bounds

VOXEL = 0.008  # coarse meshing keeps these tests fast


@pytest.fixture(scope="module")
def adult():
    """The adult-leg phantom, 0.65 m pelvis to knee, centred and shifted."""
    return {dx: make_phantom("adult-leg", 0, leg_length=0.65, voxel=VOXEL, offset_x_m=dx)
            for dx in (0.0, 0.15)}


def skin(scene):
    return next(m for m in scene.meshes if m.role == "subject")


def top_points(scene, spacing=0.005):
    """The skin as a camera from above sees it: the highest skin point per (x, y) cell."""
    v = skin(scene).vertices
    v = v[v[:, 2] > 0.01]
    key = np.floor(v[:, :2] / spacing).astype(np.int64)
    order = np.lexsort((-v[:, 2], key[:, 1], key[:, 0]))
    k = key[order]
    first = np.ones(len(k), bool)
    first[1:] = np.any(k[1:] != k[:-1], axis=1)
    return v[order][first]


# -- the phantom -----------------------------------------------------------------------------

def test_adult_leg_length_and_offset_are_the_ones_asked_for(adult):
    a, b = skin(adult[0.0]).vertices, skin(adult[0.15]).vertices
    length = a[:, 0].max() - a[:, 0].min()
    assert length == pytest.approx(0.30 + 0.65, abs=2 * VOXEL)   # torso + pelvis-to-knee
    assert a[:, 0].min() + a[:, 0].max() == pytest.approx(0.0, abs=2 * VOXEL)   # centred
    # the same body 0.15 m further along: every bound moves by the offset
    assert b.min(0) - a.min(0) == pytest.approx([0.15, 0, 0], abs=1e-9)
    width = a[:, 1].max() - a[:, 1].min()
    assert width == pytest.approx(0.44, abs=2 * VOXEL)            # wider than leg's 0.36


def test_adult_leg_vessels_lie_at_their_depth_under_the_skin(adult):
    from scipy.spatial import cKDTree

    sc = adult[0.15]
    tree = cKDTree(skin(sc).vertices)
    for side in ("left", "right"):
        d, _ = tree.query(sc.polylines[f"femoral_artery_{side}"])
        assert 0.012 < d.min() and d.max() < 0.034   # 2-3 cm deep, mesh vertices ~8 mm apart
        assert np.all(np.sign(sc.polylines[f"femoral_artery_{side}"][:, 1])
                      == (1 if side == "left" else -1))
    assert sc.generator["ground_truth"]["pubis_x_m"] == pytest.approx(-0.175 + 0.15)


def test_adult_leg_refuses_impossible_shapes():
    with pytest.raises(InputError, match="leg-length"):
        make_phantom("adult-leg", 0, leg_length=2.0)
    with pytest.raises(InputError, match="knee-radius"):
        make_phantom("adult-leg", 0, knee_radius=0.1, thigh_radius=0.08)
    with pytest.raises(InputError, match="takes no parameter"):
        make_phantom("adult-leg", 0, torso_size=0.4)


# -- the clinical region ---------------------------------------------------------------------

def test_clinical_region_spans_inguinal_fold_to_mid_thigh(adult):
    sc = adult[0.15]
    pts = top_points(sc)
    x0, x1 = pts[:, 0].min(), pts[:, 0].max()
    start, end = np.array([x0, 0.0, 0.19]), np.array([x1, 0.0, 0.19])
    cfg = RegionConfig()
    r = clinical_region(pts, start, end, cfg)
    pubis = sc.generator["ground_truth"]["pubis_x_m"]
    # the crotch is found from the cloud near the pubis (the thighs part just below it)
    assert r.crotch[0] == pytest.approx(pubis, abs=0.06)
    assert r.start[0] == pytest.approx(r.crotch[0] - cfg.fold_cranial_m - cfg.margin_m,
                                       abs=1e-9)
    half = 0.5 * (r.legs_end[0] - r.crotch[0])
    assert r.end[0] == pytest.approx(r.crotch[0] + max(cfg.min_distal_m, half) + cfg.margin_m,
                                     abs=1e-9)
    # the region holds the inguinal fold's medial end and the femoral vessels' first 15 cm
    fold = sc.polylines["inguinal_fold_left"]
    assert r.start[0] < fold[:, 0].min() and r.end[0] > fold[-1, 0] + 0.15
    assert r.length_m < 0.7 * r.subject_length_m


def test_clinical_region_refuses_a_split_turned_end_for_end(adult, monkeypatch):
    """The same top view with the leg split turned end for end (the region would lie at the
    knee end): the direction's evidence contradicts it and there is no clinical region, so
    the sweep falls back to the whole subject (stages.region)."""
    import surfcli.rus.roi as roi
    from surfcli.errors import NoAnswerError

    from conftest import inverted_split

    pts = top_points(adult[0.15])
    start = np.array([pts[:, 0].min(), 0.0, 0.19])
    end = np.array([pts[:, 0].max(), 0.0, 0.19])
    real = roi.find_leg_split
    turned = lambda p, c=roi.RoiConfig(): inverted_split(real(p, c))  # noqa: E731

    monkeypatch.setattr(roi, "find_leg_split", turned)
    with pytest.raises(NoAnswerError, match="contradicted"):
        clinical_region(pts, start, end, RegionConfig())


def test_segment_bounds_overlap():
    assert segment_bounds(1.0, 1, 0.1) == [(0.0, 1.0)]
    b = segment_bounds(1.0, 2, 0.1)
    assert b[0] == pytest.approx((0.0, 0.55)) and b[1] == pytest.approx((0.45, 1.0))


def _task(start, end, **kw):
    return SweepTask(start_xy=start, end_xy=end, z_ref_m=0.2, step_m=0.05,
                     height_range_m=(0.18, 0.36), **kw)


def test_segmented_plan_clips_each_segment_and_repeats_the_overlap():
    t = _task((0.0, 0.0), (1.0, 0.0), segments=((0.0, 0.55, 0.30), (0.45, 1.0, 0.22)))
    plan = plan_task_sweep([0.34, 0, 0, 0, 0], t, t.height_range_m)
    x = plan.scene_T_cam[:, 0, 3]
    assert len(x) == 21 + 3          # 21 poses, the three at 0.45, 0.50, 0.55 twice
    near = x <= 0.55 + 1e-9
    far = x >= 0.45 - 1e-9
    h = plan.heights_m
    # plan order runs from the end (x = 1) to the start; each segment at its own cap
    assert np.allclose(h[:12], 0.22) and np.allclose(h[12:], 0.30)   # 12 poses each
    assert far[:12].all() and near[12:].all()
    assert np.allclose(plan.scene_T_cam[:, 2, 3], 0.2 + h)
    one = plan_task_sweep([0.34, 0, 0, 0, 0], replace(t, segments=None), t.height_range_m)
    assert len(one.s) == 21 and np.allclose(one.heights_m, 0.34)


class FakeReacher:
    """Reaches a camera pose when its height above the table is below 0.6 - 0.5 |x| and
    |x| <= x_max (a cone-shaped reach with a known answer)."""

    robot = "fake"

    def __init__(self, x_max=0.45):
        self.x_max = x_max

    def check(self, scene_T_cam):
        p = scene_T_cam[:, :3, 3]
        ok = (np.abs(p[:, 0]) <= self.x_max) & (p[:, 2] <= 0.6 - 0.5 * np.abs(p[:, 0]) + 1e-9)
        return bool(ok.all()), "ok" if ok.all() else f"{int((~ok).sum())} poses"


def test_auto_extent_keeps_a_reachable_subject_and_cuts_a_long_one():
    reacher = FakeReacher()
    short = _task((-0.3, 0.0), (0.3, 0.0))
    c = choose_extent(short, reacher, 0.177, "auto", lambda: pytest.fail("region asked"))
    assert c.extent == "subject" and c.task.start_xy == short.start_xy
    # at |x| = 0.3 the cone allows 0.45 - 0.2 = 0.25 m above the subject's top
    assert c.task.height_range_m == pytest.approx((0.18, 0.25))
    long = _task((-0.6, 0.0), (0.6, 0.0))
    region = ((np.array([-0.2, 0, 0.2]), np.array([0.2, 0, 0.2])))
    c = choose_extent(long, reacher, 0.177, "auto", lambda: (None, region))
    assert c.extent == "region" and c.task.segments is None
    assert math.dist(c.task.start_xy, c.task.end_xy) == pytest.approx(0.4)
    assert c.summary()["segments"] == 1
    with pytest.raises(UnreachableError):
        choose_extent(long, reacher, 0.177, "subject", lambda: (None, region))


def test_region_with_a_narrow_reachable_range_is_split_into_segments():
    # one sweep to x = 0.37 reaches only 0.18-0.21 m above the top (its far end caps it);
    # in segments the one nearer the base reaches higher
    reacher = FakeReacher(x_max=0.45)
    region = (np.array([-0.05, 0, 0.2]), np.array([0.37, 0, 0.2]))
    c = choose_extent(_task((-0.6, 0.0), (0.6, 0.0)), reacher, 0.177, "region",
                      lambda: (None, region))
    assert c.task.segments is not None and len(c.task.segments) >= 2
    caps = [h for _, _, h in c.task.segments]
    assert caps[0] > caps[-1] and caps[-1] == pytest.approx(0.21)
    plan = plan_task_sweep([0.36, 0, 0, 0, 0], c.task, c.task.height_range_m)
    assert reacher.check(plan.scene_T_cam)[0]   # every pose of every segment reachable
    assert plan.heights_m.max() == pytest.approx(caps[0])
    # a far end unreachable even at the lowest height: segments cannot help from this base
    with pytest.raises(UnreachableError, match="plan-placement"):
        choose_extent(_task((-0.6, 0.0), (0.6, 0.0)), FakeReacher(x_max=0.3), 0.177,
                      "region", lambda: (None, region))


# -- localize's results in the scene frame ---------------------------------------------------

def test_localize_results_map_by_the_capture_placement():
    scene_T_base = make_pose(np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]), (0.1, -0.3, 0.3))
    base_T_scene = np.linalg.inv(scene_T_base)
    s, e = ends_in_scene([0.3, 0.1, -0.1], [0.5, -0.2, -0.1], base_T_scene)
    assert s == pytest.approx([0.1 - 0.1, -0.3 + 0.3, 0.2])
    assert e == pytest.approx([0.1 + 0.2, -0.3 + 0.5, 0.2])
    h = hull_in_scene([[0, 0], [1, 0], [0, 1]], -0.1, base_T_scene)
    assert h == pytest.approx(to_scene(np.array([[0, 0, -0.1], [1, 0, -0.1], [0, 1, -0.1]]),
                                       base_T_scene)[:, :2])
    assert hull_in_scene([[0, 0]], 0.0, base_T_scene) is None


# -- plan-placement --------------------------------------------------------------------------

def _localized_run(tmp_path, scene):
    """A run directory with a localize result (base = scene frame) of ``scene``'s skin."""
    from surfcli.runs.clouds import Cloud, write_cloud
    from surfcli.runs.jsonio import write_json
    from surfcli.runs.rundir import RunDir
    from surfcli.rus.sweep_endpoints import sweep_endpoints

    run = RunDir(tmp_path / "run")
    run.ensure()
    pts = top_points(scene)
    ep = sweep_endpoints(pts[:, :2])
    z = float(pts[:, 2].max())
    body = {"source": {"kind": "file", "path": "synthetic"}, "frame": "base",
            "start": [*ep.start, z], "end": [*ep.end, z], "hull": ep.hull.tolist(),
            "sweep_length_m": ep.length}
    write_json(run.path("localize/localize.json"), "localize", 1, body)
    write_cloud(run.path("localize/subject.ply"), Cloud(pts))
    return run


def test_plan_placement_moves_the_base_to_a_shifted_subject(tmp_path, adult):
    from surfcli.robot.rigfile import load_rig_file
    from surfcli.stages import placement

    run = _localized_run(tmp_path, adult[0.15])
    cfg = placement.Config(grid_m=0.1, along_m=0.3, across_m=0.0)
    res = placement.run(run, cfg)
    body = json.loads(run.path(placement.PLACEMENT_JSON).read_text())
    assert body["status"] in ("move the robot", "current placement reaches")
    rig = load_rig_file(res.output)
    x, y = np.linalg.inv(rig.base_T_scene)[:2, 3]
    region = body["start"][0], body["end"][0]
    # the proposal stands beside the region, and it does reach it (re-checked here)
    assert region[0] - 0.1 <= x <= region[1] + 0.1 and y == pytest.approx(-0.30)
    assert res.body["proposal"]["reaches"]
    from surfcli.rus.optimize import Reacher

    lo = body["height_range_m"][0]
    t = _task(tuple(body["start"][:2]), tuple(body["end"][:2]))
    t = replace(t, z_ref_m=max(body["start"][2], body["end"][2]), step_m=cfg.step_m)
    reacher = Reacher("ur3e", None, res.output)
    for h in (lo, lo + cfg.min_span_m):
        assert reacher.check(plan_task_sweep([h, 0, 0, 0, 0], t, (lo, 0.5)).scene_T_cam)[0]


def test_plan_placement_without_a_reaching_base_names_the_nearest(tmp_path, adult):
    from surfcli.stages import placement

    run = _localized_run(tmp_path, adult[0.15])
    # the whole 0.95 m subject from a base that may not move: nothing reaches
    cfg = placement.Config(extent="subject", grid_m=0.1, along_m=0.1, across_m=0.0)
    run.path(placement.PLACEMENT_RIG).parent.mkdir(parents=True, exist_ok=True)
    run.path(placement.PLACEMENT_RIG).write_text("{}")   # an earlier proposal
    with pytest.raises(NoAnswerError, match=r"nearest: base at x = .*reaches \d+ %"):
        placement.run(run, cfg)
    body = json.loads(run.path(placement.PLACEMENT_JSON).read_text())
    assert body["status"] == "unreachable" and not run.path(placement.PLACEMENT_RIG).exists()
    assert 0 < body["nearest"]["reached_at_lowest"] < 1


def test_plan_placement_bad_input(tmp_path):
    from surfcli.runs.rundir import RunDir
    from surfcli.stages import placement

    run = RunDir(tmp_path / "empty")
    run.ensure()
    with pytest.raises(InputError, match="no localize output"):
        placement.run(run, placement.Config())
    with pytest.raises(InputError, match="extent"):
        placement.run(run, placement.Config(extent="everything"))
    with pytest.raises(InputError, match="free mount"):
        placement.run(run, placement.Config(robot="free"))


def test_the_arms_reach_is_the_binding_constraint(tmp_path, adult):
    """The whole 0.95 m body shifted 0.15 m: out of the UR3e's reach from every base near
    its own (previous test), within the UR5e's (0.85 m reach) from some base."""
    from surfcli.stages import placement

    run = _localized_run(tmp_path, adult[0.15])
    res = placement.run(run, placement.Config(robot="ur5e", extent="subject", grid_m=0.1,
                                              along_m=0.2, across_m=0.0))
    assert res.body["proposal"]["reaches"] and res.body["robot"] == "ur5e"
    # the body's far end (x = +0.62) is past the default base's reach: one grid step (0.1 m)
    # toward the shift, beside the table as before, reaches up to 0.35 of the 0.36 m range
    p = res.body["proposal"]
    assert res.body["status"] == "move the robot"
    assert p["base_xy"] == pytest.approx([0.1, -0.5]) and p["move_m"] == pytest.approx(0.1)
    assert p["height_max_m"] == pytest.approx(0.35)


def test_ur5e_default_placement_reaches_a_centred_adult_over_the_whole_range(tmp_path, adult):
    """The centred 0.95 m adult body: its ends lie 0.47 m either side of the base, past the
    UR3e's 0.5 m reach from 0.30 m beside the table (nearest reaches 92 % of the poses), and
    within the UR5e's 0.85 m from 0.50 m beside it, at every height of 0.18-0.36 m."""
    from surfcli.stages import placement

    run = _localized_run(tmp_path, adult[0.0])
    cfg = dict(extent="subject", grid_m=0.1, along_m=0.1, across_m=0.0)
    res = placement.run(run, placement.Config(robot="ur5e", **cfg))
    p = res.body["proposal"]
    assert res.body["status"] == "current placement reaches" and p["move_m"] == 0.0
    assert p["base_xy"] == pytest.approx([0.0, -0.5])
    assert p["reached_at_lowest"] == 1.0 and p["height_max_m"] == pytest.approx(0.36)
    with pytest.raises(NoAnswerError, match=r"no placement of the ur3e .*nearest: base at "
                                            r"x = [+-]0\.\d\d, y = -0\.30 m .*reaches 9\d %"):
        placement.run(run, placement.Config(robot="ur3e", **cfg))
    # the clinical region (inguinal fold to mid-thigh) of the same body fits both arms
    for robot, y in (("ur3e", -0.3), ("ur5e", -0.5)):
        res = placement.run(run, placement.Config(robot=robot, **(cfg | {"extent": "region"})))
        assert res.body["status"] == "current placement reaches"
        assert res.body["proposal"]["base_xy"] == pytest.approx([0.0, y])
        assert res.body["proposal"]["height_max_m"] == pytest.approx(0.36)


@pytest.mark.parametrize("robot", ["ur3e", "ur5e"])
def test_rus_scan_plans_the_probe_for_the_arm_it_places(tmp_path, robot):
    """``scan --job rus --robot R``: placement, optimize and usplan all use R, so usplan
    accepts the placement's rig file (it refuses a rig of another robot)."""
    from surfcli.jobs.plans import ScanOptions, build_steps

    steps = {s.name: s for s in build_steps(ScanOptions(job="rus", robot=robot,
                                                        scene=str(tmp_path)))}
    assert steps["placement"].config["robot"] == robot
    assert steps["optimize"].config["optimize"]["robot"] == robot
    cfg = steps["usplan"].build(tmp_path)
    assert cfg.usplan.robot == robot and cfg.placement.endswith("placement/rig.json")
    # a free mount has no placement: the probe is planned for the default arm
    free = {s.name: s for s in build_steps(ScanOptions(job="rus", robot="free",
                                                       scene=str(tmp_path)))}
    assert "placement" not in free
    assert free["usplan"].build(tmp_path).usplan.robot == "ur3e"


def test_plan_placements_record_times_its_checks(tmp_path, adult, monkeypatch):
    """run.json's seconds for plan-placement include the candidates' checks (they are the
    step's work), not only the writing: each check made to take 50 ms shows."""
    import time

    from surfcli.stages import placement

    run = _localized_run(tmp_path, adult[0.15])
    check, calls = placement.check_placement, []

    def slow(*a, **k):
        calls.append(1)
        time.sleep(0.05)
        return check(*a, **k)

    monkeypatch.setattr(placement, "check_placement", slow)
    placement.run(run, placement.Config(grid_m=0.1, along_m=0.3, across_m=0.0))
    rec = [c for c in run.read_manifest()["commands"] if c["command"] == "plan-placement"][-1]
    assert len(calls) >= 3 and rec["seconds"] >= 0.05 * len(calls)
