"""The twin optimiser's sweeps-to-target rows (<= 10 robot sweeps against CEM 70 on the
registered study's 3 shapes x 5 seeds, 8 fresh noise seeds per chosen trajectory) from the
batch that ``recipes/sweeps_twin.sh`` leaves in ``runs/sweeps_twin/`` (about an hour of 2
cores: too long for ``make bench``). Each row's note says how many runs the folder holds;
without any, one row says so."""

from __future__ import annotations

import sys
from pathlib import Path


def run() -> list[dict]:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import sweeps_twin_study as st

    rows = st.table()
    return rows or [{"name": "optimize.twin10_vs_cem70_fresh_noise_mean", "value": "not run",
                     "unit": "%", "target": ">= 99",
                     "note": f"no finished runs in {st.OUT}: run recipes/sweeps_twin.sh"}]
