"""rus/gain.py: the optimised sweep's gain over the best constant height, with an interval,
and the recommendation it leads to (known answers on synthetic score landscapes: the sweep
is faked at ``rus.optimize.evaluate_agent``, the seam every simulated agent goes through)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from surfcli.rus.gain import (GainConfig, constant_candidates, convergence_check,
                              honest_gain, paired_gain, t_interval, welch_interval)


def test_t_interval_known_answer():
    # mean 2, sd 1 (ddof 1), n 4: half-width t(0.975, 3) * 1 / 2 = 3.182446 / 2
    r = t_interval([1.0, 2.0, 3.0, 2.0 + 0.0] + [float("nan")], 0.95)
    x = np.array([1.0, 2.0, 3.0, 2.0])
    h = 3.182446305284263 * x.std(ddof=1) / 2
    assert r.n == 4 and r.mean == pytest.approx(2.0)
    assert (r.lo, r.hi) == pytest.approx((2 - h, 2 + h))
    one = t_interval([0.5])
    assert one.n == 1 and np.isnan(one.lo)


def test_paired_gain_removes_shared_noise():
    rng = np.random.default_rng(0)
    shared = rng.normal(0, 0.05, 8)  # the same seed's noise in both sweeps
    a, b = 0.5 + 0.01 + shared, 0.5 + shared + rng.normal(0, 0.001, 8)
    g = paired_gain(a, b)
    assert g.lo > 0 and g.mean == pytest.approx(0.01, abs=0.002)
    # unpaired, the same numbers cannot tell the 0.01 from zero
    assert welch_interval(a, b).includes_zero
    with pytest.raises(ValueError):
        paired_gain([1, 2], [1, 2, 3])


def test_convergence_check_moved_and_flat():
    rows = [{"round": e, "status": "ok", "score": s}
            for e, ss in ((0, [0.40, 0.41, 0.39, 0.40]), (1, [0.5, 0.5]),
                          (2, [0.50, 0.51, 0.49, 0.50])) for s in ss]
    c = convergence_check(rows)
    assert c["moved"] is True and c["last_minus_first"]["mean"] == pytest.approx(0.10)
    flat = [{**r, "score": 0.4 + 0.01 * (i % 3)} for i, r in enumerate(rows)]
    assert convergence_check(flat)["moved"] is False
    assert convergence_check(rows[:4]) is None


def test_constant_candidates_reuse_the_history():
    rows = [{"status": "ok", "score": 0.3, "a0": 0.2, "a1": 0, "a2": 0, "a3": 0, "a4": 0},
            {"status": "ok", "score": 0.9, "a0": 0.25, "a1": 0.1, "a2": 0, "a3": 0, "a4": 0}]
    todo, seen = constant_candidates(rows, 0.2, (0.18, 0.36), 2)
    assert seen == {0.2: [0.3]}  # the non-constant row is no candidate
    assert todo == [0.225, 0.315]  # the mean height 0.2 was swept already


def _fake_sweep(landscape, sigma=0.01):
    def sweep(coeffs_list, seeds):
        return [{"status": "ok", "score": landscape(np.asarray(c)) +
                 sigma * np.random.default_rng(s).standard_normal()}
                for c, s in zip(coeffs_list, seeds)]
    return sweep


def test_honest_gain_flat_and_clear():
    rows = [{"status": "ok", "score": 0.55, "a0": 0.27, "a1": 0.05, "a2": 0, "a3": 0, "a4": 0}]
    chosen = np.array([0.27, 0.05, 0, 0, 0])
    flat = honest_gain(rows, chosen, 0.27, (0.18, 0.36), 0, GainConfig(resweeps=6),
                       _fake_sweep(lambda c: 0.5), optimizer="cem")
    assert flat.verdict == "constant" and flat.gain.includes_zero
    assert flat.recommend_constant and "constant sweep at" in flat.message()
    assert flat.sweeps == 3 + 12  # mean height + 2 grid heights, 6 + 6 fresh
    clear = honest_gain(rows, chosen, 0.27, (0.18, 0.36), 0, GainConfig(resweeps=6),
                        _fake_sweep(lambda c: 0.5 + 2 * abs(c[1])), optimizer="cem")
    assert clear.verdict == "optimised" and clear.gain.lo > 0
    assert clear.gain.mean == pytest.approx(0.1, abs=0.02)
    off = honest_gain(rows, chosen, 0.27, (0.18, 0.36), 0, GainConfig(resweeps=0),
                      _fake_sweep(lambda c: 0.5))
    assert off.verdict == "not_measured" and off.sweeps == 0
    with pytest.raises(Exception):
        GainConfig(resweeps=-1)


# -- through the stage -----------------------------------------------------------------------

@pytest.fixture(scope="module")
def cyl_run(tmp_path_factory):
    """A plane scene and a run whose localize.json gives a 0.4 m sweep 0.1 m above the
    table (the sweeps are faked, so no frame is rendered)."""
    from surfcli.rig.sim.primitives import plane_scene
    from surfcli.rig.sim.scene import save_scene
    from surfcli.runs import layout
    from surfcli.runs.jsonio import write_json
    from surfcli.runs.rundir import RunDir

    root = tmp_path_factory.mktemp("gain")
    save_scene(plane_scene(), root / "scene")
    run = RunDir(root / "run").ensure()
    write_json(run.path(layout.LOCALIZE_JSON), "localize", 1,
               {"frame": "base", "start": [-0.2, 0.0, 0.1], "end": [0.2, 0.0, 0.1],
                "hull": [[-0.2, -0.05], [0.2, -0.05], [0.2, 0.05], [-0.2, 0.05]],
                "source": {"kind": "cloud"}})
    return root / "scene", run.root


def _run_stage(monkeypatch, cyl_run, landscape, tag):
    """``optimize`` (CEM 4 x 6) on the localized cylinder run, every sweep faked by
    ``landscape(heights) + N(0, 0.01)``."""
    import shutil

    import surfcli.rus.optimize as om
    from surfcli.rus.cem import CEMConfig
    from surfcli.rus.optimize import OptimizeConfig
    from surfcli.runs.rundir import RunDir
    from surfcli.stages import optimize as stage

    def fake(task, coeffs, seed):
        plan = om.plan_sweep(coeffs, task.start_xy, task.end_xy, task.z_ref_m, task.step_m,
                             task.height_range_m)
        noise = 0.01 * np.random.default_rng(seed).standard_normal()
        return {"status": "ok", "score": float(landscape(plan.heights_m) + noise),
                "metric1": 0.0, "metric2": 0.0, "metric3": 0.0, "n_points": 1000,
                "n_subject": 500, "capture_s": 0.0, "process_s": 0.0}

    monkeypatch.setattr(om, "evaluate_agent", fake)
    scene, src = cyl_run
    run = src.parent / f"run_{tag}"
    shutil.copytree(src, run)
    cfg = OptimizeConfig(seed=1, workers=1, robot="free", step_m=0.05,
                         cem=CEMConfig(n_agents=6, n_best=2, n_epochs=4),
                         gain=GainConfig(resweeps=6))
    res = stage.run(RunDir(run), stage.Config(scene=str(scene), optimize=cfg))
    return run, res


def test_stage_recommends_the_constant_on_a_flat_landscape(monkeypatch, cyl_run):
    run, res = _run_stage(monkeypatch, cyl_run, lambda h: 0.5, "flat")
    g = res.body["gain_over_constant"]
    assert g["verdict"] == "constant" and g["recommend"] == "constant"
    assert g["gain"]["lo"] <= 0 <= g["gain"]["hi"] and len(g["chosen_fresh_scores"]) == 6
    h = g["constant_height_m"]
    doc = json.loads((run / "optimize" / "optimize.json").read_text())
    assert doc["gain_over_constant"]["verdict"] == "constant"
    assert doc["convergence"]["moved"] in (False, None)  # nothing to find: no movement
    rec = json.loads((run / "optimize" / "recommended.json").read_text())
    assert rec["recommended"] == "constant" and np.allclose(rec["heights_m"], h)
    assert np.allclose(rec["coeffs"], [h, 0, 0, 0, 0])
    assert any(k.startswith("gain vs constant") for k, _ in res.rows)
    assert any("recommended.json" in str(v) for _, v in res.rows)
    # best.json stays the optimiser's own choice
    best = json.loads((run / "optimize" / "best.json").read_text())
    assert best["score"] == res.body["best"]["score"]


def test_stage_keeps_the_optimised_sweep_on_a_clear_optimum(monkeypatch, cyl_run):
    # the score rewards a profile that varies along the path: no constant comes close
    run, res = _run_stage(monkeypatch, cyl_run, lambda h: 0.3 + 3.0 * float(np.std(h)),
                          "clear")
    g = res.body["gain_over_constant"]
    assert g["verdict"] == "optimised" and g["gain"]["lo"] > 0.02
    rec = json.loads((run / "optimize" / "recommended.json").read_text())
    best = json.loads((run / "optimize" / "best.json").read_text())
    assert rec["recommended"] == "optimised" and rec["coeffs"] == best["coeffs"]
    assert res.body["convergence"]["moved"] is True
