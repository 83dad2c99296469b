"""The ICP's two speed-ups, each side by side with the loop as it was.

1. *The cycle check.* Near convergence one correspondence can flip in and out at the gate for
   ever; Open3D's stop rule then never fires and the ICP runs to its step limit
   (docs/registration.md, "ICP that cycles stops without losing its answer").
   ``pairwise._icp`` recognises the cycle and returns the state its last step would land on.
   The "without" side patches ``pairwise._cycle`` to find no cycle.
2. *The grid search.* The correspondences (the nearest target point within the gate) come
   from ``knn_grid.nearest_index``, a grid of each target cloud built once; the "cKDTree"
   side replaces it with scipy's ``cKDTree`` queried as before (``workers=-1``), for the
   ICP steps and for the pair's scores and residuals.

Both sides run in one process, interleaved (A B, then B A per round), on the registration
bench's 4-view wound-pressure PhoXi M alignment and its 300k-point pair
(bench_registration.py). Rows: the median wall of each side, the ratio, the step counts, and
the largest difference between the two sides' poses (they agree to the 14th digit when the
answer is unchanged).

``python bench/run.py --only icp`` (about 8 minutes on 2 cores), or
``BENCH_ICP_ROUNDS=N`` for more rounds.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np


def _cases(d: Path):
    from bench_registration import _nbv_recordings, _pair_300k

    from surfcli.registration.features import prepare

    pressure, _ = _nbv_recordings(d, "wound-pressure", "phoxi-m", 3, 20.0)
    venous, _ = _nbv_recordings(d, "wound-venous", "phoxi-m", 3, 20.0)
    pair = [prepare(r.cloud, None, r.viewpoint) for r in _pair_300k(venous)]
    return pressure, pair


def _kdtree(points, bound):
    """scipy's ``cKDTree`` behind the grid's interface, queried as before (``workers=-1``):
    the search as it was."""
    from surfcli.geometry.knn_grid import TreeIndex

    class KDTree(TreeIndex):
        def query(self, x, distance_upper_bound, workers=1):
            return super().query(x, distance_upper_bound, -1)

    return KDTree(points)


def _run(what, pressure, pair, variant: str) -> dict:
    """One alignment with ``variant``: "now" (the code as it is), "no cycle check" or
    "cKDTree"."""
    import surfcli.geometry.knn_grid as kg
    import surfcli.registration.pairwise as pw
    from surfcli.registration.align import AlignConfig, align_recordings

    saved, steps = (pw._cycle, kg.nearest_index), []
    icp = pw._icp

    def counted(*a, **k):
        r = icp(*a, **k)
        steps.append(r.iterations >= (a[4] if len(a) > 4 else k["iterations"]))
        return r

    pw._icp = counted
    if variant == "no cycle check":
        pw._cycle = lambda *a: 0
    elif variant == "cKDTree":
        kg.nearest_index = _kdtree
    try:
        t = time.perf_counter()
        if what == "align":
            T = np.asarray(align_recordings(pressure, AlignConfig(), trusted_prior=True)
                           .ref_T_input)
        else:
            T = np.asarray(pw.align_pair(pair[1], pair[0], None, 0.02, True).target_T_source)
        wall = time.perf_counter() - t
    finally:
        (pw._cycle, kg.nearest_index), pw._icp = saved, icp
        for p in (pair if what == "pair" else []):  # no run starts with another's indexes
            p.__dict__.pop("_grids", None)
    return {"wall": wall, "T": T, "runs": len(steps), "at_limit": sum(steps)}


_COMPARISONS = (("no cycle check", "with the cycle check / without"),
                ("cKDTree", "grid search / cKDTree"))


def run() -> list[dict]:
    rounds = int(os.environ.get("BENCH_ICP_ROUNDS", "2"))
    rows = []
    with tempfile.TemporaryDirectory() as d:
        pressure, pair = _cases(Path(d))
        for other, what_is in _COMPARISONS:
            for what, label in (("align", "align 4 NBV views of wound-pressure (phoxi-m, "
                                          "seed 3)"),
                                ("pair", "pairwise alignment of two 300k-point recordings")):
                runs: dict[str, list[dict]] = {"now": [], other: []}
                l0 = os.getloadavg()[0]
                for k in range(rounds):
                    for v in (("now", other) if k % 2 == 0 else (other, "now")):
                        runs[v].append(_run(what, pressure, pair, v))
                l1 = os.getloadavg()[0]
                on = float(np.median([r["wall"] for r in runs["now"]]))
                off = float(np.median([r["wall"] for r in runs[other]]))
                dT = max(float(np.abs(a["T"] - b["T"]).max())
                         for a in runs["now"] for b in runs[other])
                rows.append({
                    "name": f"{label}: wall {what_is}", "value": on / off,
                    "unit": "ratio", "target": "-",
                    "note": (f"median {on:.2f} s / {off:.2f} s over {rounds} rounds, "
                             f"interleaved; ICP runs {runs['now'][0]['runs']}, of them ending "
                             f"at their step limit: {runs['now'][0]['at_limit']} / "
                             f"{runs[other][0]['at_limit']}; largest pose difference "
                             f"between the sides {dT:.1e}; load average {l0:.1f} before, "
                             f"{l1:.1f} after, on {os.cpu_count()} cores")})
    return rows
