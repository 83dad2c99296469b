"""usplan: RoI, anatomy checks, probe trajectory, URScript, vessel coverage, command (runtime
~2 min: three leg phantoms of different shapes and seeds and four adult-leg bodies, one d435i
sweep each, built once per module)."""

from __future__ import annotations

import re

import numpy as np
import pytest

from conftest import inverted_split

from surfcli.errors import InputError, NoAnswerError


def _cylinder_top(y0, r=0.05, x=(0.0, 0.3), step=0.003):
    xs, th = np.meshgrid(np.arange(*x, step), np.linspace(0.15, np.pi - 0.15, 60))
    return np.stack([xs.ravel(), y0 + r * np.cos(th.ravel()), r + r * np.sin(th.ravel())], 1)


def test_cylinder_pair_split_known_answer():
    from surfcli.rus.roi import find_leg_split

    pts = np.concatenate([_cylinder_top(0.06), _cylinder_top(-0.06)])
    sp = find_leg_split(pts)
    assert abs(abs(sp.u[0]) - 1) < 1e-3  # the legs' axis is x
    v_mid = sp.split_v(sp.slices_u)
    # the split is the midline y = 0 (v = ±y about the centroid at y = 0)
    assert np.all(np.abs(v_mid) < 0.006)


def test_single_cylinder_cannot_be_split():
    from surfcli.rus.roi import find_leg_split

    with pytest.raises(NoAnswerError, match="cannot be separated"):
        find_leg_split(_cylinder_top(0.0, r=0.08))


def test_interpolation_slerp_known_answer():
    from scipy.spatial.transform import Rotation
    from surfcli.rus.probe_trajectory import interpolate_poses

    pos = np.array([[0, 0, 0], [0.1, 0, 0]], float)
    R = Rotation.from_euler("x", [[0], [40]], degrees=True).as_matrix()
    T, s = interpolate_poses(pos, R, 0.025)
    assert len(T) == 5 and np.allclose(s, [0, .025, .05, .075, .1])
    ang = Rotation.from_matrix(T[:, :3, :3]).as_euler("xyz", degrees=True)[:, 0]
    assert np.allclose(ang, [0, 10, 20, 30, 40], atol=1e-6)


def test_urscript_structure():
    from surfcli.robot.urscript import urscript_program

    T = np.tile(np.eye(4), (4, 1, 1))
    T[:, 0, 3] = np.linspace(0, 0.1, 4)
    src = urscript_program(T, T[0], T[-1], 0.14, 5.0, 0.01)
    lines = [ln.strip() for ln in src.strip().splitlines()]
    assert lines[0] == "def usplan():" and lines[-2] == "end" and lines[-1] == "usplan()"
    body = lines[1:-2]
    i_f = next(i for i, ln in enumerate(body) if ln.startswith("force_mode("))
    i_e = body.index("end_force_mode()")
    assert i_f < i_e and sum(ln.startswith("movel(") for ln in body[i_f:i_e]) == 3
    assert "[0, 0, 1, 0, 0, 0]" in body[i_f] and "5.000" in body[i_f]
    for ln in body:  # balanced brackets, poses of six numbers
        assert ln.count("(") == ln.count(")") and ln.count("[") == ln.count("]")
        for p in re.findall(r"p\[([^\]]*)\]", ln):
            assert len(p.split(",")) == 6


def test_plane_hits_known_answer():
    from surfcli.evaluation.vessel_coverage import plane_hits

    T = np.tile(np.eye(4), (3, 1, 1))  # probes at x = 0, 0.1, 0.2 looking down (z = -up)
    T[:, :3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:, 0, 3] = [0.0, 0.1, 0.2]
    T[:, 2, 3] = 0.1
    line = np.array([[-0.05, 0.01, 0.07], [0.15, 0.01, 0.07]])  # 3 cm deep, 1 cm aside
    assert plane_hits(T, [line], 0.04, 0.06, axis=1).tolist() == [True, True, False]
    assert plane_hits(T, [line + [0, 0.03, 0]], 0.04, 0.06, axis=1).tolist() == [False] * 3


