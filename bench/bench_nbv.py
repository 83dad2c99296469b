"""NBV benchmark (issue 9).

Per configuration (UR5e + phoxi-m at 650 mm, the paper's; UR3e + d435i at its optimal
distance, short reach) and wound phantom: views, stop reason, accuracy after alignment to the
reference (``surfcli.nbv.evaluation``), coverage of the whole wound surface and of the part
any reachable view can see; the same coverage for a fixed semicircle of views (Filko's
reference [10]) and for random reachable views with the same number of views. Speed: Eq. 1
scoring + reachability of 1,000 candidate poses, and planning one view (classification,
hypotheses, scoring, reachability) on a 1M-point cloud. CPU time is reported next to wall
time (the machine is shared).

The oracle rows: greedy and exact (MILP) maximum coverage of the reachable-visible wound
with 1..8 of the discretised hemisphere views, and the fewest of them for 99 %. The ceiling
rows (wound-pressure seed 0): the same optimum with the loop's first view kept, what any
planner that keeps it can reach (``--ceiling``: every phantom and seed, docs/nbv.md).

The oracle study (``--study``): every wound phantom x seeds x rigs, NBV's coverage against
the exact optimum of the candidate set at NBV's number of views and the fewest views the
oracle needs for NBV's coverage; one JSON line per case:
.venv/bin/python bench/bench_nbv.py --study [--kinds wound-venous,wound-pressure,
wound-undercut] [--seeds 0,1,2,3,4] [--rigs ur5e+phoxi-m,ur3e+d435i] [--set JSON] | grep '^{'
(HiGHS writes its log to stdout too).

Run: .venv/bin/python bench/run.py --only nbv --out docs/benchmarks.md (all rows: 86 s at
load 1.2 before the exact oracle; 343 s at load 6 with it, the oracle ~100 s of that);
.venv/bin/python bench/bench_nbv.py (only the two speed rows, ~30 s).
"""

from __future__ import annotations

import os
import tempfile
import time

import numpy as np


def _setup(kind: str, robot: str, sensor: str):
    from surfcli.nbv.rigs import wound_rig_file
    from surfcli.rig.capture import CaptureConfig
    from surfcli.rig.registry import build_sim
    from surfcli.rig.sim.phantoms import make_phantom

    sc = make_phantom(kind, seed=0)
    rf = wound_rig_file(robot, sensor, tempfile.mkdtemp())
    rig, _ = build_sim(CaptureConfig(sensor=sensor, robot=robot, seed=0), scene=sc, rig_file=rf)
    return sc, rig


def _reach(rig):
    from surfcli.nbv.planner import arm_reach

    arm = rig.robot
    return arm_reach(arm.model, rig.tool_T_cam, arm.collider, rig.base_T_scene, arm.sensor)


def _truth_visibility(sc, rig, cfg):
    """The oracle's ground truth for a phantom and rig: the arm's reach, the evaluation
    config, the wound samples (G, N), the (reachable views, samples) visibility matrix M and
    the number of view directions tried."""
    from surfcli.nbv.evaluation import NbvEvalConfig, visibility_matrix, wound_samples

    reach = _reach(rig)
    ecfg = NbvEvalConfig()
    G, N = wound_samples(sc, ecfg.gt_samples)
    _, M, n_dirs = visibility_matrix(sc, G, N, reach.check, rig.base_T_scene,
                                     rig.camera.sensor, cfg.d_rec(), ecfg)
    return reach, ecfg, G, N, M, n_dirs


def _min_nb(rig, cfg):
    from surfcli.nbv import classification as cl

    return cl.scaled_min_neighbours(cfg.classify.min_neighbours,
                                    float(rig.camera.sensor.K[0, 0]), cfg.d_rec())


