"""Sweeps-to-target study of the twin optimiser (``--optimizer twin``, <= 10 robot sweeps)
against the paper's CEM (70 sweeps), on the registered study's runs: 3 shapes (leg, cylinders
r 4.5 and 8 cm) x 5 seeds, each chosen trajectory swept again on the same 8 fresh noise seeds
(``jobs.batch.REEVAL_SEED0`` + j) as ``recipes/sweeps_to_target.csv``.

    python bench/sweeps_twin_study.py batch      # surfcli batch recipes/sweeps_twin.csv -> OUT
    python bench/sweeps_twin_study.py ablate     # per run: the twin's own choice with no
                                                 # confirmation sweep, on the same 8 seeds, and
                                                 # the model's geometric error
    python bench/sweeps_twin_study.py table      # the per-run table and the summary rows

``OUT`` (env ``SWEEPS_TWIN_OUT``, default ``runs/sweeps_twin``) is the batch folder. The CEM 70
reference per run is the ``reeval_score`` of the registered study's ``*-cem`` rows: from
``runs/sweeps/results.csv`` when that batch is there (``make study-sweeps``), else from the table
"The whole sweeps-to-target study" in docs/benchmarks.md, which that batch produced (the note
says which). The ground-truth mesh (the phantom's scene in each run) is used for the geometric
error only, never by the method.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT = Path(os.environ.get("SWEEPS_TWIN_OUT", ROOT / "runs" / "sweeps_twin"))
MANIFEST = ROOT / "recipes" / "sweeps_twin.csv"
OUT_CAL = Path(os.environ.get("SWEEPS_TWIN_CAL_OUT", ROOT / "runs" / "sweeps_twin_calibrated"))
MANIFEST_CAL = ROOT / "recipes" / "sweeps_twin_calibrated.csv"
REFERENCE_CSV = ROOT / "runs" / "sweeps" / "results.csv"
ABLATION_FILE = "twin_study.json"


def _rows() -> list[dict]:
    return list(csv.DictReader(MANIFEST.open()))


def _body(path: Path) -> dict:
    d = json.loads(path.read_text())
    return d.get("body", d)


def batch(manifest: Path = MANIFEST, out: Path = OUT) -> None:
    surfcli = Path(sys.executable).with_name("surfcli")
    subprocess.run([str(surfcli), "batch", str(manifest), "--out", str(out), "--workers",
                    os.environ.get("WORKERS", "2"), "--resume"], check=False)


def _task(run: Path):
    import typing

    from surfcli.jobs.batch import _tuples
    from surfcli.rus.optimize import SweepTask

    body = _body(run / "optimize" / "optimize.json")
    hints = typing.get_type_hints(SweepTask)
    kw = {k: (_tuples(v) if v is not None and "tuple" in str(hints.get(k)) else v)
          for k, v in body["config"]["task"].items() if k in hints}
    return SweepTask(**kw), body


def ablate() -> None:
    """Per finished run: the twin's top candidate (its choice with 0 confirmation sweeps)
    swept on the 8 fresh seeds; the model's geometric error against the phantom."""
    from concurrent.futures import ProcessPoolExecutor

    from surfcli.jobs.batch import REEVAL_SEED0
    from surfcli.rig.sim.scene import load_scene
    from surfcli.rus.optimize import _evaluate_star, _worker_init
    from surfcli.rus.twin import surface_error

    pool = None
    try:
        for r in _rows():
            run = OUT / r["id"]
            out = run / ABLATION_FILE
            if out.exists() or not (run / "optimize" / "reeval.json").exists():
                continue
            task, body = _task(run)
            n = int(r.get("reeval") or 8)
            top = np.asarray(body["twin"]["candidates"][0]["coeffs"], float)
            best = np.asarray(_body(run / "optimize" / "best.json")["coeffs"], float)
            reeval = json.loads((run / "optimize" / "reeval.json").read_text())
            if np.allclose(best, top) and len(reeval["scores"]) == n:
                # the twin's top candidate was kept: its fresh sweeps are the batch's reeval
                s = [np.nan if v is None else v for v in reeval["scores"]]
            else:
                pool = pool or ProcessPoolExecutor(2, initializer=_worker_init)
                jobs = [(task, top, REEVAL_SEED0 + j) for j in range(n)]
                s = [x.get("score", np.nan) for x in pool.map(_evaluate_star, jobs)]
            truth = load_scene(run / "scene").by_role("subject")
            model = load_scene(run / "optimize" / "twin").by_role("subject")[0]
            err = surface_error(model.vertices, np.concatenate([m.vertices for m in truth]))
            res = {"twin_top_coeffs": top.tolist(), "twin_top_fresh": s,
                   "twin_top_fresh_mean": float(np.nanmean(s)), "geometry": err}
            from surfcli.runs.atomic import write_text

            write_text(out, json.dumps(res, indent=1))
            print(f"{r['id']}: twin top, no confirmation: {res['twin_top_fresh_mean']:.4f}; "
                  f"model error {err['truth_to_model_mean_m'] * 1000:.1f} mm", file=sys.stderr,
                  flush=True)
    finally:
        if pool:
            pool.shutdown()


