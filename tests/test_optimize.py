"""optimize (RUS §III-G, Eq. 6, CEM; issue 7). Runtime ~60-90 s on 2 loaded cores."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from surfcli.rus.cem import CEM, CEMConfig, converged
from surfcli.rus.optimizer_bo import BayesOpt, BOConfig
from surfcli.rus.sweep_trajectory import eq6_heights, fourier_basis, plan_sweep


# -- Eq. 6 -----------------------------------------------------------------------------------

def test_eq6_known_answers():
    s = np.array([0.0, 0.5, 1.0])
    assert np.allclose(eq6_heights([0.25, 0, 0, 0, 0], s), 0.25)
    assert np.allclose(eq6_heights([0, 1, 0, 0, 0], s), np.sin(s))
    assert np.allclose(eq6_heights([0, 0, 1, 0, 0], s), np.sin(2 * s))
    assert np.allclose(eq6_heights([0, 0, 0, 1, 0], s), np.cos(s))
    assert np.allclose(eq6_heights([0, 0, 0, 0, 1], s), np.cos(2 * s))
    a = np.array([0.2, 0.01, -0.02, 0.03, 0.005])
    assert np.allclose(eq6_heights(a, s), fourier_basis(s) @ a)
    # at s = 1: a0 + a1 sin1 + a2 sin2 + a3 cos1 + a4 cos2
    v = 0.2 + 0.01 * np.sin(1) - 0.02 * np.sin(2) + 0.03 * np.cos(1) + 0.005 * np.cos(2)
    assert eq6_heights(a, s)[-1] == pytest.approx(v)


def test_plan_sweep_literal_path_and_clipping():
    p = plan_sweep([0.3, 0.1, 0, 0, 0], (-0.2, 0.0), (0.2, 0.0), z_ref_m=0.1, step_m=0.1,
                   height_range_m=(0.17, 0.35))
    xyz = p.scene_T_cam[:, :3, 3]
    assert len(p.s) == 5 and np.allclose(p.s, np.linspace(0, 1, 5))
    # X_n = nλ X_i + (1 − nλ) X_f: n = 0 at the end point
    assert np.allclose(xyz[0, :2], (0.2, 0.0)) and np.allclose(xyz[-1, :2], (-0.2, 0.0))
    raw = 0.3 + 0.1 * np.sin(p.s)
    assert np.allclose(p.raw_heights_m, raw) and np.allclose(p.heights_m, np.minimum(raw, 0.35))
    assert p.clipped and np.allclose(xyz[:, 2], 0.1 + p.heights_m)
    # looking straight down (camera z anti-parallel to the table normal)
    assert np.allclose(p.scene_T_cam[:, :3, 2], [0, 0, -1])


def test_in_hull_xy_crop_known_answer():
    from surfcli.geometry.hull import in_hull_xy

    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])  # counter-clockwise unit square
    xy = np.array([[0.5, 0.5], [1.05, 0.5], [1.2, 0.5], [-0.09, 0.9], [0.5, -0.11],
                   [1.07, 1.07], [5, 5]])
    assert in_hull_xy(xy, sq, 0.1).tolist() == [True, True, False, True, False, True, False]
    assert in_hull_xy(xy, sq, 0.0).tolist() == [True] + [False] * 6


# -- optimisers on known objectives ----------------------------------------------------------

def _objective(x):
    target = np.array([0.24, 0.01, -0.02, 0.0, 0.01])
    return -np.sum((np.atleast_2d(x) - target) ** 2, axis=1)


def test_cem_finds_known_optimum_and_is_deterministic():
    def run():
        c = CEM([0.26, 0, 0, 0, 0], np.full(5, 0.045), CEMConfig(n_epochs=15), seed=3,
                std_floor=1e-4)
        while not c.done:
            x = c.ask()
            c.tell(x, _objective(x))
        return c
    a, b = run(), run()
    # CEM with 3 elites narrows fast: the dominant a0 is found to 2 mm, the objective to 5e-4
    assert a.mean[0] == pytest.approx(0.24, abs=2e-3) and _objective(a.mean)[0] > -5e-4
    assert np.array_equal(a.mean, b.mean) and a.epoch_stds == b.epoch_stds


def test_cem_ignores_failed_agents():
    c = CEM(np.zeros(2), np.ones(2), CEMConfig(n_agents=4, n_best=2), seed=0)
    x = np.array([[0, 0], [1, 1], [2, 2], [3, 3.0]])
    c.tell(x, np.array([np.nan, 1.0, np.nan, 2.0]))
    assert np.allclose(c.mean, [2, 2])


def test_convergence_test_of_the_paper():
    assert not converged([0.1] * 5)                    # needs 6 epochs
    assert converged([0.035, 0.034, 0.032, 0.031, 0.03, 0.03])  # 0.035 < 0.036
    assert not converged([0.2, 0.04, 0.04, 0.03, 0.03, 0.03])  # 0.2 >= 1.2 * 0.03
    assert converged([0.9, 0.035, 0.034, 0.032, 0.031, 0.03, 0.03])  # only the last 5 count


def test_bo_finds_known_optimum_in_20():
    lo, hi = np.array([0.18, -0.09, -0.09, -0.09, -0.09]), np.array([0.36, .09, .09, .09, .09])
    init = [np.array([0.18 + (k + 0.5) / 4 * 0.18, 0, 0, 0, 0]) for k in range(4)]
    bo = BayesOpt(lo, hi, BOConfig(budget=20, batch=2), seed=0, init_x=init)
    while not bo.done:
        x = bo.ask()
        bo.tell(x, _objective(x))
    best = np.max(bo.y)
    assert best > -2e-3  # the constant start alone gives about -6e-4 at best on this target


def test_bo_noise_aware_choice_ignores_a_lucky_outlier_1d():
    """Known answer: f(x) = -(x - 0.7)^2 on 15 grid points with seeded noise (σ 0.02) and one
    lucky sweep (+0.3 at x = 0.21). The highest observed score is the outlier; the highest
    GP posterior mean is next to the true optimum."""
    x = np.linspace(0, 1, 15)
    y = -(x - 0.7) ** 2 + 0.02 * np.random.default_rng(0).standard_normal(15)
    y[3] += 0.3
    assert int(np.argmax(y)) == 3  # argmax of observed: the lucky outlier at 0.21
    bo = BayesOpt([0.0], [1.0], BOConfig(), seed=0)
    bo.tell(x[:, None], y)
    k = bo.recommend()
    assert abs(x[k] - 0.7) <= 0.1
    assert BayesOpt([0.0], [1.0], BOConfig(noise_aware=False), seed=0).recommend() == -1
    old = BayesOpt([0.0], [1.0], BOConfig(noise_aware=False), seed=0)
    old.tell(x[:, None], y)
    assert old.recommend() == 3


def test_bo_noise_aware_choice_5d():
    """5-D: 40 seeded random points of -|u - u*|^2 (σ 0.01); one sweep far from u* is lucky
    (+0.05 above the best true value) while 3 sweeps near it score as they should. The
    argmax of observed is the lucky one; the recommendation is within 0.02 of the best true
    value evaluated. (An isolated lucky point with no neighbours cannot be told from a true
    peak by the model: that is what the confirmation sweeps are for.)"""
    rng = np.random.default_rng(1)
    u_star = np.array([0.3, 0.6, 0.5, 0.4, 0.7])
    U = rng.random((40, 5))
    U[0] = [0.95, 0.05, 0.9, 0.1, 0.05]  # far from the optimum
    U[1:4] = np.clip(U[0] + 0.04 * rng.standard_normal((3, 5)), 0, 1)  # its neighbours
    f = -np.sum((U - u_star) ** 2, axis=1)
    y = f + 0.01 * rng.standard_normal(40)
    y[0] = f.max() + 0.05
    bo = BayesOpt(np.zeros(5), np.ones(5), BOConfig(), seed=0)
    bo.tell(U, y)
    k = bo.recommend()
    assert int(np.argmax(y)) == 0 and k != 0
    assert f[k] >= f.max() - 0.02 and f[k] > f[0] + 0.5


def _noisy_bo(noise_aware: bool, seed: int = 2):
    rng = np.random.default_rng(seed)
    bo = BayesOpt([0.0, 0.0], [1.0, 1.0], BOConfig(budget=6, batch=2, confirm=2,
                                                   noise_aware=noise_aware, candidates=256),
                  seed=seed, init_x=[[0.3, 0.5], [0.7, 0.5]])
    while not bo.done:
        x = bo.ask()
        bo.tell(x, -np.sum((x - [0.55, 0.3]) ** 2, axis=1) + 0.02 * rng.standard_normal(len(x)))
    return bo


def test_bo_noisy_loop_deterministic_and_confirms_leaders():
    a, b = _noisy_bo(True), _noisy_bo(True)
    assert np.array_equal(np.array(a.X), np.array(b.X)) and a.y == b.y
    assert a.recommend() == b.recommend()
    X = np.array(a.X)
    # the last 2 sweeps (the confirmation round) re-measure 2 distinct evaluated points:
    # the two highest posterior means before that round
    pm = BayesOpt([0.0, 0.0], [1.0, 1.0], a.config, seed=2)
    pm.tell(X[:4], np.array(a.y[:4]))
    lead = np.argsort(-pm.posterior_mean())[:2]
    assert np.allclose(X[4:], X[lead])
    assert not np.allclose(X[4], X[5])
    # without noise awareness the last round explores new points
    c = np.array(_noisy_bo(False).X)
    assert not any(np.allclose(c[5], c[j]) for j in range(5))


def test_optimize_sweep_keeps_the_noise_aware_choice(monkeypatch):
    """``optimize_sweep`` with BO returns the GP-mean choice as ``best`` (and ``best_plan``),
    with ``selected_by``/``model_score`` in the summary; the sweep itself is faked."""
    import surfcli.rus.optimize as om

    def fake(task, coeffs, seed):
        noise = np.random.default_rng(seed).standard_normal() * 0.02
        return {"status": "ok", "score": float(0.5 - 20 * (coeffs[0] - 0.25) ** 2 + noise),
                "metric1": 0.0, "metric2": 0.0, "metric3": 0.0, "n_points": 1000,
                "n_subject": 500, "capture_s": 0.0, "process_s": 0.0}
    monkeypatch.setattr(om, "evaluate_agent", fake)
    task = om.SweepTask(start_xy=(-0.2, 0.0), end_xy=(0.2, 0.0), z_ref_m=0.1, step_m=0.1,
                        height_range_m=(0.18, 0.36))
    cfg = om.OptimizeConfig(optimizer="bo", seed=1, workers=1,
                            bo=BOConfig(budget=8, batch=2, candidates=512))
    res = om.optimize_sweep(task, cfg, om.Reacher("free"))
    assert len(res.rows) == 8 and res.selected_by == "gp_mean"
    opt = om.make_optimizer(cfg, 0.18, 0.36)
    opt.tell(np.array([[r[f"a{i}"] for i in range(5)] for r in res.rows]),
             np.array([r["score"] for r in res.rows]))
    k = opt.recommend()
    assert res.best is res.rows[k] and np.allclose(res.best_plan.coeffs,
                                                    [res.rows[k][f"a{i}"] for i in range(5)])
    b = res.summary()["best"]
    assert b["selected_by"] == "gp_mean" and b["model_score"] == pytest.approx(
        opt.posterior_mean()[k]) and b["sweeps_of_it"] >= 1
    # CEM keeps the paper's choice: its highest observed score
    cem = om.optimize_sweep(task, om.OptimizeConfig(seed=1, workers=1, cem=CEMConfig(
        n_agents=4, n_best=2, n_epochs=2)), om.Reacher("free"))
    assert cem.selected_by == "max_score" and cem.best["score"] == max(
        r["score"] for r in cem.rows)


# -- the command -----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def cyl_run(tmp_path_factory):
    from conftest import make_cylinder_run

    return make_cylinder_run(tmp_path_factory.mktemp("opt"))


def _localize(run):
    from surfcli.cli import COMMANDS, main

    COMMANDS["localize"] = ("surfcli.cli.localize", "localize", "")
    try:
        main(["localize", str(run)])
    except SystemExit as e:
        assert e.code == 0


def test_no_localize_output_exit_2(cli, cyl_run):
    scene, run = cyl_run
    r = cli("optimize", run, "--scene", scene)
    assert r.code == 2 and "surfcli localize" in r.err


def test_end_to_end_cylinder_and_determinism(cli, cyl_run):
    scene, run = cyl_run
    _localize(run)
    r = cli("optimize", run, "--scene", scene, "--epochs", "2", "--agents", "3", "--best", "2",
            "--step", "0.05", "--seed", "4", "--json")
    assert r.code == 0, r.err
    doc = json.loads(r.out)
    assert doc["sweeps"] == 6 and 0.2 < doc["best"]["score"] < 0.8
    lo, hi = doc["height_range_m"]
    assert lo == pytest.approx(0.18) and hi <= 0.36 + 1e-9
    out = run / "optimize"
    rows = list(csv.DictReader((out / "history.csv").open()))
    assert len(rows) == 6 and {r["round"] for r in rows} == {"0", "1"}
    for k in ("a0", "a4", "heights", "score", "metric1", "metric2", "metric3", "robot_s"):
        assert k in rows[0]
    best = json.loads((out / "best.json").read_text())
    assert best["schema"] == "surfcli/trajectory@1" and len(best["poses"]) >= 2
    assert (out / "optimize.png").stat().st_size > 0
    assert (out / "reconstructions.png").stat().st_size > 0
    # the same seed in one process (no pool) gives the same history
    from surfcli.rus.optimize import OptimizeConfig, Reacher, SweepTask, optimize_sweep
    from surfcli.rig.sim.scene import load_scene

    cfg = json.loads((out / "optimize.json").read_text())["config"]
    task = SweepTask(**{**cfg["task"], "height_range_m": tuple(cfg["task"]["height_range_m"])})
    res = optimize_sweep(task, OptimizeConfig(seed=4, workers=1, step_m=0.05,
                                              cem=CEMConfig(n_agents=3, n_best=2, n_epochs=2)),
                         Reacher("ur3e", load_scene(scene)))
    again = [r["score"] for r in res.rows]
    assert np.allclose(again, [float(r["score"]) for r in rows], rtol=0, atol=1e-9)


def test_unreachable_range_exit_1(cli, cyl_run):
    scene, run = cyl_run
    _localize(run)
    r = cli("optimize", run, "--scene", scene, "--height-range", "0.6,0.8")
    assert r.code == 1 and "cannot reach" in r.err


def test_empty_sweep_keeps_history(cli, cyl_run):
    scene, run = cyl_run
    _localize(run)
    r = cli("optimize", run, "--scene", scene, "--robot", "free", "--height-range",
            "0.03,0.06", "--agents", "3", "--best", "1", "--epochs", "2", "--step", "0.1")
    assert r.code == 1 and "no sweep could be scored" in r.err
    rows = list(csv.DictReader((run / "optimize" / "history.csv").open()))
    assert len(rows) == 3 and {r["status"] for r in rows} == {"empty"}


def test_bad_height_range_exit_2(cli, cyl_run):
    scene, run = cyl_run
    _localize(run)
    assert cli("optimize", run, "--scene", scene, "--height-range", "0.3,0.2").code == 2
    assert cli("optimize", run, "--scene", scene, "--height-range", "x").code == 2


def test_workers_die_with_the_command(tmp_path):
    """SIGKILL of `surfcli optimize` leaves no agent worker behind (PR_SET_PDEATHSIG)."""
    import signal
    import subprocess
    import sys
    import time

    from conftest import make_cylinder_run

    scene, run = make_cylinder_run(tmp_path, localize=True)
    proc = subprocess.Popen([sys.executable, "-m", "surfcli", "optimize", str(run), "--scene",
                             str(scene), "--robot", "free", "--workers", "2"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def children():
        out = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True)
        return [int(x) for x in out.stdout.split()]
    t0 = time.time()
    while len(children()) < 2 and time.time() - t0 < 60:
        time.sleep(0.1)
    workers = children()
    assert len(workers) >= 2, "the pool never started"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    t0 = time.time()
    while time.time() - t0 < 5 and any(_alive(w) for w in workers):
        time.sleep(0.05)
    assert not any(_alive(w) for w in workers)


def _alive(pid: int) -> bool:
    import os

    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split()[2] != "Z"
    except OSError:
        return False


# -- the run's localize settings cluster every sweep -----------------------------------------

def test_localize_settings_of_the_run_reach_the_sweeps_clustering(tmp_path, monkeypatch):
    import surfcli.rus.localize as localize
    import surfcli.rus.optimize as om
    from surfcli.errors import InputError, NoAnswerError
    from surfcli.runs.clouds import Cloud
    from surfcli.runs.jsonio import dumps
    from surfcli.runs.rundir import RunDir
    from surfcli.rus.subject_cluster import subject_mask
    from surfcli.stages.subject import localize_config as read_localize_config

    run = RunDir(tmp_path / "run")
    run.ensure()
    assert read_localize_config(run) == localize.LocalizeConfig()  # no localize config: defaults
    mine = localize.LocalizeConfig(voxel_m=0.008, min_cluster_size=77, camera_up=(0.0, 0.0, 1.0))
    run.write_config("localize", mine.to_dict())
    got = read_localize_config(run)
    assert got == mine and got.camera_up == (0.0, 0.0, 1.0)
    # the worker's task carries it, also read back from optimize.json's config
    task = om.SweepTask((0.0, 0.0), (0.1, 0.0), 0.1, 0.02, (0.2, 0.3), localize=got)
    back = json.loads(dumps("t", 1, {"task": __import__("dataclasses").asdict(task)}))["task"]
    assert om.SweepTask(**back).localize == mine
    # and the sweeps' subject clustering uses it
    seen = []

    def fake(cloud, base_T_cloud=None, config=None):
        seen.append(config)
        raise NoAnswerError("no subject")
    monkeypatch.setattr(localize, "localize_cloud", fake)
    with pytest.raises(NoAnswerError):
        subject_mask(Cloud(np.zeros((10, 3))), task.localize)
    assert seen == [mine]
    # malformed: an unknown setting, a bad value, another stage's config, not JSON
    for doc in ({"stage": "localize", "config": {"voxel": 0.01}},
                {"stage": "localize", "config": {"voxel_m": -1.0}},
                {"stage": "score", "config": {}}):
        (tmp_path / "run/config/localize.json").write_text(dumps("config", 1, doc))
        with pytest.raises(InputError):
            read_localize_config(run)
    (tmp_path / "run/config/localize.json").write_text("{")
    with pytest.raises(InputError):
        read_localize_config(run)


# -- streamed sweep processing ---------------------------------------------------------------

def test_streamed_sweep_equals_the_batch_composite_path(tmp_path):
    """A sweep processed frame by frame as it is captured (``evaluate_agent``'s
    ``SweepStream``) gives the composite and the scores of the batch path (all frames
    captured first, ``registration.composite.compose_frames``, then clustered and scored),
    number for number; a reduction split over several buffers (a small ``buffer_points``)
    equals the non-eager fusion too."""
    from surfcli.registration.composite import CompositeConfig, VoxelFusion, compose_frames
    from surfcli.rig.sim.phantoms import make_phantom, write_phantom
    from surfcli.rig.sim.sensors import get_sensor
    from surfcli.rus import optimize as om

    write_phantom(make_phantom("cylinder", seed=0, length=0.2), tmp_path / "cyl")
    task = om.SweepTask(start_xy=(-0.1, 0.0), end_xy=(0.1, 0.0), z_ref_m=0.1, step_m=0.1,
                        height_range_m=(0.18, 0.36), scene_dir=str(tmp_path / "cyl"),
                        pixel_stride=5,
                        crop_hull_xy=((-0.15, -0.06), (0.15, -0.06), (0.15, 0.06),
                                      (-0.15, 0.06)), crop_margin_m=0.10)
    coeffs, seed = np.array([0.25, 0.02, 0.0, -0.01, 0.0]), 7
    streamed = om.evaluate_agent(task, coeffs, seed, keep_frames=True)
    assert streamed["status"] == "ok" and streamed["finish_s"] <= streamed["process_s"]
    # the batch path: capture everything, then the registration composite (not eager)
    plan = plan_sweep(coeffs, task.start_xy, task.end_xy, task.z_ref_m, task.step_m,
                      task.height_range_m)
    rig = om._rig(task, seed)
    frames = []
    for i, p in enumerate(plan.scene_T_cam):
        rig.move_camera(p)
        frames.append(rig.capture(index=i, timestamp=0.0))
    sensor = get_sensor(task.sensor)
    cloud, _ = compose_frames(frames, CompositeConfig(
        pixel_stride=5, min_depth_m=sensor.min_range, max_depth_m=sensor.max_range, cluster=False))
    _, mask, metrics = om.process_cloud(cloud, task)
    for k in ("score", "metric1", "metric2", "metric3", "n_points", "n_subject"):
        assert streamed[k] == metrics[k], k
    c2, m2, _ = om.process_frames(frames, task)
    assert np.array_equal(c2.points, cloud.points) and np.array_equal(c2.colors, cloud.colors)
    assert np.array_equal(m2, mask)
    # a replay of the sweep's own frames (the replay optimiser's bank) is that sweep
    from surfcli.rus.optimize import score_replayed

    pts = [fp for fp in streamed["frame_points"]]
    assert len(pts) == len(plan.s) and score_replayed(task, pts) == streamed["score"]
    # several reductions (buffer smaller than a frame's samples): eager == batch
    fused = []
    for eager in (False, True):
        f = VoxelFusion(0.002, buffer_points=8_000, eager=eager)
        for p, c in pts:
            f.add(p, c)
        fused.append(f.result())
    assert np.array_equal(fused[0].points, fused[1].points)
    assert np.array_equal(fused[0].colors, fused[1].colors)
    assert np.array_equal(fused[0].attributes["count"], fused[1].attributes["count"])


def _fusion_pair(batches, **kw):
    """(non-eager, eager) VoxelFusion over the same batches, and the eager one's object."""
    from surfcli.registration.composite import VoxelFusion

    out = []
    for eager in (False, True):
        f = VoxelFusion(kw.get("voxel", 0.002),
                        buffer_points=kw.get("buffer_points", 1_000_000),
                        max_grid_cells=kw.get("max_grid_cells", 1 << 25), eager=eager)
        for p, c in batches:
            f.add(p, c)
        out.append(f.result())
    return out[0], out[1], f


