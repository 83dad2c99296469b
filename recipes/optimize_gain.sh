#!/usr/bin/env bash
# Is the sweep optimisation worth its sweeps? (docs/optimize.md, "What the optimised sweep
# gains"). Per shape x seed: the paper's 26.5 cm constant, the best constant (chosen on
# separate noise), BO (20) and CEM, each chosen trajectory swept again on GAIN_FRESH (8) fresh
# noise seeds, with the ground-truth F-score and (legs) the probe plan's vessel coverage;
# then the table of gains over 26.5 cm with 95 % intervals and the share of CEM's gain.
# Resumable: every unit of work is a JSON file in OUT; a second run only does what is missing.
# Knobs: bench/bench_optimize_gain.py (GAIN_SHAPES, GAIN_SEEDS, GAIN_FRESH, GAIN_STEP,
# GAIN_CEM, GAIN_METHODS, WORKERS). Cost: docs/optimize.md.
set -euo pipefail
OUT=${1:-runs/optimize_gain}
PY=${PY:-.venv/bin/python}
nice -n "${NICE:-10}" "$PY" bench/bench_optimize_gain.py gain "$OUT"
"$PY" bench/gain_tables.py gain "$OUT"
