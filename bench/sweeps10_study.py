"""Sweeps-to-target study for the few-sweep optimiser (``--optimizer replay``): on each shape
(leg, cylinders r 4.5 and 8 cm) × seed, the paper's CEM (7 × 10 = 70 sweeps), the paper's
26.5 cm constant sweep and the replay optimiser (≤ 10 robot sweeps) with its ablations, each
chosen trajectory swept again on ``REEVAL`` fresh sensor-noise seeds (10000 + j, the same for
every trajectory: common random numbers, as ``bench_optimize``).

Results are cached per run as JSON under ``runs/sweeps10/`` (git-ignored), so that the CEM
reference (the expensive part) is computed once and the study can be resumed:

    python bench/sweeps10_study.py cem            # CEM 70 + the 26.5 cm constant, every run
    python bench/sweeps10_study.py replay         # the replay optimiser and its ablations
    python bench/sweeps10_study.py table          # the per-run table and the summary rows

Knobs: ``SHAPES`` (leg,cyl45,cyl80), ``SEEDS`` (5), ``REEVAL`` (8), ``STEP`` (0.04).
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
OUT = Path(__file__).resolve().parents[1] / "runs" / "sweeps10"
SHAPES = os.environ.get("SHAPES", "leg,cyl45,cyl80").split(",")
SEEDS = int(os.environ.get("SEEDS", 5))
REEVAL = int(os.environ.get("REEVAL", 8))
STEP = float(os.environ.get("STEP", 0.04))
PAPER_H = 0.265


def _runs():
    """(shape, seed) in an order that covers every shape early (a partial study is
    balanced)."""
    return [(sh, s) for s in range(SEEDS) for sh in SHAPES]


def _task(shape, seed, root):
    from bench_optimize import SHAPES as KINDS, _setup
    from surfcli.rig.sim.sensors import get_sensor
    from surfcli.rus.optimize import Reacher, default_height_range

    kind, params = KINDS[shape]
    scene, d, task = _setup(kind, root, seed=seed, **params)
    task.step_m = STEP
    reacher = Reacher("ur3e", scene)
    task.height_range_m = default_height_range(task, reacher, get_sensor("d435i").min_range)
    return scene, task, reacher


def _fresh(pool, task, coeffs):
    from surfcli.rus.optimize import _evaluate_star

    jobs = [(task, np.asarray(coeffs, float), 10_000 + j) for j in range(REEVAL)]
    s = [r.get("score", np.nan) for r in pool.map(_evaluate_star, jobs)]
    return float(np.nanmean(s)), [float(v) for v in s]


def _coef(row):
    return [float(row[f"a{i}"]) for i in range(5)]


def cem(pool, root):
    from surfcli.rus.cem import CEMConfig
    from surfcli.rus.optimize import OptimizeConfig, optimize_sweep
    from surfcli.rus.sweep_trajectory import constant_coeffs

    for shape, seed in _runs():
        f = OUT / f"cem_{shape}_s{seed}.json"
        if f.exists():
            continue
        _, task, reacher = _task(shape, seed, root)
        t0 = time.perf_counter()
        res = optimize_sweep(task, OptimizeConfig(optimizer="cem", seed=seed, step_m=STEP,
                                                  cem=CEMConfig()), reacher)
        wall = time.perf_counter() - t0
        fm, fs = _fresh(pool, task, _coef(res.best))
        cm, cs = _fresh(pool, task, constant_coeffs(PAPER_H))
        body = {"shape": shape, "seed": seed, "height_range_m": list(task.height_range_m),
                "sweeps": res.sweeps, "wall_s": wall, "best_in_loop": res.best["score"],
                "best_coeffs": _coef(res.best), "fresh_mean": fm, "fresh": fs,
                "const265_fresh_mean": cm, "const265_fresh": cs,
                "scores": [r["score"] for r in res.rows],
                "load": os.getloadavg()[0]}
        OUT.mkdir(parents=True, exist_ok=True)
        f.write_text(json.dumps(body, indent=1))
        print(f"cem {shape} s{seed}: in loop {res.best['score']:.4f}, fresh {fm:.4f}, "
              f"26.5 cm fresh {cm:.4f}, {wall:.0f} s wall, load {body['load']:.1f}",
              file=sys.stderr, flush=True)


def main(argv):
    from concurrent.futures import ProcessPoolExecutor

    from surfcli.rus.optimize import _worker_init

    what = argv[1] if len(argv) > 1 else "table"
    root = Path(tempfile.mkdtemp(prefix="sweeps10-"))
    pool = ProcessPoolExecutor(2, initializer=_worker_init)
    try:
        if what == "cem":
            cem(pool, root)
        elif what == "replay":
            replay(pool, root)
        elif what == "table":
            for row in table():
                print(row)
    finally:
        pool.shutdown()


if __name__ == "__main__":
    main(sys.argv)
