#!/usr/bin/env bash
# RUS Table I with the sensor noise averaged: cylinders r 4.5 / 5.5 / 8 cm, constant heights
# 0.17-0.35 m every 2 cm plus 26.5 cm, T1_NOISE (5) noise samples per height (sweep step
# T1_STEP = 2 cm, as recipes/table1.sh), mean and 95 % t interval; the optimum is stated
# only where its interval clears the others'. Resumable (one JSON per radius x seed in OUT).
set -euo pipefail
OUT=${1:-runs/table1_noise}
PY=${PY:-.venv/bin/python}
nice -n "${NICE:-10}" "$PY" bench/bench_optimize_gain.py table1 "$OUT"
"$PY" bench/gain_tables.py table1 "$OUT"