def _baseline(res, rig, cfg, kind: str, n: int, seed: int = 0):
    """Record ``n`` views of a fixed semicircle (``kind='semicircle'``) or random reachable
    hemisphere views (``'random'``) aimed at the NBV run's wound point, align them as the loop
    does, and return an ``NbvResult`` with the NBV run's volume of interest."""
    from surfcli.nbv.evaluation import NbvEvalConfig, hemisphere_views
    from surfcli.nbv.loop import NbvResult, _align, _Recording
    from surfcli.nbv.voi import camera_looking_along

    reach = _reach(rig)
    S = np.linalg.inv(rig.base_T_scene)
    c_base = res.voi.centre
    c = S[:3, :3] @ c_base + S[:3, 3]
    d = cfg.d_rec()
    if kind == "semicircle":
        # an arc across the wound in the scene's x-z plane (then y-z), -60..60 deg
        ang = np.radians(np.linspace(-60, 60, n)) if n > 1 else np.zeros(1)
        out = []
        for a in ang:
            for plane in ((1, 0), (0, 1)):
                u = np.array([plane[0] * np.sin(a), plane[1] * np.sin(a), np.cos(a)])
                T = camera_looking_along(c + d * u, -u)
                Rz = [np.array([[np.cos(r), -np.sin(r), 0, 0], [np.sin(r), np.cos(r), 0, 0],
                                [0, 0, 1, 0], [0, 0, 0, 1.0]]) for r in np.radians([0, 90, 180,
                                                                                     270])]
                cand = np.stack([rig.base_T_scene @ T @ R for R in Rz])
                ok, _ = reach.check(cand)
                if ok.any():
                    out.append(cand[int(np.argmax(ok))])
                    break
        views = np.stack(out)
    else:
        V = hemisphere_views(c, d, NbvEvalConfig(polar_max_deg=60.0, rolls=1))
        B = rig.base_T_scene @ V
        ok, _ = reach.check(B)
        idx = np.flatnonzero(ok)
        rng = np.random.default_rng(seed)
        views = B[rng.permutation(idx)]  # recorded in this order until n are taken
    recs = []
    cycles = []
    from surfcli.errors import UnreachableError

    for k, T in enumerate(views):
        if len(recs) >= n:
            break
        try:
            rig.move_camera(T)
        except UnreachableError:  # joint-space path blocked from the current pose
            continue
        f = rig.capture(index=len(recs))
        recs.append(_Recording(f))

        class _C:  # what evaluate_nbv (and NbvResult.final_cloud) needs of a cycle
            frame = f
            empty = False
        cycles.append(_C())
    out = NbvResult(cycles, [], 0, res.voi, np.zeros((0, 4, 4)), kind, config=cfg.to_dict())
    if len(recs) >= 2:
        _align(recs, cfg, out)
    out.base_T_cam = np.stack([r.pose for r in recs])
    return out


def _exact_rows(tag: str, ex: dict, k: int, reachable: int, tried: int) -> list[dict]:
    """The exact oracle's rows (``surfcli.nbv.evaluation.exact_oracle``)."""
    rows = ex["exact"]
    r = rows[min(k, len(rows)) - 1]
    curve = ", ".join(f"{100 * q['share']:.2f}" + ("" if q["optimal"] else
                                                   f" (<= {100 * q['bound']:.2f})")
                      for q in rows)
    st = ("all proven optimal" if all(q["optimal"] for q in rows) else
          "not all proven: " + "; ".join(f"k={q['k']} {q['status']}" for q in rows
                                          if not q["optimal"]))
    mv = ex["min_views"]
    share = 100 * ex["share_target"]
    return [
        {"name": f"nbv {tag} exact bound: best {k} views (MILP)", "unit": "%",
         "value": round(100 * r["share"], 2), "target": "bound",
         "note": f"max coverage of the reachable-visible wound on true visibility (as the "
                 f"greedy row), MILP (scipy milp / HiGHS, gap 0) over the {reachable} "
                 f"reachable of {tried} hemisphere views, a discretisation: a bound for that "
                 f"candidate set, not for arbitrary poses; {ex['samples']} samples merged "
                 f"into {ex['elements']} visibility signatures; k=1..{len(rows)}: {curve}; "
                 f"{st}; {ex['seconds']:.0f} s"},
        {"name": f"nbv {tag} views needed for {share:.0f} % (MILP)", "unit": "views",
         "value": mv["views"], "target": f"<={k}",
         "note": f"fewest of the same candidate views that see >= {share:.0f} % of the "
                 f"reachable-visible wound on true visibility: {mv['status']}, proven lower "
                 f"bound {mv['lower_bound']}, sees {100 * mv['share']:.2f} %"}]


