"""The NBV loop's re-alignment with and without ``AlignCache``, side by side.

The loop (Filko §5.3) aligns every recorded view again after each new one. With the cache
each recording is prepared once and each pair aligned once (``registration.align``). Both
sides run here, in one process, interleaved (A B, then B A per round), on the pressure
ulcer with both rigs; rows give the median wall time of the whole ``run_nbv`` and of its
alignments, the ratio, and whether every run of both sides took the same views and the same
poses to the last bit (the loop runs Open3D's RANSAC and parallel sums on one thread,
docs/registration.md "Repeatable").

``python bench/run.py --only align_cache`` (about 6 minutes on 2 cores), or
``BENCH_ALIGN_CACHE_ROUNDS=N`` for more rounds.
"""

from __future__ import annotations

import os
import tempfile
import time

import numpy as np

CASES = (("wound-pressure", 0, "ur5e", "phoxi-m"), ("wound-pressure", 1, "ur3e", "d435i"))


def _once(kind: str, seed: int, robot: str, sensor: str, cached: bool) -> dict:
    import surfcli.registration.align as al
    from surfcli.measure.bedcheck import bed_check
    from surfcli.nbv.loop import NbvConfig, run_nbv
    from surfcli.nbv.rigs import wound_rig_file
    from surfcli.rig.capture import CaptureConfig
    from surfcli.rig.registry import build_sim
    from surfcli.rig.sim.phantoms import make_phantom

    sc = make_phantom(kind, seed=seed)
    rig, _ = build_sim(CaptureConfig(sensor=sensor, robot=robot, seed=seed), scene=sc,
                       rig_file=wound_rig_file(robot, sensor, tempfile.mkdtemp()))
    cfg = NbvConfig(robot=robot, sensor=sensor, max_views=8, seed=seed)
    saved = al.AlignCache.prepared, al.AlignCache.pair
    if not cached:   # every call prepares and aligns anew, as before the cache
        al.AlignCache.prepared = lambda self, key, make: make()
        al.AlignCache.pair = lambda self, key, make: make()
    try:
        t = time.perf_counter()
        res = run_nbv(rig, cfg, bed_check=bed_check)
        wall = time.perf_counter() - t
    finally:
        al.AlignCache.prepared, al.AlignCache.pair = saved
    return {"wall": wall, "align": sum(c.seconds.get("align", 0.0) for c in res.cycles),
            "views": res.views, "stop": res.stop_reason, "T": np.asarray(res.base_T_cam),
            "why": [c.why for c in res.cycles]}


def run() -> list[dict]:
    rounds = int(os.environ.get("BENCH_ALIGN_CACHE_ROUNDS", "2"))
    rows = []
    for kind, seed, robot, sensor in CASES:
        runs: dict[bool, list[dict]] = {True: [], False: []}
        l0 = os.getloadavg()[0]
        for k in range(rounds):
            for cached in ((True, False) if k % 2 == 0 else (False, True)):
                runs[cached].append(_once(kind, seed, robot, sensor, cached))
        l1 = os.getloadavg()[0]
        a, b = runs[True], runs[False]
        same = all(x["views"] == a[0]["views"] and x["why"] == a[0]["why"] for x in a + b)
        dT = max(float(np.abs(x["T"] - a[0]["T"]).max()) for x in a + b)
        wa, wb = np.median([x["wall"] for x in a]), np.median([x["wall"] for x in b])
        aa, ab = np.median([x["align"] for x in a]), np.median([x["align"] for x in b])
        case = f"{kind} s{seed}, {robot} + {sensor}"
        each = " / ".join(", ".join(f"{x['wall']:.1f}" for x in side) for side in (a, b))
        note = (f"{a[0]['views']} views ({a[0]['stop']}); run_nbv median wall {wa:.1f} s with "
                f"the cache, {wb:.1f} s without (each: {each}); the alignments {aa:.1f} s vs "
                f"{ab:.1f} s; same views and stop on every run: {same}; poses "
                + ("identical" if dT == 0 else f"up to {dT:.1e} m apart")
                + f"; {rounds} rounds, interleaved; load average "
                f"{l0:.1f} before, {l1:.1f} after, on {os.cpu_count()} cores")
        rows.append({"name": f"nbv re-alignment with / without AlignCache: {case}",
                     "value": round(float(aa / ab), 3), "unit": "ratio (alignment time)",
                     "target": "-", "note": note})
        rows.append({"name": f"nbv whole loop with / without AlignCache: {case}",
                     "value": round(float(wa / wb), 3), "unit": "ratio (wall)",
                     "target": "-", "note": "the same runs" + ("" if same and dT == 0
                                                               else "; RESULTS DIFFER")})
    return rows
