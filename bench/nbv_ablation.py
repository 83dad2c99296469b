"""NBV ablation: one loop per seed with ``NbvConfig`` overrides, its views, stop reason and
the coverage / accuracy of ``test_nbv_pressure_stops_by_itself_within_five_views``'s
evaluation (no oracle, so minutes rather than the study's tens of minutes).

PYTHONPATH=. .venv/bin/python bench/nbv_ablation.py KIND SEEDS JSON NAME, e.g.
bench/nbv_ablation.py wound-pressure 0,1,2 '{"refine": {"top": 5}}' refine_on
(one JSON line per seed on stdout; docs/nbv.md, "What is on by default").
"""
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def main() -> int:
    from bench_nbv import _merged

    from surfcli.fields import config_from_dict
    from surfcli.nbv import classification as cl
    from surfcli.nbv.evaluation import NbvEvalConfig, evaluate_nbv
    from surfcli.measure.bedcheck import bed_check
    from surfcli.nbv.loop import NbvConfig, run_nbv
    from surfcli.nbv.planner import arm_reach
    from surfcli.nbv.rigs import wound_rig_file
    from surfcli.rig.capture import CaptureConfig
    from surfcli.rig.registry import build_sim
    from surfcli.rig.sim.phantoms import make_phantom

    kind, seeds, over, name = sys.argv[1], sys.argv[2], json.loads(sys.argv[3]), sys.argv[4]
    for seed in (int(x) for x in seeds.split(",")):
        sc = make_phantom(kind, seed=seed)
        rf = wound_rig_file("ur5e", "phoxi-m", tempfile.mkdtemp())
        rig, _ = build_sim(CaptureConfig(sensor="phoxi-m", robot="ur5e", seed=seed), scene=sc,
                           rig_file=rf)
        cfg = config_from_dict(NbvConfig, _merged(NbvConfig(max_views=8, seed=seed).to_dict(),
                                                  over))
        t = time.perf_counter()
        res = run_nbv(rig, cfg, bed_check=bed_check)
        wall = time.perf_counter() - t
        arm = rig.robot
        reach = arm_reach(arm.model, rig.tool_T_cam, arm.collider, rig.base_T_scene, arm.sensor)
        mn = cl.scaled_min_neighbours(60, float(rig.camera.sensor.K[0, 0]), cfg.d_rec())
        ev = evaluate_nbv(res, sc, rig.base_T_scene, reach.check, rig.camera.sensor,
                          cfg.d_rec(), mn,
                          NbvEvalConfig(gt_samples=10000, azimuths=12, polar_step_deg=20))
        print(json.dumps({"name": name, "seed": seed, "views": res.views,
                          "stop": res.stop_reason, "fail": res.failure,
                          "empty": sum(c.empty for c in res.cycles),
                          "align": [(c.alignment or {}).get("status") for c in res.cycles],
                          "cov": round(ev["coverage_dense_reachable"], 4),
                          "cov_vis": ev["coverage_visibility_per_view"],
                          "greedy": ev["greedy"][:res.views],
                          "mean": round(ev["mean_mm"], 4), "lt05": round(ev["lt_05"], 4),
                          "s": round(wall, 1)}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
