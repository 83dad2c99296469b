"""NBV completeness: one loop per seed at today's defaults (UR5e + phoxi-m), its views, stop
reason and the end-of-run audit of what stayed unseen (``NbvResult.completeness``,
``unseen``: ``surfcli.nbv.unknown_space.unseen_audit``). No ground-truth evaluation, so
minutes rather than the oracle study's tens of minutes.

PYTHONPATH=. .venv/bin/python bench/nbv_completeness.py KIND SEEDS, e.g.
bench/nbv_completeness.py wound-undercut 0,1,2,3,4 (one JSON line per seed on stdout;
docs/nbv.md, "Completeness at the end of a run").
"""
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    from surfcli.measure.bedcheck import bed_check
    from surfcli.nbv.loop import NbvConfig, run_nbv
    from surfcli.nbv.rigs import wound_rig_file
    from surfcli.rig.capture import CaptureConfig
    from surfcli.rig.registry import build_sim
    from surfcli.rig.sim.phantoms import make_phantom

    kind = sys.argv[1]
    for seed in (int(x) for x in sys.argv[2].split(",")):
        sc = make_phantom(kind, seed=seed)
        rig, _ = build_sim(CaptureConfig(sensor="phoxi-m", robot="ur5e", seed=seed), scene=sc,
                           rig_file=wound_rig_file("ur5e", "phoxi-m", tempfile.mkdtemp()))
        t = time.perf_counter()
        res = run_nbv(rig, NbvConfig(seed=seed), bed_check=bed_check)
        print(json.dumps({"kind": kind, "seed": seed, "views": res.views,
                          "stop": res.stop_reason, "completeness": res.completeness,
                          "unseen": res.unseen, "s": round(time.perf_counter() - t)}),
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
