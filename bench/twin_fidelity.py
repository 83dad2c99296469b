"""How well the twin's score landscape tracks the real one, on one finished run of the twin
study: ``N`` trajectories drawn uniformly from the coefficient box (seeded), each swept
``K`` times on the real (phantom) scene and ``K`` times on the run's model
(``optimize/twin/``), on separate noise seeds; the correlation of the per-trajectory means and
the mean offset. The phantom is used here to measure the model, never by the method.

    python bench/twin_fidelity.py RUN_DIR [N] [K]
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main(argv) -> None:
    from concurrent.futures import ProcessPoolExecutor

    from scipy.stats import pearsonr, spearmanr

    from surfcli.rus.optimize import _evaluate_star, _worker_init
    from sweeps_twin_study import _task

    run = Path(argv[1])
    n = int(argv[2]) if len(argv) > 2 else 16
    k = int(argv[3]) if len(argv) > 3 else 2
    task, body = _task(run)
    lo, hi = task.height_range_m
    w = hi - lo
    box_lo, box_hi = np.array([lo, -w / 2, -w / 2, -w / 2, -w / 2]), \
        np.array([hi, w / 2, w / 2, w / 2, w / 2])
    rng = np.random.default_rng(12345)
    X = box_lo + rng.random((n, 5)) * (box_hi - box_lo)
    model = dataclasses.replace(task, scene_dir=str(run / "optimize" / "twin"))
    jobs = [(t, x, 30_000 + 100 * i + j) for i, x in enumerate(X) for t in (task, model)
            for j in range(k)]
    with ProcessPoolExecutor(2, initializer=_worker_init) as pool:
        s = np.array([r.get("score", np.nan) for r in pool.map(_evaluate_star, jobs)], float)
    s = s.reshape(n, 2, k).mean(axis=2)
    ok = np.all(np.isfinite(s), axis=1)
    real, twin = s[ok, 0], s[ok, 1]
    out = {"run": run.name, "trajectories": int(ok.sum()), "sweeps_each": k,
           "pearson": float(pearsonr(real, twin)[0]), "spearman": float(spearmanr(real, twin)[0]),
           "offset_twin_minus_real": float((twin - real).mean()),
           "real_sd_over_trajectories": float(real.std()), "twin_sd_over_trajectories":
           float(twin.std()), "real": real.tolist(), "twin": twin.tolist()}
    (run / "twin_fidelity.json").write_text(json.dumps(out, indent=1))
    print(json.dumps({k_: v for k_, v in out.items() if k_ not in ("real", "twin")}))


if __name__ == "__main__":
    main(sys.argv)
