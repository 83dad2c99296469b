"""The RUS job on adult-sized bodies (docs/placement.md): ``surfcli scan --job rus --quick``
on the ``adult-leg`` phantom for pelvis-to-knee lengths × placement offsets × arms, each
against the same body swept by a free mount over the same extent.

Per case: exit code, the sweep's extent and length, the placement step's move, the final
score, the vessel coverage of the probe plan, and the score of the free-mount scan (its
``--sweep-extent`` set to what the arm's scan chose, so both sweep the same region).

The full matrix is 3 lengths × 5 placements × 2 arms (30 arm scans + one free scan per body
and extent, a few minutes each): run it with ``python bench/bench_placement.py --root DIR
--jobs 2 [--robots ur3e] [--only-length 0.65] [--section docs/benchmarks.md]``. ``--jobs N``
runs N cases at once (each its arm scan, then its free scan), the table keeps the case
order; ``--root`` keeps the run directories, and a case whose scans are complete there is
read, not re-run; ``--section`` writes the matrix as the ``placement`` section of the
benchmarks report. The bench driver (``bench/run.py``) runs a reduced matrix
(``QUICK_CASES``) in a temporary folder.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

LENGTHS = (0.45, 0.55, 0.65)
OFFSETS = ((0.0, 0.0), (0.15, 0.0), (-0.15, 0.0), (0.0, 0.15), (0.0, -0.15))
ROBOTS = ("ur3e", "ur5e")
QUICK_CASES = ((0.65, 0.15, 0.0, "ur3e"), (0.45, -0.15, 0.0, "ur3e"), (0.55, 0.0, 0.15, "ur3e"))
TORSO_WIDTH = 0.44


def _surfcli(*args: str) -> tuple[int, dict]:
    p = subprocess.run([sys.executable, "-m", "surfcli", *args, "--json"],
                       capture_output=True, text=True)
    try:
        out = json.loads(p.stdout) if p.stdout.strip() else {}
    except json.JSONDecodeError:
        out = {}
    return p.returncode, out


def _read(path: Path) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}


def phantom(root: Path, length: float, dx: float, dy: float, seed: int = 0) -> int:
    """The case's scene folder (made once, shared by the arms and the free mount)."""
    scene = root / f"scene_{length}_{dx}_{dy}"
    if scene.exists():
        return 0
    rc, _ = _surfcli("sim", "phantom", "adult-leg", "--leg-length", str(length),
                     "--torso-width", str(TORSO_WIDTH), "--offset-x", str(dx),
                     "--offset-y", str(dy), "--seed", str(seed), "--out", str(scene))
    return rc


def _state_rc(run: Path) -> int | None:
    """The exit code a scan's ``state.json`` implies: 0 complete, 1 a step failed, None
    not run (or still running)."""
    state = _read(run / "scan" / "state.json")
    steps = state.get("steps", [])
    if steps and all(st.get("status") == "done" for st in steps):
        return 0
    return 1 if any(st.get("status") == "failed" for st in steps) else None


def case(root: Path, length: float, dx: float, dy: float, robot: str, seed: int = 0,
         scan: bool = True) -> dict:
    """One body, scanned by ``robot`` and by a free mount; the row of the table. A scan
    complete in ``root`` (an earlier run of the bench) is read, not re-run; with
    ``scan=False`` nothing is run, and a case not scanned yet has ``rc`` None."""
    scene = root / f"scene_{length}_{dx}_{dy}"
    rc = phantom(root, length, dx, dy, seed) if scan else 0
    if rc:
        return {"length_m": length, "dx_m": dx, "dy_m": dy, "robot": robot, "rc": rc,
                "note": "phantom failed"}
    row = {"length_m": length, "dx_m": dx, "dy_m": dy, "robot": robot}
    run = root / f"run_{length}_{dx}_{dy}_{robot}"
    rc = _state_rc(run)
    if rc != 0 and scan:
        if (run / "scan" / "state.json").is_file():   # an unfinished or failed scan: resume
            rc, _ = _surfcli("scan", str(run), "--resume")
        else:
            rc, _ = _surfcli("scan", str(run), "--job", "rus", "--quick", "--seed", str(seed),
                             "--scene", str(scene), "--robot", robot)
    steps = _read(run / "scan" / "state.json").get("steps", [])
    row.update(rc=rc, scan_s=round(sum(st.get("seconds") or 0.0 for st in steps), 1))
    opt = _read(run / "optimize" / "optimize.json")
    ext = opt.get("sweep_extent") or {}
    place = _read(run / "placement" / "placement.json")
    hr = opt.get("height_range_m")
    row.update(extent=ext.get("extent"), sweep_m=ext.get("length_m"),
               segments=ext.get("segments"),
               heights_m=None if not hr else f"{hr[0]:.2f}-{hr[1]:.2f}",
               placement=place.get("status"),
               move_m=(place.get("proposal") or {}).get("move_m"),
               score=_read(run / "score" / "final.json").get("score"),
               coverage=_read(run / "usplan" / "evaluation.json").get("vessel_coverage"))
    if ext.get("extent"):
        # One free scan per body and extent: shared by the arms that chose that extent.
        free = root / f"run_{length}_{dx}_{dy}_free_{ext['extent']}"
        row["rc_free"] = _state_rc(free)
        if scan and not (free / "score" / "final.json").is_file():
            row["rc_free"], _ = _surfcli(
                "scan", str(free), "--job", "rus", "--quick", "--seed", str(seed),
                "--scene", str(scene), "--robot", "free", "--sweep-extent", ext["extent"],
                "--no-report")
        row["score_free"] = _read(free / "score" / "final.json").get("score")
        if row["score"] and row["score_free"]:
            row["score_vs_free"] = round(row["score"] / row["score_free"], 4)
    return row