def _loop_rows(kind: str, robot: str, sensor: str, target_views: str, baselines: bool):
    from surfcli.nbv.evaluation import (NbvEvalConfig, evaluate_nbv, reachable_visible,
                                        wound_samples)
    from surfcli.measure.bedcheck import bed_check
    from surfcli.nbv.loop import NbvConfig, run_nbv

    sc, rig = _setup(kind, robot, sensor)
    cfg = NbvConfig(robot=robot, sensor=sensor, max_views=6)  # 6: shows a miss of <= 5
    t, c = time.perf_counter(), time.process_time()
    res = run_nbv(rig, cfg, bed_check=bed_check)
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    tag = f"{kind} {robot}+{sensor}"
    rows = [{"name": f"nbv {tag} views", "value": res.views, "unit": "views",
             "target": target_views,
             "note": f"stop: {res.stop_reason}; path {res.path_length_m:.2f} m; loop "
                     f"{wall:.0f} s wall / {cpu:.0f} s CPU; failure: {res.failure}"}]
    if res.failure or not res.cycles:
        return rows
    reach = _reach(rig)
    mn = _min_nb(rig, cfg)
    ecfg = NbvEvalConfig(exact_max_views=8)
    G, N = wound_samples(sc, ecfg.gt_samples)
    rv = reachable_visible(sc, G, N, reach.check, rig.base_T_scene, rig.camera.sensor,
                           cfg.d_rec(), ecfg)
    ev = evaluate_nbv(res, sc, rig.base_T_scene, reach.check, rig.camera.sensor, cfg.d_rec(),
                      mn, ecfg, reachable=rv)
    k_target = int(target_views.replace("<=", "").split("-")[-1])
    rows += [
        {"name": f"nbv {tag} coverage, reachable-visible wound", "unit": "%",
         "value": round(100 * ev["coverage_dense_reachable"], 2), "target": ">=99",
         "note": f">= {mn} pts within 2 mm (Alg. 2 core); {ev['reachable']}/{ev['views']} "
                 f"hemisphere views reachable, they see "
                 f"{100 * ev['reachable_visible_share']:.1f} % of the wound; with 'a point "
                 f"within 2 mm': {100 * ev['coverage_2mm_reachable']:.2f} %"},
        {"name": f"nbv {tag} oracle: best {res.views} views (greedy, ground truth)",
         "unit": "%", "value": round(100 * ev["greedy"][min(res.views, len(ev["greedy"])) - 1],
                                     2) if ev["greedy"] else 0.0,
         "target": "bound",
         "note": "greedy set cover of the reachable-visible wound on true visibility, 1..8 "
                 "views (a lower bound on the best such views): "
                 + ", ".join(f"{100 * g:.1f}" for g in ev["greedy"])},
        *(_exact_rows(tag, ev["oracle_exact"], k_target, ev["reachable"], ev["views"])
          if "oracle_exact" in ev else []),
        {"name": f"nbv {tag} coverage, whole wound", "unit": "%",
         "value": round(100 * ev["coverage_dense_all"], 2), "target": "report",
         "note": f"'a point within 2 mm': {100 * ev['coverage_2mm_all']:.2f} %"},
        {"name": f"nbv {tag} mean error", "value": round(ev["mean_mm"], 4), "unit": "mm",
         "target": "<=0.15" if sensor == "phoxi-m" else "report",
         "note": f"std {ev['std_mm']:.3f} mm; after ICP to the reference (shift "
                 f"{ev['alignment_shift_mm']:.1f} mm); {ev['n_points']} pts, 1 mm voxels"},
        {"name": f"nbv {tag} share < 0.5 mm", "value": round(100 * ev["lt_05"], 2),
         "unit": "%", "target": ">=98.75" if sensor == "phoxi-m" else "report",
         "note": f"< 0.15 mm {100 * ev['lt_015']:.1f} %, < 0.25 mm {100 * ev['lt_025']:.1f} % "
                 f"(Filko: 63.98 / 86.92 / 98.75)"}]
    if baselines:
        n = res.views
        for b in ("semicircle", "random"):
            br = _baseline(res, rig, cfg, b, n)
            e = evaluate_nbv(br, sc, rig.base_T_scene, reach.check, rig.camera.sensor,
                             cfg.d_rec(), mn, ecfg, reachable=rv)
            rows.append({"name": f"nbv {tag} {b} ({len(br.cycles)} views) coverage, "
                                 f"reachable-visible", "unit": "%",
                         "value": round(100 * e["coverage_dense_reachable"], 2),
                         "target": f"< NBV ({100 * ev['coverage_dense_reachable']:.2f})",
                         "note": f"whole wound {100 * e['coverage_dense_all']:.2f} %; "
                                 f"2 mm-criterion {100 * e['coverage_2mm_reachable']:.2f} %"})
    return rows


def _speed_rows() -> list[dict]:
    from surfcli.nbv.planner import arm_reach
    from surfcli.nbv.rigs import wound_base_T_scene
    from surfcli.nbv.scoring import Camera, score_poses
    from surfcli.nbv.voi import camera_looking_along
    from surfcli.rig.sim.sensors import get_sensor
    from surfcli.robot.rigfile import default_rig

    rig = default_rig("ur5e", "phoxi-m")
    bTs = wound_base_T_scene("ur5e")
    reach = arm_reach(rig.model(), rig.tool_T_cam, None, bTs, rig.sensor_body())
    rng = np.random.default_rng(0)
    d = rng.normal(size=(1000, 3))
    d[:, 2] = np.abs(d[:, 2]) + 0.5
    d /= np.linalg.norm(d, axis=1)[:, None]
    c = bTs[:3, :3] @ np.array([0, 0, 0.1]) + bTs[:3, 3]
    T = camera_looking_along(c + 0.65 * d, -d)
    fp = c + rng.normal(0, 0.02, (2000, 3))
    fn = np.tile([0, 0, 1.0], (2000, 1))
    cam = Camera.from_sensor(get_sensor("phoxi-m"))
    walls, cpus = [], []
    for _ in range(5):
        t, cp = time.perf_counter(), time.process_time()
        score_poses(T, np.zeros(1000), c, fp, fn, np.zeros((0, 3)), np.zeros((0, 3)),
                    np.zeros(0), cam)
        reach.check(T)
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - cp)
    return [{"name": "nbv score + reachability, 1000 poses x 2000 frontier pts",
             "value": round(float(np.median(walls)), 3), "unit": "s wall", "target": "<0.5",
             "note": f"median of 5; CPU {np.median(cpus):.3f} s; no scene collider (IK, "
                     f"limits, self-collision)"}]