def test_band_coverage_known_answer():
    from surfcli.evaluation.vessel_coverage import VesselCoverageConfig, VesselCoverageResult

    r = VesselCoverageResult(hit=np.array([False, True, False, False, True]),
                             normal_error_deg=np.zeros(5), contact_distance_m=np.zeros(5),
                             config=VesselCoverageConfig(),
                             along_m=np.array([0.0, 0.004, 0.012, 0.016, 0.001]))
    assert r.coverage == pytest.approx(0.4)
    assert r.band_coverage == pytest.approx(0.5)  # station 0-1 cm hit, 1-2 cm not
    assert r.summary()["band_coverage"] == pytest.approx(0.5)


def test_no_reconstruction(tmp_path):
    from surfcli.stages.usplan import find_reconstruction
    from surfcli.runs.rundir import RunDir

    run = RunDir(tmp_path / "r")
    run.ensure()
    with pytest.raises(InputError, match="no reconstruction"):
        find_reconstruction(run, None)


# three leg shapes x seeds (kind, seed, params): default, slim and spread, wide and close; and
# the adult-leg bodies (other proportions, flexed and abducted hips, an abdominal apron) whose
# vessels lie off their surface marking
PHANTOMS = {"default-s0": ("leg", 0, dict(thigh_radius=0.085, leg_spread=0.05)),
            "slim-spread-s1": ("leg", 1, dict(thigh_radius=0.07, leg_spread=0.09)),
            "wide-close-s2": ("leg", 2, dict(thigh_radius=0.10, leg_spread=0.02)),
            "adult-stocky": ("adult-leg-stocky", 0, {}),
            "adult-slim": ("adult-leg-slim", 0, {}),
            "adult-flexed": ("adult-leg-flexed", 0, {}),
            "adult-pannus": ("adult-leg-pannus", 0, {})}
SWEEP_ABOVE_M = 0.18  # sweeps 0.18 m above the subject's top: the d435i's minimum range


@pytest.fixture(scope="module", params=list(PHANTOMS))
def leg_recon(request, tmp_path_factory):
    from surfcli.registration.composite import CompositeConfig, compose_capture
    from surfcli.rig.capture import CaptureConfig, record
    from surfcli.rig.registry import build_sim
    from surfcli.rig.sim.phantoms import make_phantom
    from surfcli.rig.trajectory import sweep_poses
    from surfcli.runs.rundir import RunDir

    kind, seed, params = PHANTOMS[request.param]
    scene = make_phantom(kind, seed=seed, **params)
    # the leg phantoms' top is at 0.18 m: their sweeps stay at 0.36 m above the table
    top = max(float(m.vertices[:, 2].max()) for m in scene.meshes if m.role == "subject")
    height = 0.36 if kind == "leg" else top + SWEEP_ABOVE_M
    cfg = CaptureConfig(seed=seed)
    rig, ds = build_sim(cfg, scene=scene)
    run = RunDir(tmp_path_factory.mktemp("usplan") / "run")
    run.ensure()
    record(run, "sweep", rig, sweep_poses((-0.3, 0), (0.35, 0), height, 0.05), cfg, ds)
    cloud = compose_capture(run.capture_dir("sweep"), CompositeConfig(cluster=False)).cloud
    return request.param, scene, cloud, run


