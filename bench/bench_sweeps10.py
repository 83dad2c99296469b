"""The few-sweep study's rows (the replay optimiser, 10 sweeps, against CEM 70 and the 26.5 cm
constant, with the share of CEM's gain recovered) from the per-run results that
``recipes/sweeps10.sh`` caches in ``runs/sweeps10/`` (1-2 h of 2 cores: too long for
``make bench``). Each row's note says how many runs the cache holds; without any, one row says
so."""

from __future__ import annotations

import sys
from pathlib import Path


def run() -> list[dict]:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import sweeps10_study as st

    rows = st.table()
    return rows or [{"name": "optimize.replay10_vs_cem70_fresh_noise_mean", "value": "not run",
                     "unit": "%", "target": ">= 99",
                     "note": f"no cached runs in {st.OUT}: run recipes/sweeps10.sh"}]
