"""Is a change performance-neutral? Time the same commands on two commits of surfcli, side by
side and interleaved (A, B, A, B, ...), each in a fresh process, and print the medians and
the ratio B / A per command, with the load average.

Usage::

    python bench/compare_commits.py BASE NEW [--repeats 3] [--out FILE.md]

Each commit is checked out into a temporary git worktree and run with this checkout's
Python environment (``PYTHONPATH`` set to the worktree), so both sides share every library.
The commands are the scan jobs on the simulated default, whose every stage runs, plus
whole-command ``localize`` and ``register`` on the real captures in ``../shared/data/pcl``
when present. A step's own time comes from ``scan/state.json``. Writes nothing in the
repository (``--out`` aside)."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PCL = REPO.parent / "shared" / "data" / "pcl"


def _worktree(commit: str, root: Path) -> Path:
    path = root / commit[:10]
    subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(path), commit],
                   check=True, capture_output=True)
    return path


def _commands() -> list[tuple[str, list[str]]]:
    cmds = [("scan rus --quick", ["scan", "{run}", "--job", "rus", "--quick", "--seed", "0"]),
            ("scan wound --quick", ["scan", "{run}", "--job", "wound", "--quick", "--seed",
                                    "0"])]
    mug = PCL / "table_scene_mug_stereo_textured.pcd"
    if mug.is_file():
        cmds.append(("localize --input mug", ["localize", "{run}", "--input", str(mug)]))
    return cmds


def _time(tree: Path, args: list[str], run: Path) -> tuple[float, dict]:
    env = {**os.environ, "PYTHONPATH": str(tree), "SURFCLI_QUIET": "1"}
    argv = [a.replace("{run}", str(run)) for a in args]
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "surfcli", *argv], capture_output=True,
                       text=True, env=env, cwd=str(run.parent))
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"{tree.name}: surfcli {' '.join(argv)} exited {p.returncode}: "
                           f"{p.stderr.strip().splitlines()[-1:]}")
    steps = {}
    state = run / "scan" / "state.json"
    if state.is_file():
        for s in json.loads(state.read_text()).get("steps", []):
            if s.get("seconds") is not None:
                steps[s["name"]] = s["seconds"]
    return wall, steps


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("base")
    ap.add_argument("new")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="compare-commits-"))
    trees = {"A": _worktree(a.base, tmp), "B": _worktree(a.new, tmp)}
    load0 = os.getloadavg()[0]
    walls: dict[tuple[str, str], list[float]] = {}
    steps: dict[tuple[str, str, str], list[float]] = {}
    try:
        for name, args in _commands():
            for i in range(a.repeats):
                for side in ("A", "B") if i % 2 == 0 else ("B", "A"):
                    run = tmp / f"run-{side}-{i}"
                    shutil.rmtree(run, ignore_errors=True)
                    w, st = _time(trees[side], args, run)
                    walls.setdefault((name, side), []).append(w)
                    for k, v in st.items():
                        steps.setdefault((name, k, side), []).append(v)
                    print(f"{name} [{side}] {w:.2f} s", file=sys.stderr)
    finally:
        for t in trees.values():
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(t)],
                           capture_output=True)
    med = statistics.median
    lines = [f"A = {a.base}, B = {a.new}; medians of {a.repeats} interleaved runs; load "
             f"average {load0:.1f} before, {os.getloadavg()[0]:.1f} after, "
             f"{os.cpu_count()} cores", "",
             "| command or step | A (s) | B (s) | B / A | runs A | runs B |",
             "| --- | --- | --- | --- | --- | --- |"]
    for name, _ in _commands():
        wa, wb = walls[(name, "A")], walls[(name, "B")]
        lines.append(f"| {name} (whole command) | {med(wa):.2f} | {med(wb):.2f} | "
                     f"{med(wb) / med(wa):.3f} | {', '.join(f'{x:.1f}' for x in wa)} | "
                     f"{', '.join(f'{x:.1f}' for x in wb)} |")
        for (n, k, side), va in sorted(steps.items()):
            if n != name or side != "A" or (n, k, "B") not in steps:
                continue
            vb = steps[(n, k, "B")]
            lines.append(f"| {name}: {k} | {med(va):.2f} | {med(vb):.2f} | "
                         f"{med(vb) / max(med(va), 1e-9):.3f} | "
                         f"{', '.join(f'{x:.1f}' for x in va)} | "
                         f"{', '.join(f'{x:.1f}' for x in vb)} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        Path(a.out).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