@pytest.mark.parametrize("side", ["left", "right"])
def test_leg_phantom_trajectory_meets_targets(leg_recon, side):
    """The must-hold targets against the phantom's ground truth: vessel coverage >= 95 %,
    normal error median <= 3 deg and p95 <= 8 deg, every pose reachable on the UR3e at its
    default placement with the probe and the scene's collision bodies; the plan states the
    band it images and the anatomy it was derived from."""
    from surfcli.evaluation.vessel_coverage import (evaluate_probe_trajectory, scene_skin,
                                                    scene_vessels)
    from surfcli.robot.collision import SceneCollider
    from surfcli.robot.rigfile import default_base_T_scene
    from surfcli.rus.usplan import UsplanConfig, plan_probe_trajectory

    name, scene, cloud, _ = leg_recon
    B = default_base_T_scene("ur3e")
    res = plan_probe_trajectory(cloud.points, UsplanConfig(side=side, step_m=0.005),
                                base_T_cloud=B, scene_collider=SceneCollider.from_scene(
                                    scene, 0.01), base_T_scene=B)
    assert len(res.key_poses_cloud) == 7
    y = res.poses_cloud[:, 1, 3]  # on the chosen leg: the patient's left is +y
    assert np.all(np.sign(y) == (1 if side == "left" else -1)), name
    # proximal end: the path starts at the groin (the trunk lies toward -x) and runs distally;
    # under an abdominal apron it can start only below the apron's edge, ~12 cm distal of
    # the artery's start 2 cm below the mid-inguinal point
    x = res.poses_cloud[:, 0, 3]
    assert x[0] < x[-1] and x[0] < scene.polylines[f"femoral_artery_{side}"][:, 0].min() + 0.15
    assert all(e.vote >= 0 for e in res.evidence), res.evidence
    assert sum(e.vote for e in res.evidence) >= 2, res.evidence
    band = res.summary()["band"]
    assert band["passes"] == 1 and band["width_m"] == pytest.approx(0.04)
    assert res.all_reachable, res.unreachable_summary()
    ev = evaluate_probe_trajectory(res.poses_cloud, *scene_skin(scene),
                                   scene_vessels(scene, side))
    s = ev.summary()
    assert s["vessel_coverage"] >= 0.95, (name, s)
    assert s["normal_error_median_deg"] <= 3.0, (name, s)
    assert s["normal_error_p95_deg"] <= 8.0, (name, s)
    assert s["contact_distance_median_m"] < 0.003, (name, s)


@pytest.fixture
def usplan_cli(cli):
    return cli


def _default_only(leg_recon):
    if leg_recon[0] != "default-s0":
        pytest.skip("command tests run on the default phantom only")


# -- anatomy: proximal/distal direction, side, marking ----------------------------------------

def _tapered_legs(r0, r1, y0, x=(0.0, 0.4), trunk=True, step=0.004):
    """Tops of two cylinders on a table along x (radius r0 -> r1, axes at y = +-y0) and,
    with ``trunk``, a domed slab at x < 0 (the lower trunk), as a camera from above sees
    them."""
    xs, th = np.meshgrid(np.arange(*x, step), np.linspace(0.1, np.pi - 0.1, 70))
    xs, th = xs.ravel(), th.ravel()
    r = r0 + (r1 - r0) * (xs - x[0]) / (x[1] - x[0])
    legs = [np.stack([xs, s * y0 + r * np.cos(th), r + r * np.sin(th)], 1) for s in (1, -1)]
    parts = legs
    if trunk:
        gx, gy = np.meshgrid(np.arange(-0.25, 0.0, step), np.arange(-0.2, 0.2, step))
        gz = 0.15 + 0.03 * np.cos(np.pi * gy / 0.4)
        parts = parts + [np.stack([gx.ravel(), gy.ravel(), gz.ravel()], 1)]
    return np.concatenate(parts)


def test_direction_evidence_agrees_on_a_tapered_pair_with_a_trunk():
    from surfcli.rus.anatomy import check_direction, direction_evidence, marking_line
    from surfcli.rus.roi import find_leg_split

    pts = _tapered_legs(0.08, 0.055, 0.08)
    sp = find_leg_split(pts)
    assert sp.u[0] > 0.99  # the knees toward +x
    ev = {e.name: e for e in direction_evidence(pts, sp)}
    assert ev["trunk"].vote == 1 and ev["taper"].vote == 1 and ev["valley"].vote == 1
    check_direction(list(ev.values()))
    # the marking: from the thigh's axis (y = 0.08) at the crotch toward its medial side
    mk = marking_line(sp.to_body(pts), sp, "left")
    assert mk.lat_mip == pytest.approx(0.08, abs=0.006)
    assert mk.lat(mk.u_at) == pytest.approx(0.08 - 0.9 * 0.055, abs=0.01)


