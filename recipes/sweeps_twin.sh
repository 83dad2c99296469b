#!/usr/bin/env bash
# The twin optimiser's sweeps-to-target study: recipes/sweeps_twin.csv (3 shapes x 5 seeds of
# the registered study, hard runs first, then the top-view-model ablation on the five hardest)
# as a batch into OUT (default runs/sweeps_twin), each chosen trajectory swept again on the
# same 8 fresh noise seeds as recipes/sweeps_to_target.csv; then per run the twin's own choice
# with no confirmation sweep on the same seeds and the model's geometric error; then the
# per-run table (stderr) and the bench rows. --resume semantics: finished rows are kept.
set -euo pipefail
export SWEEPS_TWIN_OUT=${1:-runs/sweeps_twin}
PY=${PY:-.venv/bin/python}
nice -n 10 "$PY" bench/sweeps_twin_study.py batch
# the calibrated-material ablation on the five hardest runs (recipes/sweeps_twin_calibrated.csv)
SWEEPS_TWIN_CAL_OUT=${2:-runs/sweeps_twin_calibrated} nice -n 10 "$PY" bench/sweeps_twin_study.py batch-calibrated
nice -n 10 "$PY" bench/sweeps_twin_study.py ablate
SWEEPS_TWIN_CAL_OUT=${2:-runs/sweeps_twin_calibrated} "$PY" bench/sweeps_twin_study.py table