def _reference() -> tuple[dict[str, float], str]:
    """CEM 70 fresh-noise mean per run key (``cyl45-s3``) and where it comes from."""
    if REFERENCE_CSV.exists():
        ref = {}
        for r in csv.DictReader(REFERENCE_CSV.open()):
            if r["id"].endswith("-cem") and r["status"] == "ok" and r["reeval_score"]:
                ref[r["id"][:-4]] = float(r["reeval_score"])
        if ref:
            return ref, f"{REFERENCE_CSV.relative_to(ROOT)}"
    text = (ROOT / "docs" / "benchmarks.md").read_text()
    i = text.find("**The whole sweeps-to-target study**")
    ref = {}
    for m in re.finditer(r"^\| ((?:leg|cyl45|cyl80)-s\d) \| ([0-9.]+) \|", text[i:], re.M):
        ref[m.group(1)] = float(m.group(2))
    return ref, "docs/benchmarks.md, the whole sweeps-to-target study (its batch's reeval_score)"


def table() -> list[dict]:
    from surfcli.rus.twin import TwinConfig

    ref, where = _reference()
    res = {}
    for p in (OUT / "results.csv", OUT_CAL / "results.csv"):
        if p.exists():
            res.update({r["id"]: r for r in csv.DictReader(p.open())})
    lines = ["| run | CEM 70 fresh | twin fresh | twin/CEM | robot sweeps | twin evaluations "
             "(CPU s) | twin top, 0 confirmations: fresh, /CEM | top-view model: fresh, /CEM "
             "| calibrated material: fresh, /CEM | model error mean / p95, mm | model half-width / "
             "height, mm |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    ratios, zero, topv, cal, keys = [], [], [], [], []
    for r in _rows():
        if not r["id"].endswith("-twin"):
            continue
        key = r["id"][:-5]
        run = OUT / r["id"]
        row = res.get(r["id"])
        if key not in ref or row is None or row["status"] != "ok":
            continue
        _, body = _task(run)
        tw = body["twin"]
        fm = float(row["reeval_score"])
        ratio = fm / ref[key]
        ratios.append(ratio)
        keys.append(key)
        ab = json.loads((run / ABLATION_FILE).read_text()) if (run / ABLATION_FILE).exists() \
            else None
        z = ab["twin_top_fresh_mean"] if ab else math.nan
        zero.append(z / ref[key])
        trow = res.get(f"{key}-twintop")
        tm = float(trow["reeval_score"]) if trow and trow["status"] == "ok" else math.nan
        topv.append(tm / ref[key])
        crow = res.get(f"{key}-twincal")
        cm = float(crow["reeval_score"]) if crow and crow["status"] == "ok" else math.nan
        cal.append(cm / ref[key])
        geo = ab["geometry"] if ab else None
        s = tw["search"]
        md = tw["model"]
        lines.append(
            f"| {key} | {ref[key]:.4f} | {fm:.4f} | {ratio * 100:.1f} % | {body['sweeps']} | "
            f"{s['evaluations']} ({s['process_cpu_s']:.0f}) | "
            + (f"{z:.4f}, {z / ref[key] * 100:.1f} % | " if ab else "- | ")
            + (f"{tm:.4f}, {tm / ref[key] * 100:.1f} % | " if np.isfinite(tm) else "- | ")
            + (f"{cm:.4f}, {cm / ref[key] * 100:.1f} % | " if np.isfinite(cm) else "- | ")
            + (f"{geo['truth_to_model_mean_m'] * 1000:.1f} / "
               f"{geo['truth_to_model_p95_m'] * 1000:.1f} | " if geo else "- | ")
            + f"{md['half_width_m_median'] * 1000:.1f} / {md['half_height_m_median'] * 1000:.1f}"
              f" |")
    print("\n".join(lines), file=sys.stderr)
    if not ratios:
        return []
    ratios = np.array(ratios)
    zero, topv, cal = np.array(zero), np.array(topv), np.array(cal)
    c = TwinConfig()

    def summ(v):
        v = v[np.isfinite(v)]
        return (f"{len(v)} runs, mean {v.mean() * 100:.1f} %, min {v.min() * 100:.1f} %, "
                f"{int((v >= 0.99).sum())}/{len(v)} >= 99 %") if len(v) else "no runs"

    miss = [k for k, v in zip(keys, ratios) if v < 0.99]
    return [{"name": "optimize.twin10_vs_cem70_fresh_noise_mean",
             "value": round(float(ratios.mean()) * 100, 1), "unit": "%", "target": ">= 99",
             "note": f"{summ(ratios)}; below 99 %: {', '.join(miss) or 'none'}; twin "
                     f"({c.budget} robot sweeps: 1 model sweep + {c.budget - 1} confirmations "
                     f"of {c.candidates} candidates; {c.agents} x {c.epochs} evaluations on the "
                     f"model) against CEM 70, 8 fresh noise seeds each (seeds 10000-10007); CEM "
                     f"from {where}"},
            {"name": "optimize.twin_min_over_runs_vs_cem70", "value":
             round(float(ratios.min()) * 100, 1), "unit": "%", "target": ">= 99",
             "note": "every shape and seed: the target is met only if this is >= 99"},
            {"name": "optimize.twin_no_confirmation_vs_cem70", "value":
             round(float(np.nanmean(zero)) * 100, 1) if np.isfinite(zero).any() else "not run",
             "unit": "%", "target": "-", "note": "the twin's top candidate by its GP mean on "
             "the model, no confirmation sweep (1 robot sweep): " + summ(zero)},
            {"name": "optimize.twin_top_view_model_vs_cem70", "value":
             round(float(np.nanmean(topv)) * 100, 1) if np.isfinite(topv).any() else "not run",
             "unit": "%", "target": "-", "note": "the model from the top-view capture's "
             "localize subject instead of the first sweep (all 10 sweeps confirm): "
             + summ(topv)},
            {"name": "optimize.twin_calibrated_material_vs_cem70", "value":
             round(float(np.nanmean(cal)) * 100, 1) if np.isfinite(cal).any() else "not run",
             "unit": "%", "target": "-", "note": "the model's subject material chosen from a "
             "grid by its render of the model sweep (TwinConfig.calibrate): " + summ(cal)}]


def main(argv) -> None:
    what = argv[1] if len(argv) > 1 else "table"
    if what == "batch":
        batch()
    elif what == "batch-calibrated":
        batch(MANIFEST_CAL, OUT_CAL)
    elif what == "ablate":
        ablate()
    else:
        for row in table():
            print(row)


if __name__ == "__main__":
    main(sys.argv)
