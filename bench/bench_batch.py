"""``surfcli batch``: 8 quick wound scans and 8 quick RUS scans on a 2-worker LocalCluster
against the same rows one after another in one process (``--workers 0``), the scheduling overhead of a task (noop rows),
and the memory of a worker. Each batch is one run of the command as a user types it (a fresh
process, imports and the cluster's start included); the load average is recorded because the
machine is shared. ``BENCH_BATCH_ROWS`` (default 8) sets the number of scan rows;
``BENCH_BATCH_REPS`` (default 3) the number of (one process, 2 workers) pairs, run one after
the other (A B A B) so that a change of the machine's speed shows as a spread between the pairs'
ratios instead of moving the one ratio (the value is the median pair's); a discarded one-row
run warms the caches first."""

from __future__ import annotations

import csv
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _batch(manifest: Path, out: Path, *args: str) -> tuple[float, dict]:
    """Wall of one ``surfcli batch`` command; its CPU (user + system of the command and every
    process it waited for) is in the returned summary's ``cpu_s``."""
    t0, c0 = time.perf_counter(), _children_cpu()
    p = subprocess.run([sys.executable, "-m", "surfcli", "batch", str(manifest), "--out",
                        str(out), *args, "--json"], capture_output=True, text=True,
                       env={**os.environ, "SURFCLI_QUIET": "1"})
    wall = time.perf_counter() - t0
    if p.returncode not in (0, 1):
        raise RuntimeError(f"batch failed: {p.stderr.strip().splitlines()[-1:]}")
    return wall, {**json.loads(p.stdout.strip().splitlines()[-1]),
                  "cpu_s": _children_cpu() - c0}


def _write(path: Path, rows: list[dict]) -> Path:
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return path


def _rows(out: Path) -> list[dict]:
    return list(csv.DictReader((out / "results.csv").open()))


