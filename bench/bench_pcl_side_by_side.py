"""``localize`` against PCL 1.13 on every real cloud of ``../shared/data/pcl``, both sides
measured in the same run, interleaved.

Two comparisons, each a ratio surfcli / PCL of medians (target: whole command <= 1.0,
region growing <= 0.33):

- **Whole command**: ``surfcli localize RUN --input FILE`` (a fresh process: imports, read,
  voxel grid, support plane, neighbours, curvature, region growing, selection, writing the
  outputs; no figure, the default) against PCL's whole reference program
  ``../shared/tools/pclref`` ``rg_rgb`` (read, VoxelGrid, ``extract()``, writing its labels),
  both wall time of the process, alternated run by run.
- **Region growing in process**: PCL's ``extract()`` (kd-tree, kNN search, growing, merging)
  timed inside ``bench/pclref/rg_rgb_timed.cpp`` (a copy of ``rg_rgb`` that repeats
  ``extract()`` and prints each run's wall and thread CPU time), against surfcli's
  ``knn_graph`` + ``region_growing_rgb`` on the same voxel cloud timed inside this process;
  rounds alternate between the two. Wall time is what a user waits; CPU time is quoted
  because on a loaded machine wall time mostly measures the queue (surfcli's kNN and rank
  use both cores, PCL's ``extract()`` one).

The PCL programs are built with cmake from apt ``libpcl-dev`` (scripts/setup.sh installs it
as an optional benchmark dependency); when that fails the PCL rows say so and are skipped.
"""

from __future__ import annotations

import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PCL_DIR = ROOT.parent / "shared" / "data" / "pcl"
PCLREF_SRC = ROOT.parent / "shared" / "tools" / "pclref"
TIMED_SRC = Path(__file__).resolve().parent / "pclref"
CACHE = Path(os.environ.get("PCLREF", Path.home() / ".cache" / "pclref"))
TIMED_CACHE = Path(os.environ.get("PCLREF_BENCH", Path.home() / ".cache" / "pclref-bench"))
PARAMS = dict(distance_threshold_m=0.05, point_color_threshold=10.0,
              region_color_threshold=10.0, min_cluster_size=50)
ARGS = ["0.05", "10", "10", "50", "0.005"]
ROUNDS = int(os.environ.get("SURFCLI_BENCH_ROUNDS", "3"))
REPEATS = 5  # extract() / region growing runs per round


def _build() -> tuple[Path | None, Path | None, str]:
    """(rg_rgb, rg_rgb_timed, why not) built with cmake, or None and the reason."""
    rg = CACHE / "rg_rgb"
    if not rg.is_file() and (PCLREF_SRC / "build.sh").is_file():
        subprocess.run(["bash", str(PCLREF_SRC / "build.sh")], capture_output=True)
    timed = TIMED_CACHE / "rg_rgb_timed"
    if not timed.is_file() and shutil.which("cmake"):
        TIMED_CACHE.mkdir(parents=True, exist_ok=True)
        ok = subprocess.run(["cmake", "-DCMAKE_BUILD_TYPE=Release", str(TIMED_SRC)],
                            cwd=TIMED_CACHE, capture_output=True).returncode == 0
        ok = ok and subprocess.run(["make"], cwd=TIMED_CACHE,
                                   capture_output=True).returncode == 0
    why = "" if rg.is_file() and timed.is_file() else (
        "PCL reference not built (needs apt libpcl-dev and cmake; scripts/setup.sh "
        "installs them with SURFCLI_BENCH_PCL=1)")
    return (rg if rg.is_file() else None), (timed if timed.is_file() else None), why


def _wall(cmd: list[str]) -> tuple[float, subprocess.CompletedProcess]:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(ROOT)] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else []))}
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, env=env)
    return time.perf_counter() - t0, p


def _parse_timed(out: str) -> tuple[int, list[float], list[float]]:
    tok = out.split()
    clusters = int(tok[tok.index("clusters") + 1]) if "clusters" in tok else -1
    wall = [float(tok[i + 1]) for i, t in enumerate(tok) if t == "rg_s"]
    cpu = [float(tok[i + 1]) for i, t in enumerate(tok) if t == "rg_cpu_s"]
    return clusters, wall, cpu


def _load() -> str:
    la = os.getloadavg()
    return f"load {la[0]:.1f} (1 min) / {la[1]:.1f} (5 min) on {os.cpu_count()} cores"


