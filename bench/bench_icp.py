"""The ICP with and without its cycle check, side by side.

Near convergence one correspondence can flip in and out at the gate for ever; Open3D's stop
rule then never fires and the ICP runs to its step limit (docs/registration.md, "ICP that
cycles stops without losing its answer"). ``pairwise._icp`` recognises the cycle and returns
the state its last step would land on. Both sides run here, in one process, interleaved
(A B, then B A per round), on the registration bench's 4-view wound-pressure PhoXi M
alignment and its 300k-point pair (bench_registration.py); the "without" side patches
``pairwise._cycle`` to find no cycle, which is the loop as it was. Rows: the median wall of
each side, the ratio, the step counts, and the largest difference between the two sides'
poses (they agree to the 14th digit when the answer is unchanged).

``python bench/run.py --only icp_cycle`` (about 4 minutes on 2 cores), or
``BENCH_ICP_CYCLE_ROUNDS=N`` for more rounds.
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


def _run(what, pressure, pair, cycles: bool) -> dict:
    import surfcli.registration.pairwise as pw
    from surfcli.registration.align import AlignConfig, align_recordings

    saved, steps = pw._cycle, []
    icp = pw._icp

    def counted(*a, **k):
        r = icp(*a, **k)
        steps.append(r.iterations >= (a[4] if len(a) > 4 else k["iterations"]))
        return r

    pw._icp = counted
    if not cycles:
        pw._cycle = lambda *a: 0
    try:
        t = time.perf_counter()
        if what == "align":
            T = np.asarray(align_recordings(pressure, AlignConfig(), trusted_prior=True)
                           .ref_T_input)
        else:
            T = np.asarray(pw.align_pair(pair[1], pair[0], None, 0.02, True).target_T_source)
        wall = time.perf_counter() - t
    finally:
        pw._cycle, pw._icp = saved, icp
    return {"wall": wall, "T": T, "runs": len(steps), "at_limit": sum(steps)}


def run() -> list[dict]:
    rounds = int(os.environ.get("BENCH_ICP_CYCLE_ROUNDS", "2"))
    rows = []
    with tempfile.TemporaryDirectory() as d:
        pressure, pair = _cases(Path(d))
        for what, label in (("align", "align 4 NBV views of wound-pressure (phoxi-m, seed 3)"),
                            ("pair", "pairwise alignment of two 300k-point recordings")):
            runs: dict[bool, list[dict]] = {True: [], False: []}
            l0 = os.getloadavg()[0]
            for k in range(rounds):
                for cycles in ((True, False) if k % 2 == 0 else (False, True)):
                    runs[cycles].append(_run(what, pressure, pair, cycles))
            l1 = os.getloadavg()[0]
            on = float(np.median([r["wall"] for r in runs[True]]))
            off = float(np.median([r["wall"] for r in runs[False]]))
            dT = max(float(np.abs(a["T"] - b["T"]).max())
                     for a in runs[True] for b in runs[False])
            rows.append({
                "name": f"{label}: wall with the cycle check / without", "value": on / off,
                "unit": "ratio", "target": "-",
                "note": (f"median {on:.2f} s / {off:.2f} s over {rounds} rounds, interleaved; "
                         f"ICP runs {runs[True][0]['runs']}, of them ending at their step limit: "
                         f"{runs[True][0]['at_limit']} reported (cycles) / "
                         f"{runs[False][0]['at_limit']} run to it; largest pose difference "
                         f"between the sides {dT:.1e}; load average {l0:.1f} before, "
                         f"{l1:.1f} after, on {os.cpu_count()} cores")})
    return rows
