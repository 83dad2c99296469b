"""``surfcli scan --job rus`` end to end on the default leg phantom: the paper's CEM settings
(7 epochs x 10 agents) against the 5-minute target, and ``--quick`` against 1 minute; and the
wound job (``--quick``). Each is one run of the command as a user types it (a fresh process,
imports included); the load average is recorded because the machine is shared, and the CPU
seconds of the command and its workers beside the wall time (the wall time on an idle 2-core
machine is about CPU / parallelism; under load only the CPU seconds compare).
``BENCH_SCAN_ONLY=rus_quick`` (a comma list of row labels) runs those rows alone."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path


def _scan(root: Path, *args: str) -> tuple[float, dict]:
    import resource

    t0 = time.perf_counter()
    c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    p = subprocess.run([sys.executable, "-m", "surfcli", "scan", str(root), *args, "--json"],
                       capture_output=True, text=True)
    wall = time.perf_counter() - t0
    c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    _scan.cpu_s = (c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime)
    if p.returncode != 0:
        raise RuntimeError(f"scan failed: {p.stderr.strip().splitlines()[-1:]}")
    return wall, json.loads(p.stdout.strip().splitlines()[-1])


def _steps(summary: dict) -> str:
    return ", ".join(f"{s['name']} {s['seconds']:.1f}" for s in summary["steps"])


KEEP = Path(__file__).resolve().parents[1] / "runs" / "bench-scan"
"""The runs are kept here (git-ignored): bench_scan_vs_constant re-sweeps the paper-CEM run's
best trajectory against constant heights."""


def run() -> list[dict]:
    import shutil

    rows = []
    shutil.rmtree(KEEP, ignore_errors=True)
    KEEP.mkdir(parents=True)
    only = os.environ.get("BENCH_SCAN_ONLY")  # e.g. rus_quick: that row alone
    for label, args, target in (("rus_quick", ["--job", "rus", "--quick"], "< 60"),
                                ("rus_paper_cem", ["--job", "rus"], "< 300"),
                                ("wound_quick", ["--job", "wound", "--quick"], "-")):
        if only and label not in only.split(","):
            continue
        load0 = os.getloadavg()[0]
        wall, s = _scan(KEEP / label, *args)
        load = os.getloadavg()[0]
        res = s["summary"]
        key = (f"best score {res.get('optimize_best_score', 0):.4f} in "
               f"{res.get('optimize_sweeps')} sweeps, final score {res.get('score', 0):.4f}, "
               f"F {res.get('fscore', 0):.3f}, vessel coverage {res.get('vessel_coverage')}"
               if "rus" in label else
               f"{res.get('views')} views ({res.get('stop_reason')}), accuracy "
               f"{res.get('accuracy_mean_mm', 0):.3f} mm, F {res.get('fscore', 0):.3f}")
        rows.append({"name": f"scan.{label}", "value": round(wall, 1), "unit": "s",
                     "target": target,
                     "note": f"seed 0, report included; {key}; steps (s): {_steps(s)}; "
                             f"CPU {_scan.cpu_s:.1f} s (the command and its workers); "
                             f"load average {load0:.1f} before, {load:.1f} after, on "
                             f"{os.cpu_count()} cores"})
    return rows
