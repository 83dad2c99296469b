"""The twin optimiser (rus/twin.py): the subject model from a recorded sweep, its budget of
robot sweeps, and its settings' checks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from surfcli.errors import InputError


def _recorded_cylinder_sweep(tmp_path, radius: float):
    """A cylinder phantom of ``radius`` and one simulated sweep at 0.27 m over it, with every
    frame's back-projected points (what the rig recorded)."""
    from surfcli.rig.sim.phantoms import make_phantom, write_phantom
    from surfcli.rus.optimize import SweepTask, evaluate_agent

    scene = make_phantom("cylinder", seed=0, radius=radius, length=0.3)
    d = write_phantom(scene, tmp_path / "cyl") or tmp_path / "cyl"
    hull = ((-0.16, -radius - 0.01), (0.16, -radius - 0.01), (0.16, radius + 0.01),
            (-0.16, radius + 0.01))
    task = SweepTask(start_xy=(-0.14, 0.0), end_xy=(0.14, 0.0), z_ref_m=2 * radius,
                     step_m=0.04, height_range_m=(0.18, 0.36), scene_dir=str(d),
                     crop_hull_xy=hull, crop_margin_m=0.10)
    res = evaluate_agent(task, np.array([0.27, 0, 0, 0, 0]), 1, keep_frames=True)
    assert res["status"] == "ok"
    return task, res


@pytest.mark.parametrize("radius", [0.045, 0.08])
def test_model_from_a_recorded_cylinder_sweep_has_its_radius(tmp_path, radius):
    """Ellipses standing on the fitted table plane, fitted to one sweep's subject cluster
    (the top and the flanks it saw), give the cylinder's radius as both semi-axes within
    2 mm, its axis within 3 mm of y = 0, the table plane at z = 0 within 2 mm, and a mesh
    whose vertices lie within 3 mm of the true surface."""
    from surfcli.rus.twin import TwinConfig, build_model

    task, res = _recorded_cylinder_sweep(tmp_path, radius)
    frames = res["frame_points"]
    allp = np.concatenate([p for p, _ in frames])
    allc = np.concatenate([c for _, c in frames])
    m = build_model(res["subject_points"], res["subject_colors"], allp, allc,
                    task.crop_hull_xy, task.start_xy, task.end_xy, TwinConfig())
    comps = [c for s in m.sections for c in s]
    assert len(comps) == len(m.sections)  # one body per slice
    v0, a, b = np.array(comps).T
    assert abs(np.median(a) - radius) < 0.002 and abs(np.median(b) - radius) < 0.002
    assert np.all(np.abs(v0) < 0.003)
    assert abs(m.plane[0]) < 0.002 and np.all(np.abs(m.plane[1:]) < 0.01)
    # the mesh: distance of each vertex above the table to the true cylinder's surface
    up = m.vertices[:, 2] > 0.005
    r = np.hypot(m.vertices[up, 1], m.vertices[up, 2] - radius)
    inside = np.abs(m.vertices[up, 0]) < 0.14
    assert np.percentile(np.abs(r[inside] - radius), 95) < 0.003
    # the calibration's statistics: samples on the true surface with 1 mm of depth noise
    from surfcli.rus.twin import surface_samples

    rng = np.random.default_rng(0)
    th = rng.uniform(-1.2, 1.2, 5000)
    x = rng.uniform(-0.1, 0.1, 5000)
    rr = radius + rng.normal(0, 0.001, 5000)
    pts = np.c_[x, rr * np.sin(th), radius + rr * np.cos(th)]
    n, spread = surface_samples(m, pts)
    assert n == 5000 and spread == pytest.approx(0.001, abs=0.0003)
    # a model scene the scene format loads back
    from surfcli.rig.sim.scene import load_scene, save_scene
    from surfcli.rus.twin import model_scene

    sc = load_scene(save_scene(model_scene(m), tmp_path / "twin"))
    assert [mm.role for mm in sc.meshes] == ["table", "subject"]


def test_valley_split_finds_two_touching_bodies():
    """Two 8 cm-wide humps touching at a 2 cm-deep valley are two components; one hump is
    one."""
    from surfcli.rus.twin import _split_valleys

    v = np.linspace(-0.16, 0.16, 400)
    h = np.maximum(0.06 * np.sqrt(np.clip(1 - ((np.abs(v) - 0.08) / 0.08) ** 2, 0, 1)), 0.0)
    parts = _split_valleys(v, h, 0.015)
    assert len(parts) == 2 and abs(parts[0][0].max()) < 0.01
    one = _split_valleys(v, 0.06 * np.sqrt(np.clip(1 - (v / 0.16) ** 2, 0, 1)), 0.015)
    assert len(one) == 1