def test_contradicting_evidence_is_an_error_naming_it():
    """Thighs that widen toward the end away from the trunk: the trunk and the taper
    disagree, whichever way the split points."""
    from surfcli.rus.anatomy import check_direction, direction_evidence
    from surfcli.rus.roi import find_leg_split

    pts = _tapered_legs(0.05, 0.09, 0.11)
    ev = direction_evidence(pts, find_leg_split(pts))
    with pytest.raises(NoAnswerError, match="contradicted") as e:
        check_direction(ev)
    assert "trunk" in str(e.value) and "taper" in str(e.value)


def test_direction_needs_two_pieces_of_evidence():
    """Parallel cylinders without a trunk: nothing tells the groin from the knee."""
    from surfcli.rus.anatomy import check_direction, direction_evidence
    from surfcli.rus.roi import find_leg_split

    pts = _tapered_legs(0.06, 0.06, 0.07, trunk=False)
    with pytest.raises(NoAnswerError, match="cannot tell the proximal"):
        check_direction(direction_evidence(pts, find_leg_split(pts)))


def test_inverted_split_is_caught(leg_recon, monkeypatch):
    """A split turned end for end (which puts the plan on the other leg at the knee end) is
    refused by every independent piece of evidence, in the planner too."""
    import surfcli.rus.roi as roi
    from surfcli.rus.anatomy import check_direction, direction_evidence
    from surfcli.rus.usplan import UsplanConfig, plan_probe_trajectory, subject_points

    name, _, cloud, _ = leg_recon
    S = cloud.points[subject_points(cloud.points)]
    sp = roi.find_leg_split(S)
    assert all(e.vote >= 0 for e in direction_evidence(S, sp))
    bad = direction_evidence(S, inverted_split(sp))
    assert {e.name for e in bad if e.vote < 0} >= {"trunk", "taper"}, (name, bad)
    with pytest.raises(NoAnswerError, match="contradicted"):
        check_direction(bad)
    real = roi.find_leg_split
    monkeypatch.setattr(roi, "find_leg_split", lambda p, c=roi.RoiConfig(): inverted_split(real(p, c)))
    with pytest.raises(NoAnswerError, match="trunk says the knees lie toward -u"):
        plan_probe_trajectory(cloud.points, UsplanConfig(side="left"))


def test_split_off_the_midline_or_mirrored_is_caught(leg_recon):
    import dataclasses

    from surfcli.rus.anatomy import check_side
    from surfcli.rus.roi import find_leg_split
    from surfcli.rus.usplan import subject_points

    _default_only(leg_recon)
    S = leg_recon[2].points[subject_points(leg_recon[2].points)]
    sp = find_leg_split(S)
    span = (sp.u_bifurcation + 0.02, sp.u_bifurcation + 0.17)
    assert check_side(sp.to_body(S), sp, "left", span) > 0.04
    # the split line moved 9 cm toward the left: it runs over the left thigh
    off = dataclasses.replace(sp, split_line=sp.split_line + [0.09, 0.0])
    with pytest.raises(NoAnswerError, match="does not run between the thighs"):
        check_side(off.to_body(S), off, "left", span)
    mirrored = dataclasses.replace(sp, v=-sp.v)  # v = u x w: a left-handed frame
    with pytest.raises(NoAnswerError, match="mirrored"):
        check_side(mirrored.to_body(S), mirrored, "left", span)