def _same_cloud(a, b):
    return (np.array_equal(a.points, b.points) and np.array_equal(a.attributes["count"],
                                                                  b.attributes["count"])
            and ((a.colors is None and b.colors is None) or np.array_equal(a.colors, b.colors)))


def test_eager_fusion_equals_the_buffered_reduction_on_every_path():
    """``VoxelFusion(eager=True)`` (running sums per frame, slots ordered at the reduction)
    gives the buffered reduction's composite bit for bit: one reduction, several (a buffer
    smaller than the data), the working grid too big for the limit while the batch's own
    grid fits (buffered samples), the sort-based fallback, and without colours. Voxel
    order, counts, mean positions and colours all compared exactly."""
    from surfcli.errors import InputError
    from surfcli.registration.composite import VoxelFusion

    rng = np.random.default_rng(5)
    # heavily shared voxels across batches of random sizes: the slot order (a voxel's last
    # sample in its reduction batch) and the summation order both matter
    batches = []
    for i in range(30):
        n = int(rng.integers(1, 4000))
        batches.append((rng.normal(0.0, 0.01, (n, 3)) + 0.001 * i,
                        rng.integers(0, 256, (n, 3), dtype=np.uint8)))
    a, b, f = _fusion_pair(batches)
    assert _same_cloud(a, b) and f._acc and not f._sorted and len(a) > 1000
    assert int(a.attributes["count"].sum()) == sum(len(p) for p, _ in batches)
    a, b, f = _fusion_pair(batches, buffer_points=5_000)  # many reductions
    assert _same_cloud(a, b) and f._acc and f._m == len(a)
    a, b, f = _fusion_pair(batches, max_grid_cells=1_000)  # the sort-based path
    assert _same_cloud(a, b) and f._sorted and not f._acc
    a, b, f = _fusion_pair([(p, None) for p, _ in batches], buffer_points=20_000)
    assert _same_cloud(a, b) and a.colors is None and f._acc
    # float colours: the buffered reduction's packed sums round, so the batch is buffered
    a, b, f = _fusion_pair([(p, c / 255.0) for p, c in batches])
    assert _same_cloud(a, b) and not f._acc
    # 1 m voxels: frame 1 fills [0, 10)^3, frame 2 [0, 10)^2 x [90, 100): the batch's grid
    # (10 x 10 x 100 cells) fits the limit, the working grid grown around frame 1's doesn't
    g = np.indices((10, 10, 10)).reshape(3, -1).T + 0.5
    two = [(g, None), (g + [0.0, 0.0, 90.0], None)]
    a, b, f = _fusion_pair(two, voxel=1.0, max_grid_cells=10_000)
    assert _same_cloud(a, b) and not f._acc and not f._sorted and len(a) == 2000
    # known answer: a voxel's mean and count, and the first-batch slot order (last sample)
    f = VoxelFusion(1.0, eager=True)
    f.add(np.array([[0.25, 0.5, 0.5], [1.5, 0.5, 0.5], [0.75, 0.5, 0.5]]),
          np.array([[10, 0, 0], [0, 0, 0], [20, 0, 0]], np.uint8))
    r = f.result()
    assert np.allclose(r.points, [[1.5, 0.5, 0.5], [0.5, 0.5, 0.5]])
    assert r.attributes["count"].tolist() == [1, 2] and r.colors[1].tolist() == [15, 0, 0]
    with pytest.raises(InputError):
        VoxelFusion(0.002, eager=True).add(np.array([[np.nan, 0.0, 0.0]]))
    with pytest.raises(InputError):
        VoxelFusion(0.002, eager=True).add(np.array([[1e12, 0.0, 0.0]]))