def _plan_1m_rows() -> list[dict]:
    """One planning step (Alg. 1-5, Eq. 1, §5.6) on a 1M-point analysis cloud: the
    pressure-ulcer recordings (all pixels, not cropped to the volume) of a 2-view run."""
    from surfcli.nbv import classification as cl
    from surfcli.nbv.dplanes import DPlaneConfig, dplane_hypotheses, find_dplanes, near_tree
    from surfcli.nbv.hypotheses import estimate_normals, frontier_hypotheses
    from surfcli.nbv.loop import NbvConfig, _score_inputs, subsample_frontier
    from surfcli.nbv.planner import plan_next_view
    from surfcli.nbv.scoring import Camera, score_poses
    from surfcli.nbv.voi import camera_looking_along

    sc, rig = _setup("wound-pressure", "ur5e", "phoxi-m")
    cfg = NbvConfig()
    S = rig.base_T_scene
    frames = []
    for ang in (0.0, 25.0):
        a = np.radians(ang)
        u = np.array([np.sin(a), 0, np.cos(a)])
        T = S @ camera_looking_along(np.array([0, 0, 0.1]) + 0.65 * u, -u)
        rig.move_camera(T)
        frames.append(rig.capture())
    pts = []
    for f in frames:
        p, _ = f.points_cam()
        pts.append(p @ f.base_T_cam[:3, :3].T + f.base_T_cam[:3, 3])
    P0 = np.concatenate(pts)
    n_target = 1_000_000
    P0 = P0[np.random.default_rng(0).permutation(len(P0))[:n_target]]
    f = frames[-1]
    reach = _reach(rig)
    cam = Camera.from_sensor(rig.camera.sensor)
    ccfg = cl.ClassifyConfig(min_neighbours=_min_nb(rig, cfg))
    la0 = os.getloadavg()
    t, cp = time.perf_counter(), time.process_time()
    st = cl.classify_points(cl.PointClasses(), P0, np.ones(len(P0), bool),
                            np.zeros(len(P0), bool), 0, ccfg)
    t_cls = time.perf_counter() - t
    E = cl.detect_edge_pixels(f.depth_m, None, ccfg.edge_threshold_m, ccfg.edge_gap_px)
    v, u = np.nonzero(E)
    pc = np.column_stack(((u - f.K[0, 2]) * f.depth_m[v, u] / f.K[0, 0],
                          (v - f.K[1, 2]) * f.depth_m[v, u] / f.K[1, 1], f.depth_m[v, u]))
    pe = pc @ f.base_T_cam[:3, :3].T + f.base_T_cam[:3, 3]
    planes, _ = find_dplanes(np.column_stack((u, v)), pe, f.base_T_cam[:3, 3],
                             near_tree(pts[0], pe, DPlaneConfig().overlap_radius_m), 1, 0,
                             DPlaneConfig())
    t_dp = time.perf_counter()
    n_front = int(st.frontier.sum())
    fi, w = subsample_frontier(np.flatnonzero(st.frontier), cfg.max_frontier_points, cfg.seed)
    fn = estimate_normals(st.points, st.points[fi], np.tile(f.base_T_cam[:3, 3], (len(fi), 1)))
    t_nrm = time.perf_counter()
    H, _ = frontier_hypotheses(st.points[fi], fn, cfg.d_rec(), cfg.frontier, n_total=n_front)
    t_h = time.perf_counter()
    H += dplane_hypotheses(planes, cfg.d_rec())
    inputs = _score_inputs(f.base_T_cam[:3, 3], st.points[fi], fn, planes, w)
    if H:
        s, nv, dd = score_poses(np.stack([h.base_T_cam for h in H]),
                                np.array([h.size for h in H]), cam=cam, **inputs)
        for h, a in zip(H, s):
            h.score = float(a)
    plan = plan_next_view(H, np.stack([fr.base_T_cam[:3, 3] for fr in frames]), reach,
                          inputs, cam)
    t_end = time.perf_counter()
    wall, cpu = t_end - t, time.process_time() - cp
    la = os.getloadavg()
    return [{"name": f"nbv plan one view, {len(P0) / 1e6:.2f}M-point cloud",
             "value": round(wall, 2), "unit": "s wall", "target": "<1",
             "note": f"CPU {cpu:.2f} s; wall: Alg. 2 grid density {t_cls:.2f}, Alg. 1 + "
                     f"DPlanes {t_dp - t - t_cls:.2f}, normals {t_nrm - t_dp:.2f}, Alg. 3 "
                     f"{t_h - t_nrm:.2f}, Eq. 1 + §5.6 {t_end - t_h:.2f} s; {n_front} frontier "
                     f"({len(fi)} used, docs/nbv.md Speed), {len(planes)} DPlanes, "
                     f"{len(H)} hypotheses; "
                     f"{'a view' if plan.base_T_cam is not None else 'no view'} chosen; "
                     f"load average {la0[0]:.1f} before, {la[0]:.1f} after"}]


