#!/usr/bin/env bash
# issue 7 item 6, the full study: BO (20 sweeps, noise-aware) vs the paper's CEM (7 x 10 = 70
# sweeps) on 3 phantom shapes (leg, cylinders of 4.5 and 8 cm radius) x 5 seeds, each seed its
# own phantom and sensor noise. The primary figure: each optimiser's chosen trajectory swept
# again on REEVAL (8) fresh noise seeds, BO/CEM per run and the mean over the runs (target
# >= 99 %); also the in-loop BO sweeps to 99 % of CEM's best, per run and mean.
# About 15x the `make bench` budget (~1-2.5 h on 2 shared cores). Prints the bench rows.
set -euo pipefail
OUT=${1:-runs/sweeps_to_target.md}
mkdir -p "$(dirname "$OUT")"
BENCH_OPT_SHAPES=${SHAPES:-leg,cyl45,cyl80} BENCH_OPT_SEEDS=${SEEDS:-5} BENCH_OPT_CONSTANT=0 \
  BENCH_OPT_REEVAL=${REEVAL:-8} BENCH_OPT_STEP=${STEP:-0.04} \
  .venv/bin/python bench/run.py --only optimize --out "$OUT"
cat "$OUT"