def test_eager_fusion_needs_no_cleared_grid(monkeypatch):
    """The working grid is ``np.empty``: an entry counts only when it names a voxel of this
    batch with the cell's coordinates. Grids full of small voxel numbers (the worst
    garbage: most name a real voxel of another cell) give the buffered reduction's
    composite bit for bit, over one and over many reductions."""
    import types

    from surfcli.registration import composite

    rng = np.random.default_rng(8)
    batches = [(rng.normal(0.0, 0.01, (int(n), 3)) + 0.002 * i,
                rng.integers(0, 256, (int(n), 3), dtype=np.uint8))
               for i, n in enumerate(rng.integers(1, 3000, 25))]
    clean = _fusion_pair(batches, buffer_points=6_000)

    def garbage(shape, dtype=float):
        a = np.empty(shape, dtype)
        a[...] = rng.integers(-2, 60, a.shape)
        return a

    fake = types.SimpleNamespace(**{k: getattr(np, k) for k in dir(np) if k[:2] != "__"})
    fake.empty = garbage
    monkeypatch.setattr(composite, "np", fake)
    for buffer_points in (1_000_000, 6_000):
        a, b, f = _fusion_pair(batches, buffer_points=buffer_points)
        assert _same_cloud(a, b) and f._acc and not f._sorted
    assert _same_cloud(b, clean[1])


