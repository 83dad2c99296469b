#!/usr/bin/env bash
# The main job on the simulated default (README quick start): `surfcli scan` of a leg phantom
# with the RUS paper's CEM settings (7 epochs x 10 agents; about 2 minutes on 2 cores), then
# the report. Run it again and it resumes (a finished scan only reports where it is).
# QUICK=1 uses the demonstration settings (about a minute).
set -euo pipefail
RUN=${1:-runs/demo}
S=${SURFCLI:-.venv/bin/surfcli}
SEED=${SEED:-0}
if [ -f "$RUN/scan/state.json" ]; then
  $S scan "$RUN" --resume
else
  $S scan "$RUN" --job rus --phantom leg --seed "$SEED" ${QUICK:+--quick}
fi
echo "report:    $RUN/report.html (open it in a browser; it works offline)"
echo "run:       $RUN (manifest: $RUN/run.json; steps: $RUN/scan/state.json)"
