"""The RUS job on adult-sized bodies (docs/placement.md): ``surfcli scan --job rus --quick``
on the ``adult-leg`` phantom for pelvis-to-knee lengths × placement offsets × arms, each
against the same body swept by a free mount over the same extent.

Per case: exit code, the sweep's extent and length, the placement step's move, the final
score, the vessel coverage of the probe plan, and the score of the free-mount scan (its
``--sweep-extent`` set to what the arm's scan chose, so both sweep the same region).

The full matrix is 3 lengths × 5 placements × 2 arms (30 arm scans + 30 free scans, a few
minutes each): run it with ``python bench/bench_placement.py [--only-length 0.65]``; the
bench driver (``bench/run.py``) runs a reduced matrix (``QUICK_CASES``). Writes nothing in the
repository; each case's run directory lives under a temporary folder.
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


def case(root: Path, length: float, dx: float, dy: float, robot: str, seed: int = 0) -> dict:
    """One body, scanned by ``robot`` and by a free mount; the row of the table."""
    scene = root / f"scene_{length}_{dx}_{dy}"
    rc = phantom(root, length, dx, dy, seed)
    if rc:
        return {"length_m": length, "dx_m": dx, "dy_m": dy, "robot": robot, "rc": rc,
                "note": "phantom failed"}
    row = {"length_m": length, "dx_m": dx, "dy_m": dy, "robot": robot}
    t0 = time.perf_counter()
    run = root / f"run_{length}_{dx}_{dy}_{robot}"
    state = _read(run / "scan" / "state.json")
    if state and all(st.get("status") == "done" for st in state.get("steps", [])):
        rc = 0  # a complete scan of this case from an earlier run of the bench (--root)
    else:
        rc, _ = _surfcli("scan", str(run), "--job", "rus", "--quick", "--seed", str(seed),
                         "--scene", str(scene), "--robot", robot)
    row.update(rc=rc, seconds=round(time.perf_counter() - t0, 1))
    opt = _read(run / "optimize" / "optimize.json")
    ext = opt.get("sweep_extent") or {}
    place = _read(run / "placement" / "placement.json")
    row.update(extent=ext.get("extent"), sweep_m=ext.get("length_m"),
               segments=ext.get("segments"),
               placement=place.get("status"),
               move_m=(place.get("proposal") or {}).get("move_m"),
               score=_read(run / "score" / "final.json").get("score"),
               coverage=_read(run / "usplan" / "evaluation.json").get("vessel_coverage"))
    if ext.get("extent"):
        # One free scan per body and extent: shared by the arms that chose that extent.
        free = root / f"run_{length}_{dx}_{dy}_free_{ext['extent']}"
        if not (free / "score" / "final.json").is_file():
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
            "sweep_m", "segments", "score", "score_free", "score_vs_free", "coverage")
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        out.append("| " + " | ".join("" if r.get(c) is None else
                                     (f"{r[c]:.4g}" if isinstance(r[c], float) else str(r[c]))
                                     for c in cols) + " |")
    return "\n".join(out)


def run() -> list[dict]:
    """The reduced matrix for ``bench/run.py``: per case its score ratio to the free mount
    (target >= 0.95) and its vessel coverage (target >= 0.95)."""
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for length, dx, dy, robot in QUICK_CASES:
            r = case(Path(tmp), length, dx, dy, robot)
            name = f"adult-leg {length} m, offset ({dx:+.2f}, {dy:+.2f}), {robot}"
            out.append({"name": f"{name}: score / free mount", "value":
                        r.get("score_vs_free", float("nan")), "unit": "ratio",
                        "target": ">= 0.95", "note": f"exit {r['rc']}, {r.get('extent')} "
                        f"{r.get('sweep_m')} m, {r.get('placement')}"})
            out.append({"name": f"{name}: vessel coverage", "value":
                        r.get("coverage") or float("nan"), "unit": "", "target": ">= 0.95",
                        "note": ""})
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", default=None, help="keep the run directories here")
    ap.add_argument("--only-length", type=float, nargs="*", default=None)
    ap.add_argument("--robots", nargs="*", default=list(ROBOTS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=1,
                    help="cases run at once (each runs its arm scan, then its free scan)")
    args = ap.parse_args()
    if args.jobs < 1:
        print("error: --jobs must be >= 1", file=sys.stderr)
        return 2
    root = Path(args.root or tempfile.mkdtemp(prefix="bench_placement_"))
    root.mkdir(parents=True, exist_ok=True)
    bodies = [(length, dx, dy) for length in args.only_length or LENGTHS for dx, dy in OFFSETS]
    for body in bodies:  # serially, so two cases of one body never build its scene at once
        phantom(root, *body, seed=args.seed)
    cases = [(*body, robot) for body in bodies for robot in args.robots]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        futures = [pool.submit(case, root, *c, seed=args.seed) for c in cases]
        rows = []
        for f in futures:  # case order, whatever order they finish in
            rows.append(f.result())
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