def run() -> list[dict]:
    n = int(os.environ.get("BENCH_BATCH_ROWS", 8))
    root = Path(tempfile.mkdtemp(prefix="bench-batch-"))
    load = lambda: f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"  # noqa
    out: list[dict] = []

    # 1. n quick scans, seeds 0..n-1, one after another in one process and on 2 workers:
    # the wound scan (a phantom, one nbv view, eval: ~4 s a row, so the cluster's start and
    # each worker's first row weigh) and the RUS scan (~35 s a row, the quick scan of the
    # README); BENCH_BATCH_JOBS picks (default both)
    jobs = os.environ.get("BENCH_BATCH_JOBS", "scan-wound,scan-rus").split(",")
    for job in jobs:
        extra = {"max_views": 1} if job == "scan-wound" else {}
        tag = "wound" if job == "scan-wound" else "rus"
        scans = _write(root / f"{tag}.csv", [{"id": f"{tag[0]}{s}", "job": job, "seed": s,
                                              "quick": "true", **extra} for s in range(n)])
        # a discarded one-row run first: the first process after a change pays for cold
        # caches (the page cache of the imports, numba's cache), which would count against
        # the one process of the first pair only
        _batch(_write(root / f"{tag}-warm.csv", [{"id": "w", "job": job, "seed": 0,
                                                  "quick": "true", **extra}]),
               root / f"{tag}-warm", "--workers", "0")
        l0 = load()
        pairs = []  # (serial wall, its summary, parallel wall, its summary), A B A B
        for rep in range(int(os.environ.get("BENCH_BATCH_REPS", 3))):
            serial, s1 = _batch(scans, root / f"{tag}-serial{rep}", "--workers", "0")
            par, s2 = _batch(scans, root / f"{tag}-par{rep}", "--workers", "2")
            pairs.append((serial, s1, par, s2))
        ratios = [p / s for s, _, p, _ in pairs]
        k = sorted(range(len(pairs)), key=lambda i: ratios[i])[len(pairs) // 2]
        serial, s1, par, s2 = pairs[k]  # the median pair (of an even count the upper middle)
        ok = all(a["ok"] == b["ok"] == n for _, a, _, b in pairs)
        ser_rows, par_rows = _rows(root / f"{tag}-serial{k}"), _rows(root / f"{tag}-par{k}")
        task_s = sorted(float(r["seconds"]) for r in ser_rows)
        par_s = sorted(float(r["seconds"]) for r in par_rows)
        drop = ("seconds", "worker", "worker_rss_mb", "attempts")

        def results(name: str) -> list[dict]:  # a batch's rows without timings and placement
            return [{c: v for c, v in r.items() if c not in drop} for r in _rows(root / name)]

        same = all(results(f"{tag}-{mode}{i}") == results(f"{tag}-serial0")
                   for i in range(len(pairs)) for mode in ("serial", "par"))
        spread = ", ".join(f"{r:.3f} ({p:.0f} s / {s:.0f} s)"
                           for r, (s, _, p, _) in zip(ratios, pairs))
        name = "batch.scan_rows_2_workers_vs_serial" if tag == "wound" else \
            "batch.rus_scan_rows_2_workers_vs_serial"
        # the target is the quick RUS scan's (README); a wound row's work is a few seconds,
        # most of it in threads one process already spreads over both cores: reported
        out.append({"name": name, "value": round(par / serial, 3), "unit": "ratio",
                    "target": "<= 0.6" if tag == "rus" else "reported",
                    "note": f"{n} {job} --quick rows{' (max_views 1)' if extra else ''}, seeds "
                            f"0-{n - 1}: the median of {len(pairs)} (one process, 2 workers) "
                            f"pairs run one after the other, each pair's ratio (2 workers / one "
                            f"process): {spread}; the median pair: "
                            f"2 workers {par:.1f} s, one process {serial:.1f} s "
                            f"(the whole command each); a row: median {task_s[n // 2]:.1f} s "
                            f"in one process, {par_s[n // 2]:.1f} s on a worker (two processes "
                            f"share the memory bus); the one process used "
                            f"{s1['cpu_s'] / serial:.2f} cores on average (CPU {s1['cpu_s']:.0f}"
                            f" s: Embree and Open3D threads), so 2 workers cannot go below "
                            f"{s1['cpu_s'] / serial / 2:.2f}; all rows ok: {ok}; results equal: {same}; "
                            f"{l0} before, {load()} after"})
        if tag == "wound" or len(jobs) == 1:
            rss = [float(r["worker_rss_mb"]) for r in par_rows if r["worker_rss_mb"]]
            out.append({"name": "batch.worker_peak_rss", "value": round(max(rss)), "unit": "MB",
                        "target": "-",
                        "note": f"peak resident memory of a worker process over its rows "
                                f"({job} quick; ru_maxrss), max over the "
                                f"{len(set(r['worker'] for r in par_rows))} workers; one "
                                f"process running all {n} rows: "
                                f"{max(float(r['worker_rss_mb']) for r in ser_rows):.0f} MB"})

    # 2. scheduling overhead: noop rows, the difference of 200 and 20 rows (so the cluster's
    # start and the imports cancel), per row and per worker slot
    import shutil
    import statistics

    walls = {}
    for k in (20, 200):  # median of 3: the cluster's start varies by seconds on a busy machine
        m = _write(root / f"noop{k}.csv", [{"id": f"n{i}", "job": "noop"} for i in range(k)])
        ts = []
        for _ in range(3):
            shutil.rmtree(root / f"noop{k}", ignore_errors=True)
            ts.append(_batch(m, root / f"noop{k}", "--workers", "2")[0])
        walls[k] = statistics.median(ts)
    per = max(0.0, (walls[200] - walls[20]) / 180)
    inside = sorted(float(r["seconds"]) for r in _rows(root / "noop200"))
    out.append({"name": "batch.noop_overhead_per_task", "value": round(per * 2 * 1e3, 1),
                "unit": "ms", "target": "<= 50",
                "note": f"wall per noop row x 2 workers (the cost a row adds to a worker's time): "
                        f"200 rows {walls[200]:.1f} s, 20 rows {walls[20]:.1f} s (medians of 3; "
                        f"upper bound with the cluster's start and imports charged to the rows: "
                        f"{walls[200] / 200 * 2 * 1e3:.0f} ms); inside the "
                        f"task (run directory, two batch.json writes) median "
                        f"{inside[len(inside) // 2] * 1e3:.1f} ms; {load()}"})
    return out