@pytest.mark.parametrize("side", ["left", "right"])
def test_subject_turned_end_for_end_plans_the_right_leg_and_end(leg_recon, side):
    """The subject lying head and feet swapped on the table (reconstruction and ground truth
    turned 180 deg about the vertical): the plan moves to the other side of the table (the
    patient's left is now -y) and still starts at the groin, now at +x."""
    from surfcli.evaluation.vessel_coverage import (evaluate_probe_trajectory, scene_skin,
                                                    scene_vessels)
    from surfcli.rus.usplan import UsplanConfig, plan_probe_trajectory

    name, scene, cloud, _ = leg_recon
    R = np.diag([-1.0, -1.0, 1.0])
    res = plan_probe_trajectory(cloud.points @ R.T, UsplanConfig(side=side))
    y, x = res.poses_cloud[:, 1, 3], res.poses_cloud[:, 0, 3]
    assert np.all(np.sign(y) == (-1 if side == "left" else 1)), name
    assert x[0] > x[-1], name  # from the groin (now +x) toward the knee
    V, F = scene_skin(scene)
    ev = evaluate_probe_trajectory(res.poses_cloud, V @ R.T, F,
                                   [v @ R.T for v in scene_vessels(scene, side)]).summary()
    assert ev["vessel_coverage"] >= 0.95 and ev["normal_error_median_deg"] <= 3.0, (name, ev)


def test_band_offsets_known_answer():
    from surfcli.rus.usplan import band_offsets

    assert band_offsets(0.04, 0.04, 0.25).tolist() == [0.0]
    assert np.allclose(band_offsets(0.10, 0.04, 0.25), [-0.03, 0.0, 0.03])
    assert np.allclose(band_offsets(0.07, 0.04, 0.25), [-0.015, 0.015])


def test_wider_band_plans_parallel_passes(leg_recon):
    from surfcli.rus.usplan import UsplanConfig, plan_probe_trajectory

    _default_only(leg_recon)
    one = plan_probe_trajectory(leg_recon[2].points, UsplanConfig(side="left"))
    three = plan_probe_trajectory(leg_recon[2].points, UsplanConfig(side="left", band_m=0.10))
    b = three.summary()["band"]
    assert b["passes"] == 3 and b["width_m"] == pytest.approx(0.10)
    assert len(three.key_poses_cloud) == 21
    # the passes lie 3 cm apart across the leg, the middle one on the single pass
    k = three.key_poses_cloud[:, :3, 3]
    assert np.allclose(k[7:14][::-1, :2], one.key_poses_cloud[:, :2, 3], atol=1e-3)
    assert np.abs(np.abs(k[:7, 1] - k[7:14][::-1, 1]) - 0.03).max() < 0.006


def test_command_writes_plan(leg_recon, usplan_cli, tmp_path):
    from surfcli.rig.sim.scene import save_scene
    from surfcli.runs.clouds import write_cloud
    from surfcli.runs.jsonio import read_json

    _default_only(leg_recon)
    _, scene, cloud, run = leg_recon
    write_cloud(run.root / "register" / "sweep" / "composite.ply", cloud)
    save_scene(scene, tmp_path / "scene")
    r = usplan_cli("usplan", run.root, "--side", "left", "--step-mm", "10",
                   "--scene", tmp_path / "scene", "--json")
    assert r.code == 0, r
    out = run.root / "usplan"
    for f in ("roi.ply", "trajectory.json", "program.script", "usplan.png",
              "evaluation.json"):
        assert (out / f).is_file(), f
    body = read_json(out / "trajectory.json", "usplan", 1)
    assert body["subject"] == "localize"
    assert len(body["poses"]) >= 7 and all(p["reachable"] for p in body["poses"])
    assert body["evaluation"]["vessel_coverage"] >= 0.9
    assert "force_mode(" in (out / "program.script").read_text()