def test_twin_optimiser_spends_its_budget_only(cli, tmp_path):
    """`optimize --optimizer twin` sweeps the robot exactly its budget (<= 10: the model's
    sweep plus the confirmations), runs the search on the model (agents x epochs
    evaluations, no robot sweep), keeps one of the swept trajectories, writes the model
    scene and records the twin block; the top-view source spends every sweep confirming."""
    from conftest import make_cylinder_run

    scene, run = make_cylinder_run(tmp_path, localize=True)
    args = ("optimize", run, "--scene", scene, "--optimizer", "twin", "--robot", "free",
            "--step", "0.1", "--resweeps", "0", "--workers", "1", "--twin-agents", "3",
            "--twin-epochs", "2")
    r = cli(*args, "--twin-budget", "4", "--json")
    assert r.code == 0, r.err
    body = json.loads((run / "optimize" / "optimize.json").read_text())
    body = body.get("body", body)
    assert body["sweeps"] == 4 and body["twin"]["robot_sweeps"] == 4
    assert body["twin"]["search"]["evaluations"] == 6
    assert body["config"]["twin"]["budget"] == 4
    rows = (run / "optimize" / "history.csv").read_text().strip().splitlines()[1:]
    assert len(rows) == 4
    assert rows[0].split(",")[4] == f"{sum(body['height_range_m']) / 2}"  # the model sweep
    cands = body["twin"]["candidates"]
    assert sum(c["real_sweeps"] for c in cands) == 3
    assert body["best"]["selected_by"] == "gp_mean"
    assert body["twin"]["model"]["half_width_m_median"] == pytest.approx(0.055, abs=0.003)
    assert (run / "optimize" / "twin" / "scene.json").is_file()
    r = cli(*args, "--twin-budget", "2", "--twin-source", "top")
    assert r.code == 0, r.err
    body = json.loads((run / "optimize" / "optimize.json").read_text())
    body = body.get("body", body)
    assert body["sweeps"] == 2 and body["twin"]["model"]["source"] == "top"
    assert all(c["real_sweeps"] >= 1 for c in body["twin"]["candidates"][:2])


@pytest.mark.parametrize("bad", [["--twin-budget", "11"], ["--twin-budget", "1"],
                                 ["--twin-agents", "1"], ["--twin-epochs", "0"],
                                 ["--twin-source", "mesh"]])
def test_bad_twin_settings_exit_2(cli, tmp_path, bad):
    r = cli("optimize", tmp_path / "none", "--scene", tmp_path, "--optimizer", "twin", *bad)
    assert r.code == 2, r
    assert "Traceback" not in r.err and "rror" in r.err


def test_twin_config_checks():
    from surfcli.rus.twin import TwinConfig

    assert TwinConfig().budget == 10
    TwinConfig(budget=1, source="top")
    for kw in ({"calibrate": True, "source": "top"}, {"budget": 11}, {"budget": 1}, {"agents": 1}, {"grid_m": 0.0},
               {"min_distance": 1.0}, {"source": "mesh"}, {"candidates": 0}):
        with pytest.raises(InputError):
            TwinConfig(**kw)


def test_manifest_refuses_a_bad_twin_budget(tmp_path):
    from surfcli.jobs.batch import read_manifest

    m = tmp_path / "m.csv"
    m.write_text("id,job,phantom,seed,optimize.optimizer,optimize.twin.budget\n"
                 "a,study-optimize,cylinder,0,twin,12\n")
    with pytest.raises(InputError):
        read_manifest(m)


def test_table_plane_under_flank_points():
    """A table at z = 0.01 + 0.02 x with 1 mm noise, mixed with as many points of a
    subject's flank above it, gives the table's plane within 1 mm / 0.5 %."""
    from surfcli.rus.twin import fit_table_plane

    rng = np.random.default_rng(1)
    xy = rng.uniform(-0.3, 0.3, (2000, 2))
    table = np.c_[xy, 0.01 + 0.02 * xy[:, 0] + rng.normal(0, 0.001, 2000)]
    fl = rng.uniform(-0.3, 0.3, (2000, 2))
    flank = np.c_[fl, rng.uniform(0.02, 0.15, 2000)]
    c = fit_table_plane(np.concatenate([table, flank]))
    assert abs(c[0] - 0.01) < 0.001 and abs(c[1] - 0.02) < 0.005 and abs(c[2]) < 0.005