# -- the replay optimiser -------------------------------------------------------------------

def _replay_run(replay: bool, seed: int = 0):
    """ReplayOpt on a known landscape: a sweep's quality is -(mean height - 0.30)^2 over its
    path positions plus noise; a replayed composite is scored from the heights its frames
    were recorded at (each fake frame's one point carries its height), without noise."""
    from surfcli.rus.optimizer_replay import ReplayConfig, ReplayOpt, lattice_init

    lo, hi = 0.18, 0.36
    w = hi - lo
    s = np.linspace(0, 1, 9)
    opt = ReplayOpt([lo, -w / 2, -w / 2, -w / 2, -w / 2], [hi, w / 2, w / 2, w / 2, w / 2],
                    ReplayConfig(replay=replay), seed=seed, init_x=lattice_init(lo, hi, 4))
    opt.plan = lambda x: np.clip(eq6_heights(x, s), lo, hi)
    quality = lambda h: -(np.mean(h) - 0.30) ** 2  # noqa: E731
    opt.evaluate = lambda jobs: [quality([f[0][0, 2] for f in frames]) for frames in jobs]
    rng = np.random.default_rng(seed)
    while not opt.done:
        X = opt.ask()
        y = []
        for x in X:
            h = opt.plan(x)
            y.append(quality(h) + 1e-5 * rng.standard_normal())
            opt.add_frames(x, [(np.array([[0.0, 0.0, v]]), None) for v in h])
        opt.tell(X, np.array(y))
    return opt