def _merged(base: dict, over: dict) -> dict:
    """``base`` with ``over``'s values (nested dicts merged key by key)."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merged(out.get(k) or {}, v) if isinstance(v, dict) else v
    return out


def _study_case(kind: str, seed: int, robot: str, sensor: str, max_views: int = 8,
                settings: dict | None = None, time_limit_s: float = 60.0) -> dict:
    """One phantom x seed x rig of the oracle study: NBV's views and coverage against the
    exact optimum of the candidate set (``surfcli.nbv.evaluation``'s MILP oracle) at the
    number of views NBV used, the fewest candidate views the oracle needs for the coverage
    NBV reached, accuracy, and the lowest planned camera (scene frame z)."""
    from surfcli.nbv.evaluation import evaluate_nbv, max_coverage_exact, min_views_exact
    from surfcli.measure.bedcheck import bed_check
    from surfcli.nbv.loop import NbvConfig, run_nbv
    from surfcli.nbv.rigs import wound_rig_file
    from surfcli.rig.capture import CaptureConfig
    from surfcli.rig.registry import build_sim
    from surfcli.rig.sim.phantoms import make_phantom

    sc = make_phantom(kind, seed=seed)
    rf = wound_rig_file(robot, sensor, tempfile.mkdtemp())
    rig, _ = build_sim(CaptureConfig(sensor=sensor, robot=robot, seed=seed), scene=sc,
                       rig_file=rf)
    from surfcli.fields import config_from_dict

    cfg = NbvConfig(robot=robot, sensor=sensor, max_views=max_views, seed=seed)
    if settings:   # --set '{"occlusion": {"enabled": false}}': NbvConfig fields, nested
        cfg = config_from_dict(NbvConfig, _merged(cfg.to_dict(), settings))
    t = time.perf_counter()
    res = run_nbv(rig, cfg, bed_check=bed_check)
    wall = time.perf_counter() - t
    S = np.linalg.inv(rig.base_T_scene)
    planned = np.array([(S @ c.base_T_cam_planned)[2, 3] for c in res.cycles]) \
        if res.cycles else np.zeros(0)
    out = {"kind": kind, "seed": seed, "rig": f"{robot}+{sensor}", "views": res.views,
           "stop": res.stop_reason, "exit": 1 if res.failure else 0, "failure": res.failure,
           "min_camera_z_m": float(planned.min()) if len(planned) else None,
           "empty_views": sum(1 for c in res.cycles if getattr(c, "empty", False)),
           "completeness": res.completeness, "unseen": res.unseen,
           "loop_s": round(wall, 1)}
    if res.failure or not res.cycles:
        return out
    reach, ecfg, G, N, M, n_dirs = _truth_visibility(sc, rig, cfg)
    seen = M.any(axis=0)
    ev = evaluate_nbv(res, sc, rig.base_T_scene, reach.check, rig.camera.sensor, cfg.d_rec(),
                      _min_nb(rig, cfg), ecfg, reachable=(seen, {"views": n_dirs,
                                                                 "reachable": len(M)}))
    cov = ev["coverage_dense_reachable"]
    opt = max_coverage_exact(M, res.views, time_limit_s=time_limit_s)
    mv = min_views_exact(M, min(max(cov, 1e-6), 1.0), time_limit_s=2 * time_limit_s)
    greedy = greedy_curve(M, max(res.views, 12))
    # under load HiGHS may stop at its time limit with a poor incumbent (or none): the
    # optimum lies in [best known, proven bound]; greedy's k views are a known solution
    g_k = greedy[min(res.views, len(greedy)) - 1] if greedy else 0.0
    best = max(opt.share if np.isfinite(opt.share) else 0.0, g_k)
    ub = opt.bound if opt.optimal or np.isfinite(opt.bound) else 1.0
    g_fewest = next((i + 1 for i, g in enumerate(greedy) if g >= cov), None)
    out.update({"oracle_best_known": round(best, 4), "oracle_upper_bound": round(ub, 4),
                "ratio_conservative": round(cov / ub, 4) if ub > 0 else None,
                "ratio_vs_best_known": round(cov / best, 4) if best > 0 else None,
                "ratio_vis_vs_best_known": round(ev["coverage_visibility"] / best, 4)
                if best > 0 else None,
                "greedy_fewest_views": g_fewest,
                "fewest_lower_bound": None if not np.isfinite(mv.bound) else int(mv.bound)})
    out.update({"coverage": round(cov, 4), "coverage_2mm": round(ev["coverage_2mm_reachable"], 4),
                "coverage_vis": round(ev["coverage_visibility"], 4),
                "coverage_vis_per_view": ev["coverage_visibility_per_view"],
                "ratio_vis": round(ev["coverage_visibility"] / opt.share, 4)
                if opt.share > 0 else None,
                "greedy_per_view": greedy[:res.views],
                "oracle_at_views": round(opt.share, 4), "oracle_optimal": bool(opt.optimal),
                "ratio": round(cov / opt.share, 4) if opt.share > 0 else None,
                "oracle_fewest_views": int(mv.k), "fewest_optimal": bool(mv.optimal),
                "view_excess": res.views - int(mv.k),
                "reachable_visible_share": round(ev["reachable_visible_share"], 4),
                "mean_mm": round(ev["mean_mm"], 4), "lt_05": round(ev["lt_05"], 4)})
    return out


def _ceiling_case(kind: str, seed: int, robot: str, sensor: str, ks=range(2, 7),
                  time_limit_s: float = 60.0) -> dict:
    """What joint planning can reach at all, on the ground-truth visibility matrix of the
    oracle study (``_study_case``'s ``M``): for each k, the exact k-view optimum (MILP),
    greedy set cover, greedy + 1-swap local search (``surfcli.nbv.cover``), and the same
    three with the first view fixed to the one the loop records first (detection and
    ``first_pose``, the same for every planner: ``run_nbv`` with ``max_views = 1``), i.e.
    the ceiling of any planner that keeps its first view. Shares of the reachable-visible
    wound samples (what some candidate view sees); ratios to the unconstrained optimum."""
    from surfcli.nbv.cover import greedy_cover, joint_cover
    from surfcli.nbv.evaluation import max_coverage_exact, views_see
    from surfcli.measure.bedcheck import bed_check
    from surfcli.nbv.loop import NbvConfig, run_nbv
    from surfcli.nbv.rigs import wound_rig_file
    from surfcli.rig.capture import CaptureConfig
    from surfcli.rig.registry import build_sim
    from surfcli.rig.sim.phantoms import make_phantom

    t0 = time.perf_counter()
    sc = make_phantom(kind, seed=seed)
    rf = wound_rig_file(robot, sensor, tempfile.mkdtemp())
    rig, _ = build_sim(CaptureConfig(sensor=sensor, robot=robot, seed=seed), scene=sc,
                       rig_file=rf)
    cfg = NbvConfig(robot=robot, sensor=sensor, max_views=1, seed=seed)
    res = run_nbv(rig, cfg, bed_check=bed_check)
    out = {"kind": kind, "seed": seed, "rig": f"{robot}+{sensor}"}
    if res.failure or not res.cycles:
        out["failure"] = res.failure or "no first view"
        return out
    S = np.linalg.inv(rig.base_T_scene)
    reach, ecfg, G, N, M, n_dirs = _truth_visibility(sc, rig, cfg)
    seen = M.any(axis=0)
    first = views_see(sc, G, N, S @ res.cycles[0].frame.base_T_cam, rig.camera.sensor,
                      ecfg)[0] & seen
    share = lambda m: round(float(m[seen].mean()), 4)  # noqa: E731
    def union(v):
        return M[np.asarray(v, int)].any(axis=0) if len(v) else np.zeros_like(seen)
    out.update({"reachable_views": int(len(M)), "view_directions": int(n_dirs),
                "first_view": share(first), "rows": []})
    for k in ks:
        ex = max_coverage_exact(M, k, time_limit_s=time_limit_s)
        gr = greedy_cover(M, k)
        gs, _ = joint_cover(M, k)
        # first view fixed: k - 1 more views on what it does not see
        w_rest = (seen & ~first).astype(float)
        if k - 1 >= 1 and w_rest.sum() > 0:
            exf = max_coverage_exact(M, k - 1, weights=w_rest, time_limit_s=time_limit_s)
            ex_f = share(first | union(exf.views)) if len(exf.views) else float("nan")
            ub_f = round(float((first.sum() + exf.bound * w_rest.sum()) / seen.sum()), 4)
            f_opt = bool(exf.optimal)
        else:
            ex_f = ub_f = share(first)
            f_opt = True
        grf = greedy_cover(M, k - 1, covered=first)
        gsf, _ = joint_cover(M, k - 1, covered=first)
        best = max(ex.share if np.isfinite(ex.share) else 0.0, share(union(gs)))
        row = {"k": k, "exact": round(float(ex.share), 4), "exact_bound": round(ex.bound, 4),
               "exact_optimal": bool(ex.optimal), "greedy": share(union(gr)),
               "greedy_swap": share(union(gs)), "first_exact": ex_f,
               "first_exact_bound": ub_f, "first_exact_optimal": f_opt,
               "first_greedy": share(first | union(grf)),
               "first_greedy_swap": share(first | union(gsf))}
        for key in ("greedy", "greedy_swap", "first_exact", "first_greedy",
                    "first_greedy_swap"):
            row[f"ratio_{key}"] = round(row[key] / best, 4) if best > 0 else None
        out["rows"].append(row)
    out["seconds"] = round(time.perf_counter() - t0, 1)
    return out


def ceiling(kinds, seeds, rigs, out=None) -> list[dict]:
    """``_ceiling_case`` for every phantom x seed x rig; one JSON line per case
    (``python bench/bench_nbv.py --ceiling``)."""
    import json
    import sys

    rows = []
    for robot, sensor in rigs:
        for kind in kinds:
            for seed in seeds:
                try:
                    r = _ceiling_case(kind, int(seed), robot, sensor)
                except Exception as exc:   # a crash is a result, not the end of the table
                    r = {"kind": kind, "seed": int(seed), "rig": f"{robot}+{sensor}",
                         "failure": f"{type(exc).__name__}: {exc}"}
                rows.append(r)
                print(json.dumps(r), file=out or sys.stdout, flush=True)
    return rows


def ceiling_markdown(cases: list[dict]) -> str:
    """The table of ``_ceiling_case`` answers (docs/nbv.md): per case, the exact optimum at
    each k (%; "*" not proven within the time limit: best known, then HiGHS' bound) and the
    ratios to it (to the best known where not proven) of greedy, greedy + swap, and, with
    the first view fixed, the exact optimum and greedy + swap; below 0.95 in bold."""
    rows = [r for r in cases if r.get("rows")]
    if not rows:
        return ""
    ks = [q["k"] for q in rows[0]["rows"]]
    out = ["| case | first view (%) | | " + " | ".join(f"k = {k}" for k in ks) + " |",
           "| --- | --- | --- | " + " | ".join("---" for _ in ks) + " |"]
    for r in rows:
        name = f"{r['kind']} s{r['seed']}" + ("" if r["rig"] == "ur5e+phoxi-m"
                                            else f" ({r['rig']})")
        ex = [f"{100 * q['exact']:.1f}" if q["exact_optimal"] else
              f"{100 * max(q['exact'], q['greedy_swap']):.1f}* (<= "
              f"{100 * q['exact_bound']:.1f})" for q in r["rows"]]
        keys = ("greedy", "greedy_swap", "first_exact", "first_greedy_swap")
        if all(q["exact"] == 1.0 and all(q[f"ratio_{k}"] == 1.0 for k in keys)
               for q in r["rows"]):
            out.append(f"| {name} | {100 * r['first_view']:.1f} | exact 100 %, every "
                       f"ratio 1.000 | " + " | ".join("1.000" for _ in ks) + " |")
            continue
        out.append(f"| {name} | {100 * r['first_view']:.1f} | exact (%) | " + " | ".join(ex)
                   + " |")
        for key, label in (("greedy", "greedy"), ("greedy_swap", "greedy + swap"),
                           ("first_exact", "first fixed: exact"),
                           ("first_greedy_swap", "first fixed: greedy + swap")):
            cells = []
            for q in r["rows"]:
                v = q[f"ratio_{key}"]
                cells.append("-" if v is None else f"**{v:.3f}**" if v < 0.95 else f"{v:.3f}")
            out.append(f"| | | {label} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def greedy_curve(M: np.ndarray, k: int) -> list[float]:
    """Greedy set cover on the bool (views, samples) matrix ``M``: the share of what any
    view sees after 1..k views."""
    from surfcli.nbv.cover import greedy_cover

    n = min(k, len(M))
    seen = M.any(axis=0)
    if not seen.any():
        return [0.0] * n
    cov = np.zeros(M.shape[1], bool)
    out = []
    for i in greedy_cover(M, n):
        cov |= M[i]
        out.append(round(float(cov[seen].mean()), 4))
    return out + out[-1:] * (n - len(out))   # greedy stops once nothing is left to add


def study(kinds=("wound-venous", "wound-pressure", "wound-undercut"), seeds=range(5),
          rigs=(("ur5e", "phoxi-m"),), out=None, settings: dict | None = None) -> list[dict]:
    """The oracle study (every wound phantom x seeds x rigs); one JSON line per case on
    ``out`` as it finishes (``python bench/bench_nbv.py --study``)."""
    import json
    import sys

    rows = []
    for robot, sensor in rigs:
        for kind in kinds:
            for seed in seeds:
                try:
                    r = _study_case(kind, int(seed), robot, sensor, settings=settings)
                except Exception as exc:   # a crash is a result of the study, not its end
                    r = {"kind": kind, "seed": int(seed), "rig": f"{robot}+{sensor}",
                         "exit": "crash", "failure": f"{type(exc).__name__}: {exc}"}
                rows.append(r)
                print(json.dumps(r), file=out or sys.stdout, flush=True)
    return rows


def main() -> int:
    """``python bench/bench_nbv.py``: only the two speed rows (seconds, not minutes)."""
    import json
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    if "--ceiling-table" in sys.argv:
        # --ceiling-table FILE...: the markdown table of --ceiling's JSON lines
        files = sys.argv[sys.argv.index("--ceiling-table") + 1:]
        cases = [json.loads(line) for f in files for line in Path(f).read_text().splitlines()
                 if line.startswith("{")]
        print(ceiling_markdown(cases))
        return 0
    if "--ceiling" in sys.argv:
        # --ceiling [--kinds a,b] [--seeds 0,1,..] [--rigs ur5e+phoxi-m,ur3e+d435i]
        a = sys.argv
        opt = lambda k, d: a[a.index(k) + 1].split(",") if k in a else d  # noqa: E731
        ceiling(opt("--kinds", ["wound-pressure", "wound-venous", "wound-undercut"]),
                [int(x) for x in opt("--seeds", ["0", "1", "2"])],
                [tuple(r.split("+")) for r in opt("--rigs", ["ur5e+phoxi-m"])])
        return 0
    if "--study" in sys.argv:
        # --study [--kinds a,b] [--seeds 0,1,..] [--rigs ur5e+phoxi-m,ur3e+d435i]
        # [--set JSON] (NbvConfig fields, e.g. '{"unknown": {"enabled": true}}')
        a = sys.argv
        opt = lambda k, d: a[a.index(k) + 1].split(",") if k in a else d  # noqa: E731
        study(opt("--kinds", ["wound-venous", "wound-pressure", "wound-undercut"]),
              [int(x) for x in opt("--seeds", ["0", "1", "2", "3", "4"])],
              [tuple(r.split("+")) for r in opt("--rigs", ["ur5e+phoxi-m"])],
              settings=json.loads(a[a.index("--set") + 1]) if "--set" in a else None)
        return 0
    for row in _speed_rows() + _plan_1m_rows():
        print(json.dumps(row))
    return 0


def _ceiling_rows(kind: str = "wound-pressure", robot: str = "ur5e",
                  sensor: str = "phoxi-m") -> list[dict]:
    """``_ceiling_case`` on seed 0 as benchmark rows: per k, the kept-first-view ceiling
    and greedy + swap, as ratios to the exact optimum."""
    r = _ceiling_case(kind, 0, robot, sensor, ks=range(2, 6))
    if not r.get("rows"):
        return [{"name": f"nbv {kind} {robot}+{sensor} ceiling", "value": "-", "unit": "",
                 "target": "report", "note": r.get("failure", "")}]
    out = []
    for q in r["rows"]:
        ex = f"{100 * q['exact']:.2f} %" + ("" if q["exact_optimal"] else
                                           f" (not proven, bound {100 * q['exact_bound']:.2f})")
        out.append({"name": f"nbv {kind} {robot}+{sensor} ceiling keeping the first view, "
                            f"{q['k']} views", "value": q["ratio_first_exact"],
                    "unit": "of the optimum", "target": ">=0.95 reachable",
                    "note": f"ground truth, seed 0: exact optimum {ex}; first view alone "
                            f"{100 * r['first_view']:.1f} %; with it kept: exact "
                            f"{100 * q['first_exact']:.2f} %, greedy + swap "
                            f"{q['ratio_first_greedy_swap']:.3f}; unconstrained greedy "
                            f"{q['ratio_greedy']:.3f}, greedy + swap "
                            f"{q['ratio_greedy_swap']:.3f} (docs/nbv.md, the ceiling)"})
    return out


def run() -> list[dict]:
    t0, c0 = time.perf_counter(), time.process_time()
    rows = []
    rows += _speed_rows()
    rows += _plan_1m_rows()
    rows += _loop_rows("wound-venous", "ur5e", "phoxi-m", "1-2", True)
    rows += _loop_rows("wound-pressure", "ur5e", "phoxi-m", "<=5", True)
    rows += _ceiling_rows("wound-pressure", "ur5e", "phoxi-m")
    rows += _loop_rows("wound-undercut", "ur5e", "phoxi-m", "<=8", False)
    rows += _loop_rows("wound-venous", "ur3e", "d435i", "1-2", False)
    rows += _loop_rows("wound-pressure", "ur3e", "d435i", "<=5", False)
    la = os.getloadavg()
    rows.append({"name": "nbv benchmark total", "value": round(time.perf_counter() - t0, 1),
                 "unit": "s wall", "target": "<=600",
                 "note": f"CPU {time.process_time() - c0:.0f} s; load average "
                         f"{la[0]:.1f} / {la[1]:.1f} / {la[2]:.1f} (2 cores)"})
    return rows


if __name__ == "__main__":
    raise SystemExit(main())