def test_command_scene_without_vessels_plans_and_skips_coverage(leg_recon, usplan_cli,
                                                                tmp_path):
    """A user's own scene without femoral polylines: the plan is written (exit 0), only the
    vessel coverage is skipped, with a note; the normal accuracy is still measured."""
    import dataclasses

    from surfcli.rig.sim.scene import save_scene
    from surfcli.runs.clouds import write_cloud
    from surfcli.runs.jsonio import read_json

    _default_only(leg_recon)
    _, scene, cloud, _ = leg_recon
    bare = dataclasses.replace(scene, polylines={k: v for k, v in scene.polylines.items()
                                                 if not k.startswith("femoral_")})
    save_scene(bare, tmp_path / "scene")
    write_cloud(tmp_path / "c.ply", cloud)
    r = usplan_cli("usplan", tmp_path / "r", "--input", tmp_path / "c.ply", "--scene",
                   tmp_path / "scene", "--no-figure", "--json")
    assert r.code == 0, r
    assert "vessel coverage not evaluated" in " ".join(r.err.split())
    body = read_json(tmp_path / "r" / "usplan" / "trajectory.json", "usplan", 1)
    ev = body["evaluation"]
    assert ev["vessel_coverage"] is None and "no femoral vessel" in ev["note"]
    assert ev["normal_error_median_deg"] <= 3.0
    assert body["summary"]["band"]["width_m"] == pytest.approx(0.04)


def test_command_no_reconstruction(usplan_cli, tmp_path):
    from surfcli.runs.rundir import RunDir

    RunDir(tmp_path / "r").ensure()
    r = usplan_cli("usplan", tmp_path / "r")
    assert r.code == 2 and "no reconstruction" in r.err and len(r.err.strip().splitlines()) <= 2


def test_command_legs_not_separable(usplan_cli, tmp_path):
    from surfcli.runs.clouds import Cloud, write_cloud

    gx, gy = np.meshgrid(np.arange(-0.1, 0.4, 0.005), np.arange(-0.2, 0.2, 0.005))
    table = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1)
    pts = np.concatenate([table, _cylinder_top(0.0, r=0.08)])  # one thigh on a table
    write_cloud(tmp_path / "one.ply", Cloud(pts))
    r = usplan_cli("usplan", tmp_path / "r", "--input", tmp_path / "one.ply", "--no-figure")
    assert r.code == 1 and "cannot be separated" in r.err
    assert not (tmp_path / "r" / "usplan" / "trajectory.json").exists()


def test_command_side_out_of_reach(leg_recon, usplan_cli, tmp_path):
    from surfcli.runs.clouds import Cloud, write_cloud

    _default_only(leg_recon)
    cloud = leg_recon[2]
    far = Cloud(cloud.points + [1.5, 0.0, 0.0], cloud.colors)  # 1.5 m beyond the UR3e
    write_cloud(tmp_path / "far.ply", far)
    r = usplan_cli("usplan", tmp_path / "r", "--input", tmp_path / "far.ply", "--no-figure")
    assert r.code == 1 and "unreachable" in r.err
    assert not (tmp_path / "r" / "usplan" / "trajectory.json").exists()


def test_command_malformed_cloud(usplan_cli, tmp_path):
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 5\ngarbage")
    r = usplan_cli("usplan", tmp_path / "r", "--input", tmp_path / "bad.ply")
    assert r.code == 2, r


def test_command_malformed_scene(leg_recon, usplan_cli, tmp_path):
    from surfcli.runs.clouds import write_cloud

    _default_only(leg_recon)
    write_cloud(tmp_path / "c.ply", leg_recon[2])
    (tmp_path / "scene").mkdir()
    (tmp_path / "scene" / "scene.json").write_text("{not json")
    r = usplan_cli("usplan", tmp_path / "r", "--input", tmp_path / "c.ply",
                   "--scene", tmp_path / "scene")
    assert r.code == 2, r


def test_bad_options(usplan_cli, tmp_path):
    r = usplan_cli("usplan", tmp_path / "r", "--points", "1")
    assert r.code == 2 and "--points" in r.err