def test_replay_optimiser_uses_replayed_frames_within_its_budget():
    """The replay optimiser spends exactly its 10 sweeps, starts with the constant lattice
    (the prior), evaluates candidates on the bank's frames (every replayed frame's height
    is the nearest recorded one), and its kept trajectory is nearer the known optimum than
    the lattice's best constant (0.2925 m, 0.0075 m off); it is deterministic per seed."""
    opt = _replay_run(True)
    assert opt.n_told == 10 and len(opt.bank.entries) == 10 * 9
    assert [x[0] for x in opt.X[:4]] == pytest.approx([0.2025, 0.2475, 0.2925, 0.3375])
    assert opt.virtual and {v["fidelity"] for v in opt.virtual} == {"low", "full"}
    # a replayed frame is at most half the lattice spacing (2.25 cm) from the candidate
    first = [v for v in opt.virtual if v["search"] == 1]  # after the lattice
    assert max(v["height_error_m"] for v in first) <= 0.0225 + 1e-9
    best = opt.X[opt.recommend()]
    h = opt.plan(best)
    assert abs(np.mean(h) - 0.30) < 0.0075
    again = _replay_run(True)
    assert np.array_equal(np.array(again.X), np.array(opt.X))
    # the ablation switch: no replayed evaluation at all
    off = _replay_run(False)
    assert off.n_told == 10 and not off.virtual
