#!/usr/bin/env bash
# RUS paper Table II, in simulation: probe plans from three reconstructions of the leg
# phantom -- constant sweeps 0.18 m and 0.36 m above the subject's top and the BO-optimised
# sweep -- for each leg and 5 phantom seeds, measured against the phantom's ground truth
# (vessel coverage of the plan). The rows are recipes/usplan_table2.csv (`scan --job rus`
# rows with the optimiser and side set), run by `surfcli batch` on WORKERS Dask workers.
# --resume: after an interruption only the unfinished rows run.
# Usage: recipes/usplan_table2.sh [OUT]
set -euo pipefail
OUT=${1:-runs/table2}
S=${SURFCLI:-.venv/bin/surfcli}
PY=${PY:-.venv/bin/python}
$S batch recipes/usplan_table2.csv --out "$OUT" --workers "${WORKERS:-2}" --resume ${SCHEDULER:+--scheduler "$SCHEDULER"} >/dev/null || true
$PY - "$OUT" <<'PY'
import csv, sys, pathlib, math, statistics
out = pathlib.Path(sys.argv[1])
res = list(csv.DictReader((out / "results.csv").open()))
num = lambda v: float(v) if v not in ("", None) else math.nan  # noqa: E731
print("TABLE II  Probe plans from three reconstructions (surfcli, simulated d435i, 5 seeds)")
print(f"{'reconstruction':<12} {'side':<6} {'ok/rows':>8} {'coverage mean':>14} {'min':>6} {'score mean':>11}")
for name in ("low", "high", "optimised"):
    for side in ("left", "right"):
        rows = [r for r in res if r["id"].startswith(f"{name}-{side}-")]
        ok = [r for r in rows if r["status"] == "ok"]
        cov = [num(r.get("vessel_coverage")) for r in ok]
        sc = [num(r.get("score")) for r in ok]
        f = lambda xs, g: f"{g(xs):.3f}" if xs else "n/a"  # noqa: E731
        print(f"{name:<12} {side:<6} {len(ok):>4}/{len(rows):<3} {f(cov, statistics.mean):>14} "
              f"{f(cov, min):>6} {f(sc, statistics.mean):>11}")
PY