def table(rows: list[dict]) -> str:
    cols = ("length_m", "dx_m", "dy_m", "robot", "rc", "placement", "move_m", "extent",
            "sweep_m", "segments", "heights_m", "score", "rc_free", "score_free",
            "score_vs_free", "coverage")
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        out.append("| " + " | ".join("" if r.get(c) is None else
                                     (f"{r[c]:.4g}" if isinstance(r[c], float) else str(r[c]))
                                     for c in cols) + " |")
    return "\n".join(out)


def _g(v) -> str:
    return "-" if v is None else f"{v:.4f}"


def bench_rows(rows: list[dict]) -> list[dict]:
    """The cases as ``bench/run.py`` rows: per case its score ratio to the free mount
    (target >= 0.95) and its vessel coverage (target >= 0.95)."""
    out = []
    for r in rows:
        length, dx, dy, robot = r["length_m"], r["dx_m"], r["dy_m"], r["robot"]
        name = f"adult-leg {length} m, offset ({dx:+.2f}, {dy:+.2f}), {robot}"
        out.append({"name": f"{name}: score / free mount", "value":
                    r.get("score_vs_free", float("nan")), "unit": "ratio",
                    "target": ">= 0.95", "note": f"exit {r['rc']}, {r.get('extent')} "
                    f"{r.get('sweep_m')} m, heights {r.get('heights_m')} m, {r.get('placement')}, score {_g(r.get('score'))} "
                    f"vs free {_g(r.get('score_free'))}"})
        out.append({"name": f"{name}: vessel coverage", "value":
                    r.get("coverage") or float("nan"), "unit": "", "target": ">= 0.95",
                    "note": ""})
    return out


def run() -> list[dict]:
    """The reduced matrix for ``bench/run.py`` (``QUICK_CASES``), see ``bench_rows``."""
    with tempfile.TemporaryDirectory() as tmp:
        return bench_rows([case(Path(tmp), *c) for c in QUICK_CASES])


def write_section(out: Path, rows: list[dict], seconds: float, command: str) -> None:
    """Write ``rows`` as the ``placement`` section of the benchmarks report ``out`` in
    ``bench/run.py``'s format (its other sections kept as they are), atomically."""
    import importlib.util
    import os
    from datetime import datetime, timezone

    spec = importlib.util.spec_from_file_location("bench_run", Path(__file__).with_name("run.py"))
    driver = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(driver)  # type: ignore[union-attr]
    lines = ["# Benchmarks", "", "## placement", "",
             f"The full matrix: `{command}. A ratio of exactly 1 means the arm reached "
             "the whole height range (0.18-0.36 m, in the note): the optimisation then "
             "searches what the free mount searches and draws the same sweeps. Other ratios "
             "compare two single final sweeps, each a few % noisy (docs/placement.md).", "",
             "| measure | value | unit | target | note |", "| --- | --- | --- | --- | --- |"]
    for r in bench_rows(rows):
        lines.append(f"| {r['name']} | {driver._fmt(r['value'])} | {r['unit']} | "
                     f"{r['target']} | {r['note']} |")
    now = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M")
    lines += ["", f"({seconds:.1f} s to measure, {now} UTC, load average "
                  f"{os.getloadavg()[0]:.1f} at the end)", ""]
    section = "\n".join(lines[2:-1]) + "\n"
    if out.exists():
        # Replace the report's placement section in place, or add it before the first
        # section that sorts after it; the other sections keep their text and order.
        head, secs = driver._sections(out.read_text())
        names = list(secs)
        secs["placement"] = section
        if "placement" not in names:
            names.insert(next((i for i, n in enumerate(names) if n > "placement"),
                              len(names)), "placement")
        text = head.rstrip("\n") + "\n\n" + "\n".join(secs[n] for n in names)
    else:
        text = "# Benchmarks\n\n" + section
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, out)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", default=None, help="keep the run directories here")
    ap.add_argument("--only-length", type=float, nargs="*", default=None)
    ap.add_argument("--robots", nargs="*", default=list(ROBOTS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=1,
                    help="cases run at once (each runs its arm scan, then its free scan)")
    ap.add_argument("--no-scan", action="store_true",
                    help="run nothing: tabulate the scans already in --root")
    ap.add_argument("--section", default=None, metavar="BENCHMARKS_MD",
                    help="merge the matrix as the 'placement' section into this report")
    args = ap.parse_args()
    t0 = time.perf_counter()
    if args.jobs < 1:
        print("error: --jobs must be >= 1", file=sys.stderr)
        return 2
    root = Path(args.root or tempfile.mkdtemp(prefix="bench_placement_"))
    root.mkdir(parents=True, exist_ok=True)
    bodies = [(length, dx, dy) for length in args.only_length or LENGTHS for dx, dy in OFFSETS]
    if not args.no_scan:
        for body in bodies:  # serially: two cases of one body never build its scene at once
            phantom(root, *body, seed=args.seed)
    cases = [(*body, robot) for body in bodies for robot in args.robots]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        futures = [pool.submit(case, root, *c, seed=args.seed, scan=not args.no_scan)
                   for c in cases]
        rows = []
        for f in futures:  # case order, whatever order they finish in
            rows.append(f.result())
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    print(table(rows))
    if args.section:
        cmd = "python bench/bench_placement.py " + " ".join(sys.argv[1:])
        if args.no_scan:  # the time is the arm scans' own (their steps' seconds)
            cmd += "` (reading the scans the same command without `--no-scan` made)"
            secs = sum(r.get("scan_s") or 0.0 for r in rows)
        else:
            cmd += "`"
            secs = time.perf_counter() - t0
        write_section(Path(args.section), rows, secs, cmd)
    return 0


if __name__ == "__main__":
    sys.exit(main())
