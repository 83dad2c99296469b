"""Issue 7's must-hold through the user's own pipeline: the sweep that ``surfcli scan``'s CEM
chose against constant-height sweeps (the RUS paper's Table II rows h = 0.17 and 0.35 m and
heights between), each captured, composed, scored and evaluated against the phantom exactly
as a user would (``capture --trajectory`` → ``register`` → ``score`` → ``eval``), for several
sensor-noise seeds so that a difference can be told from noise.

Environment: ``BENCH_SCAN_RUN`` names a finished ``surfcli scan --job rus`` run (its
``optimize/best.json``); by default the paper-CEM run that ``bench_scan`` just kept in
``runs/bench-scan/rus_paper_cem``, else one is made (the paper's CEM, ~4 min). ``BENCH_NOISE_SEEDS``
(default 3).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HEIGHTS = (0.17, 0.22, 0.265, 0.30, 0.35)


def _trajectory_file(path: Path, task: dict, coeffs, hr) -> Path:
    from surfcli.rus.sweep_trajectory import plan_sweep
    from surfcli.runs.jsonio import write_json

    plan = plan_sweep(np.asarray(coeffs, float), tuple(task["start_xy"]), tuple(task["end_xy"]),
                      float(task["z_ref_m"]), float(task["step_m"]), hr)
    return write_json(path, "trajectory", 1, {
        "frame": "scene", "units": "m",
        "poses": [{"index": i, "scene_T_cam": T} for i, T in enumerate(plan.scene_T_cam)]})


def _measure(run: Path, scene: str, traj: Path, name: str, seed: int) -> tuple[float, float]:
    from surfcli.jobs.engine import invoke

    R = str(run)
    invoke("capture", [R, "--scene", scene, "--trajectory", str(traj), "--seed", str(seed),
                       "--name", name, "--overwrite"])
    invoke("register", [R, "--capture", name, "--method", "stitch", "--seed", str(seed)])
    invoke("score", [R, "--capture", name, "--seed", str(seed), "--no-figure"])
    invoke("eval", [R, "--scene", scene, "--capture", name, "--seed", str(seed), "--no-figure"])
    s = json.loads((run / "score" / f"{name}.json").read_text())["score"]
    f = json.loads((run / "eval" / f"{name}.json").read_text())["fscore"]
    return float(s), float(f)


def run() -> list[dict]:
    t0 = time.perf_counter()
    seeds = range(1, 1 + int(os.environ.get("BENCH_NOISE_SEEDS", "3")))
    with tempfile.TemporaryDirectory() as tmp:
        kept = Path(__file__).resolve().parents[1] / "runs" / "bench-scan" / "rus_paper_cem"
        src = os.environ.get("BENCH_SCAN_RUN") or (str(kept) if (
            kept / "optimize" / "best.json").exists() else None)
        if not src:
            src = str(Path(tmp) / "scan")
            p = subprocess.run([sys.executable, "-m", "surfcli", "scan", src, "--job", "rus",
                                "--no-report"], capture_output=True, text=True)
            if p.returncode:
                raise RuntimeError(p.stderr.strip().splitlines()[-1])
        src = Path(src)
        opt = json.loads((src / "optimize" / "optimize.json").read_text())
        task = opt["config"]["task"]
        scene = task["scene_dir"]
        best = json.loads((src / "optimize" / "best.json").read_text())
        work = Path(tmp) / "cmp"
        import shutil

        shutil.copytree(src, work, ignore=shutil.ignore_patterns("report.html"))
        trajs = {"optimised": work / "optimize" / "best.json"}
        for h in HEIGHTS:
            trajs[f"h{h:.3f}"] = _trajectory_file(work / f"const_{h:.3f}.json", task,
                                                  [h, 0, 0, 0, 0], (0.17, 0.35))
        res: dict[str, list[tuple[float, float]]] = {}
        for label, traj in trajs.items():
            res[label] = [_measure(work, scene, traj, f"{label.replace('.', '_')}_s{s}", s)
                          for s in seeds]
    load = os.getloadavg()[0]
    mean = {k: np.mean(v, axis=0) for k, v in res.items()}
    sd = {k: np.std(v, axis=0, ddof=1) if len(v) > 1 else np.zeros(2) for k, v in res.items()}
    consts = [k for k in res if k != "optimised"]
    best_s = max(consts, key=lambda k: mean[k][0])
    best_f = max(consts, key=lambda k: mean[k][1])
    table = "; ".join(f"{k}: score {mean[k][0]:.4f}±{sd[k][0]:.4f}, F {mean[k][1]:.4f}±"
                      f"{sd[k][1]:.4f}" for k in res)
    hs = f"{best['heights_m'][0]:.3f}" if best.get("heights_m") else "?"
    common = (f"{len(seeds)} noise seeds each; capture --trajectory -> register stitch -> "
              f"score -> eval (tau 2 mm) of the leg phantom; optimised = scan's CEM best.json "
              f"(h {min(best['heights_m']):.3f}-{max(best['heights_m']):.3f} m, first {hs})")
    return [
        {"name": "scan_vs_constant.score_minus_best_constant",
         "value": round(float(mean["optimised"][0] - mean[best_s][0]), 4), "unit": "score",
         "target": "> 0", "note": f"best constant by score: {best_s}; {common}; {table}"},
        {"name": "scan_vs_constant.fscore_minus_best_constant",
         "value": round(float(mean["optimised"][1] - mean[best_f][1]), 4), "unit": "F-score",
         "target": "> 0",
         "note": f"best constant by F: {best_f}; optimised minus h0.170: "
                 f"{mean['optimised'][1] - mean['h0.170'][1]:+.4f}, minus h0.350: "
                 f"{mean['optimised'][1] - mean['h0.350'][1]:+.4f}; "
                 f"{time.perf_counter() - t0:.0f} s; load average {load:.1f}"},
    ]
