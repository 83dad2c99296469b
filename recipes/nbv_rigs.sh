#!/usr/bin/env bash
# NBV wound recording per rig and phantom: the pressure, venous and undercut wounds, each
# recorded with the PhoXi M and with the D435i on the UR5e, 5 phantom seeds each
# (recipes/nbv_rigs.csv: `scan --job wound` rows), run by `surfcli batch` on WORKERS Dask
# workers; then per rig x phantom the views, the accuracy and the stop reasons.
# --resume: after an interruption only the unfinished rows run.
# Usage: recipes/nbv_rigs.sh [OUT]
set -euo pipefail
OUT=${1:-runs/nbv_rigs}
S=${SURFCLI:-.venv/bin/surfcli}
PY=${PY:-.venv/bin/python}
$S batch recipes/nbv_rigs.csv --out "$OUT" --workers "${WORKERS:-2}" --resume ${SCHEDULER:+--scheduler "$SCHEDULER"} >/dev/null || true
$PY - "$OUT" <<'PY'
import csv, sys, pathlib, math, statistics, collections
out = pathlib.Path(sys.argv[1])
res = list(csv.DictReader((out / "results.csv").open()))
num = lambda v: float(v) if v not in ("", None) else math.nan  # noqa: E731
print(f"{'phantom':<15} {'sensor':<8} {'ok/rows':>8} {'views':>6} {'acc mean mm':>12} {'acc max mm':>11}  stop reasons")
for ph in ("wound-pressure", "wound-venous", "wound-undercut"):
    for sensor in ("phoxi-m", "d435i"):
        rows = [r for r in res if r["id"].startswith(f"{ph}-{sensor}-")]
        ok = [r for r in rows if r["status"] == "ok"]
        acc = [num(r.get("accuracy_mean_mm")) for r in ok]
        views = [num(r.get("views")) for r in ok]
        stops = collections.Counter(r.get("stop_reason") or r["status"] for r in rows)
        f = lambda xs, g, p=3: f"{g(xs):.{p}f}" if xs else "n/a"  # noqa: E731
        print(f"{ph:<15} {sensor:<8} {len(ok):>4}/{len(rows):<3} {f(views, statistics.mean, 1):>6} "
              f"{f(acc, statistics.mean):>12} {f(acc, max):>11}  "
              + ", ".join(f"{k} x{v}" for k, v in stops.items()))
PY
