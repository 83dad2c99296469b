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


def _sweeps_to(scores, target):
    best = np.fmax.accumulate(np.where(np.isfinite(scores), scores, -np.inf))
    hit = np.flatnonzero(best >= target)
    return int(hit[0]) + 1 if len(hit) else None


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


VARIANTS = {"replay": {}, "noreplay": {"replay": False}, "fullfi": {"low_every": 1}}
"""The replay optimiser and its ablations: without replayed evaluations (BO's expected
improvement after the same lattice), and with every replay at full fidelity."""


def _approximation(res):
    """Replayed (full fidelity) against real scores of the candidates that were then swept:
    the replay approximation's error, measured."""
    pairs = []
    for r in res.rows[res.config.replay.n_init:]:
        c = _coef(r)
        v = [e for e in res.replayed if e["fidelity"] == "full" and np.allclose(e["coeffs"], c)]
        if v and r["status"] == "ok":
            pairs.append((v[0]["score"], r["score"], v[0]["height_error_m"]))
    return pairs


def replay(pool, root):
    from surfcli.rus.optimize import OptimizeConfig, optimize_sweep
    from surfcli.rus.optimizer_replay import ReplayConfig

    variants = os.environ.get("VARIANTS", "replay,noreplay").split(",")
    for shape, seed in _runs():
        for v in variants:
            f = OUT / f"{v}_{shape}_s{seed}.json"
            if f.exists():
                continue
            _, task, reacher = _task(shape, seed, root)
            cfg = OptimizeConfig(optimizer="replay", seed=seed, step_m=STEP,
                                 replay=ReplayConfig(**VARIANTS[v]))
            t0 = time.perf_counter()
            res = optimize_sweep(task, cfg, reacher)
            wall = time.perf_counter() - t0
            fm, fs = _fresh(pool, task, _coef(res.best))
            body = {"shape": shape, "seed": seed, "variant": v, "sweeps": res.sweeps,
                    "wall_s": wall, "best_in_loop": res.best["score"],
                    "best_coeffs": _coef(res.best), "fresh_mean": fm, "fresh": fs,
                    "scores": [r["score"] for r in res.rows],
                    "replayed": len(res.replayed or []), "load": os.getloadavg()[0]}
            if v == "replay":
                # the prior alone: the best of the lattice's constant sweeps (its highest
                # observed score: what 4 sweeps give without anything else)
                n0 = cfg.replay.n_init
                lat = res.rows[:n0]
                k = int(np.nanargmax([r["score"] for r in lat]))
                pm, ps = _fresh(pool, task, _coef(lat[k]))
                body.update(prior_coeffs=_coef(lat[k]), prior_fresh_mean=pm, prior_fresh=ps,
                            approximation=_approximation(res),
                            low_vs_full=_low_vs_full(res.replayed))
            OUT.mkdir(parents=True, exist_ok=True)
            f.write_text(json.dumps(body, indent=1))
            print(f"{v} {shape} s{seed}: fresh {fm:.4f} ({res.sweeps} sweeps, "
                  f"{body['replayed']} replayed, {wall:.0f} s wall, load {body['load']:.1f})",
                  file=sys.stderr, flush=True)


def _low_vs_full(replayed):
    """(low, full) replayed scores of the same candidates (the multi-fidelity check)."""
    full = [e for e in replayed if e["fidelity"] == "full"]
    out = []
    for e in full:
        low = [v for v in replayed if v["fidelity"] == "low" and v["search"] == e["search"]
               and np.allclose(v["coeffs"], e["coeffs"])]
        if low:
            out.append((low[0]["score"], e["score"]))
    return out


def _load(name):
    f = OUT / name
    return json.loads(f.read_text()) if f.exists() else None


def table() -> list[dict]:
    """The per-run table (markdown, on stderr) and the summary bench rows."""
    lines = ["| run | CEM 70 fresh | 26.5 cm fresh | replay 10 fresh | replay/CEM | share of "
             "CEM's gain | prior (4) fresh, share | no replay (10) fresh, share | replayed "
             "vs real, mean abs (n) | sweeps to 99 % of CEM, fresh | in loop |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    ratios, shares, pshares, nshares, hits, n = [], [], [], [], [], 0
    gains = []
    for shape, seed in _runs():
        c, r = _load(f"cem_{shape}_s{seed}.json"), _load(f"replay_{shape}_s{seed}.json")
        if c is None or r is None:
            continue
        nr = _load(f"noreplay_{shape}_s{seed}.json")
        base, ref = c["const265_fresh_mean"], c["fresh_mean"]
        gain = ref - base
        share = lambda v: (v - base) / gain if abs(gain) > 1e-9 else float("nan")  # noqa
        ratio = r["fresh_mean"] / ref
        ratios.append(ratio)
        shares.append(share(r["fresh_mean"]))
        pshares.append(share(r["prior_fresh_mean"]))
        gains.append(gain)
        if nr:
            nshares.append(share(nr["fresh_mean"]))
        hit = (4 if r["prior_fresh_mean"] >= 0.99 * ref else
               10 if r["fresh_mean"] >= 0.99 * ref else "not reached")
        hits.append(hit)
        loop = _sweeps_to(np.array(r["scores"], float), 0.99 * c["best_in_loop"])
        ap = r.get("approximation") or []
        err = np.mean([abs(a - b) for a, b, _ in ap]) if ap else float("nan")
        lines.append(
            f"| {shape} s{seed} | {ref:.4f} | {base:.4f} | {r['fresh_mean']:.4f} | "
            f"{ratio * 100:.1f} % | {share(r['fresh_mean']) * 100:.0f} % (gain "
            f"{gain:+.4f}) | {r['prior_fresh_mean']:.4f}, "
            f"{share(r['prior_fresh_mean']) * 100:.0f} % | "
            + (f"{nr['fresh_mean']:.4f}, {share(nr['fresh_mean']) * 100:.0f} % | " if nr
               else "- | ")
            + f"{err:.4f} ({len(ap)}) | {hit} | {loop or 'not reached'} |")
        n += 1
    print("\n".join(lines), file=sys.stderr)
    if not n:
        return []
    ratios, shares = np.array(ratios), np.array(shares)
    return [{"name": "optimize.replay10_vs_cem70_fresh_noise_mean",
             "value": round(float(ratios.mean()) * 100, 1), "unit": "%", "target": ">= 99",
             "note": f"{n} runs; min {ratios.min() * 100:.1f} %, {int((ratios >= 0.99).sum())}"
                     f"/{n} runs >= 99 %; {REEVAL} fresh noise seeds per trajectory; sweeps "
                     f"to 99 % of CEM's fresh score per run (4: the prior alone): "
                     + ", ".join(str(h) for h in hits)},
            {"name": "optimize.replay10_share_of_cem_gain_median",
             "value": round(float(np.median(shares)) * 100, 0), "unit": "%", "target": "-",
             "note": f"share of CEM 70's fresh-noise gain over the 26.5 cm constant recovered "
                     f"by the replay optimiser (10 sweeps), {n} runs: " + ", ".join(
                         f"{v * 100:.0f}" for v in shares) + "; CEM's gains " + ", ".join(
                         f"{g:+.4f}" for g in gains) + "; the prior alone (4 sweeps): "
                     + ", ".join(f"{v * 100:.0f}" for v in pshares)
                     + (("; without replay: " + ", ".join(f"{v * 100:.0f}" for v in nshares))
                        if nshares else "")}]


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
