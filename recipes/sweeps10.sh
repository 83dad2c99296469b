#!/usr/bin/env bash
# The few-sweep study: the replay optimiser (10 robot sweeps) against the paper's CEM (70) and
# the paper's 26.5 cm constant sweep, on 3 shapes (leg, cylinders r 4.5 and 8 cm) x 5 seeds,
# each chosen trajectory swept again on REEVAL (8) fresh noise seeds; ablations: the prior alone
# (the 4-sweep lattice's best constant), no replayed evaluations (BO after the same lattice);
# VARIANTS=replay,noreplay,fullfi adds every replay at full fidelity. Results are cached per run
# in runs/sweeps10/ (delete a file to redo it); the last command prints the per-run table (with
# the share of CEM's gain over 26.5 cm each method recovers) and the summary rows.
set -euo pipefail
export SHAPES=${SHAPES:-leg,cyl45,cyl80} SEEDS=${SEEDS:-5} REEVAL=${REEVAL:-8} STEP=${STEP:-0.04}
export VARIANTS=${VARIANTS:-replay,noreplay}
PY=${PY:-.venv/bin/python}
nice -n 10 "$PY" bench/sweeps10_study.py cem
nice -n 10 "$PY" bench/sweeps10_study.py replay
"$PY" bench/sweeps10_study.py table