def run() -> list[dict]:
    from surfcli.geometry.voxel_grid import voxel_downsample
    from surfcli.runs.clouds import read_cloud
    from surfcli.rus.region_growing import knn_graph, region_growing_rgb

    files = sorted(PCL_DIR.glob("*.pcd")) if PCL_DIR.is_dir() else []
    if not files:
        return [{"name": "localize vs PCL", "value": "skipped", "unit": "", "target": "",
                 "note": f"{PCL_DIR} not present"}]
    rg_bin, timed_bin, why = _build()
    rows: list[dict] = []
    if rg_bin is None or timed_bin is None:
        rows.append({"name": "localize vs PCL", "value": "skipped", "unit": "", "target": "",
                     "note": why})
        return rows
    python = [sys.executable, "-m", "surfcli"]
    env_note = f"rounds {ROUNDS}, interleaved"
    with tempfile.TemporaryDirectory() as tmp:
        tmp_p = Path(tmp)
        for f in files:
            short = f.stem
            # -- whole command against the whole reference program, alternated
            ours, theirs, code, err = [], [], 0, ""
            load0 = _load()
            for r in range(ROUNDS):
                t, p = _wall(python + ["localize", str(tmp_p / f"run_{short}_{r}"), "--input",
                                       str(f)])
                ours.append(t)
                code, err = p.returncode, (p.stderr.strip().splitlines() or [""])[-1]
                t, _ = _wall([str(rg_bin), str(f), str(tmp_p / "labels.txt"), *ARGS])
                theirs.append(t)
            a, b = statistics.median(ours), statistics.median(theirs)
            if code == 0:
                rows.append({"name": f"{short}: whole `localize --input` / PCL rg_rgb program",
                             "value": a / b, "unit": "ratio", "target": "<= 1.0",
                             "note": f"median wall {a:.2f} s vs {b:.2f} s; {env_note}; "
                                     f"{load0}"})
            else:
                rows.append({"name": f"{short}: whole `localize --input` / PCL rg_rgb program",
                             "value": "refused", "unit": f"exit {code}", "target": "<= 1.0",
                             "note": f"surfcli refuses this cloud ({err[:120]}); PCL's "
                                     f"program: median {b:.2f} s"})
            # -- region growing in process, alternated round by round
            cloud = read_cloud(f)
            if cloud.colors is None:
                rows.append({"name": f"{short}: region growing in process / PCL extract()",
                             "value": "n/a", "unit": "", "target": "<= 0.33",
                             "note": "no colour: colour-based region growing does not apply"})
                continue
            v = voxel_downsample(cloud.points, cloud.colors, 0.005)

            def ours_once():
                knn = knn_graph(v.points, 100, exact_cuts=(30,))
                return region_growing_rgb(v.points, v.colors, knn=knn, **PARAMS)

            res = ours_once()  # warm: numba's cached machine code loaded
            ow, oc, pw, pc = [], [], [], []
            pcl_clusters = -1
            load1 = _load()
            for _ in range(ROUNDS):
                p = subprocess.run([str(timed_bin), str(f), str(tmp_p / "labels.txt"), *ARGS,
                                    str(REPEATS)], capture_output=True, text=True)
                pcl_clusters, w, c = _parse_timed(p.stdout)
                pw += w
                pc += c
                for _ in range(REPEATS):
                    t0, c0 = time.perf_counter(), time.process_time()
                    res = ours_once()
                    ow.append(time.perf_counter() - t0)
                    oc.append(time.process_time() - c0)
            lab = np.loadtxt(tmp_p / "labels.txt", usecols=6, dtype=np.int64, ndmin=1)
            same = len(lab) == len(res.labels)
            from surfcli.rus.region_growing_reference import adjusted_rand_index

            ari = adjusted_rand_index(res.labels, lab) if same else float("nan")
            mw, mpw = statistics.median(ow), statistics.median(pw)
            mc, mpc = statistics.median(oc), statistics.median(pc)
            rows.append({"name": f"{short}: region growing in process / PCL extract() (wall)",
                         "value": mw / mpw, "unit": "ratio", "target": "<= 0.33",
                         "note": f"median {mw:.3f} s vs {mpw:.3f} s over {len(ow)} and "
                                 f"{len(pw)} runs; {len(v.points):,} points; {env_note}; "
                                 f"{load1}"})
            rows.append({"name": f"{short}: region growing in process / PCL extract() (CPU)",
                         "value": mc / mpc, "unit": "ratio", "target": "",
                         "note": f"median CPU {mc:.3f} s (process, both cores) vs {mpc:.3f} s "
                                 "(PCL's thread)"})
            rows.append({"name": f"{short}: partition against PCL's labels of this run",
                         "value": ari, "unit": "ARI", "target": "1.0",
                         "note": f"{res.n_clusters} clusters vs PCL's {pcl_clusters} "
                                 "(1.0: the same partition)"})
    return rows


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    for row in run():
        print(row)
