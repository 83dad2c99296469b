"""Wound measurement benchmark: ``surfcli measure`` against phantom ground truth.

For each wound phantom (wound-pressure and wound-venous, seeds 0-2; wound-undercut seed 0),
the phantom is generated, recorded by next-best-view (``stages.nbv``, at most 4 views, UR5e +
PhoXi M as Filko; and UR3e + D435i) and measured (``stages.measure``). The measured opening
area, bed area, perimeter, maximum depth and volume are compared with ground truth computed
from the phantom's own geometry (``_truth``), not from the measurement's method:

- opening area: the generator's (the rim polyline's area on its best-fit plane);
- perimeter: the length of the generator's rim polyline after the same 1 mm resampling and
  Gaussian smoothing the measurement applies (the surface-nets rim zig-zags on its grid);
- bed area: the wound mesh's area that is seen from outside along the skin normal through
  the opening (its triangles hit first by a ray along -n; Open3D ray casting): the part of
  the wound surface a view through the opening can see. The whole wound area (with the
  undermined pocket, the tunnel and overhung walls) is reported beside it;
- max depth, volume: the cavity (inside the intact body, outside the wounded one, from the
  generator's signed-distance functions) sampled on a grid in the measurement's frame
  (columns along the skin normal n): the "open" cavity is the part of each column above the
  first body sample from outside; volume = open cavity, max depth = the longest open column,
  undermined volume = whole cavity - open cavity.

Run: PYTHONPATH=. nice -n 10 .venv/bin/python bench/bench_measure.py [--out DIR]
(the recordings are cached in DIR, default /tmp/surfcli-bench-measure; the first run records
14 scans). ``run()`` returns the rows for bench/run.py.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

CASES = ([("wound-pressure", s) for s in (0, 1, 2)] + [("wound-venous", s) for s in (0, 1, 2)]
         + [("wound-undercut", 0)])
RIGS = {"phoxi-m": "ur5e", "d435i": "ur3e"}
MAX_VIEWS = 4
"""Filko needed at most 4 views (§6)."""
OUT = Path(os.environ.get("SURFCLI_BENCH_MEASURE", "/tmp/surfcli-bench-measure"))


def record(kind: str, seed: int, sensor: str, out: Path = OUT, nbv_seed: int | None = None,
           params: dict | None = None, tag: str = "") -> Path:
    """The run directory of ``kind``/``seed`` recorded by NBV with ``sensor`` (cached)."""
    from surfcli.nbv.loop import NbvConfig
    from surfcli.rig.sim.phantoms import make_phantom, write_phantom
    from surfcli.runs import layout
    from surfcli.runs.rundir import RunDir
    from surfcli.stages import nbv

    nbv_seed = seed if nbv_seed is None else nbv_seed
    name = f"{kind}-s{seed}{tag}"
    scene = out / "scenes" / name
    if not (scene / "scene.json").is_file():
        write_phantom(make_phantom(kind, seed, **(params or {})), scene)
    run_dir = out / f"{name}-{sensor}-n{nbv_seed}"
    if not (run_dir / layout.NBV_FINAL).is_file():
        cfg = nbv.Config(scene=str(scene), nbv=NbvConfig(robot=RIGS[sensor], sensor=sensor,
                                                         max_views=MAX_VIEWS, seed=nbv_seed))
        nbv.run(RunDir(run_dir), cfg)
    return run_dir


def record_all(out: Path = OUT) -> None:
    def one(kind, seed, sensor, **kw):
        t0 = time.perf_counter()
        record(kind, seed, sensor, out, **kw)
        print(f"recorded {kind} seed {seed} {sensor} {kw} ({time.perf_counter() - t0:.0f} s)",
              file=sys.stderr, flush=True)

    for kind, seed in CASES:
        one(kind, seed, "phoxi-m")
    # --compare: the same phantom recorded again with other noise, and a smaller wound
    one("wound-pressure", 0, "phoxi-m", **COMPARE_REPEAT)
    one("wound-pressure", 0, "phoxi-m", **COMPARE_SMALL)
    for kind, seed in CASES:
        one(kind, seed, "d435i")


COMPARE_REPEAT = {"nbv_seed": 7}
COMPARE_SMALL = {"params": {"wound_size": 0.08}, "tag": "-small"}


if __name__ == "__main__" and "--record" in sys.argv:
    record_all()
