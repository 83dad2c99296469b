"""Two visits of one wound: the second registered to the first on the periwound skin (the
wound itself changes between visits, the skin around it does not), every measure's change
with its uncertainty, and the bed's signed difference.

Registration: point-to-plane ICP (Open3D) of the second visit's skin (points 5-60 mm outside
its rim, wound points excluded) onto the first's, started from the two rims' frames
(centroid and skin normal matched) at 12 turns about the normal (a rigid motion between
visits can turn the patient); the start with the lowest RMS residual among those that
overlap wins. The measures themselves are intrinsic (lengths, areas, volumes do not change
under a rigid motion), so their changes do not depend on the registration; the
registration places the difference map and is reported with its checks.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from surfcli.errors import InputError


def _load_visit(run_dir: str):
    from surfcli.runs import layout
    from surfcli.runs.jsonio import read_json
    from surfcli.runs.rundir import RunDir
    from surfcli.stages.measure import read_surface

    run = RunDir(run_dir)
    mj = run.path(layout.MEASURE_JSON)
    if not mj.is_file():
        raise InputError(f"{run_dir}: no {layout.MEASURE_JSON}",
                         hint=f"run 'surfcli measure {run_dir}' first")
    body = read_json(mj, "measure", 1)
    rim = np.asarray(read_json(run.path(layout.MEASURE_RIM), "measure-rim", 1)["points"], float)
    src = Path(body["input"])
    src = src if src.is_absolute() else run.root / src
    pts, cols, _, _ = read_surface(src, "m")   # measure.json's input is in metres
    return run, body, rim, pts, src


def _skin_and_bed(points: np.ndarray, rim: np.ndarray, frame: dict, inner: float, outer: float):
    """Masks (n,) of the periwound skin (inner..outer outside the rim, in the plane) and
    the bed (inside the rim)."""
    from matplotlib.path import Path as MplPath
    from scipy.spatial import cKDTree

    o, e1, e2 = (np.asarray(frame[k], float) for k in ("origin", "e1", "e2"))
    uv = np.column_stack(((points - o) @ e1, (points - o) @ e2))
    ruv = np.column_stack(((rim - o) @ e1, (rim - o) @ e2))
    inside = MplPath(ruv).contains_points(uv)
    d, _ = cKDTree(ruv).query(uv, distance_upper_bound=outer + 1e-3, workers=-1)
    return (~inside) & (d >= inner) & (d <= outer), inside


def register_skin(src: np.ndarray, dst: np.ndarray, src_frame: dict, dst_frame: dict,
                  max_dist: float = 0.004, starts: int = 12) -> dict:
    """``dst_T_src`` (4, 4) aligning skin points ``src`` (n, 3) to ``dst`` (m, 3) by
    point-to-plane ICP from ``starts`` turns about the matched frames' normals."""
    import open3d as o3d

    def frame_T(f):
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2] = f["e1"], f["e2"], f["normal"]
        T[:3, 3] = f["origin"]
        return T

    A, B = frame_T(dst_frame), frame_T(src_frame)
    ps = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    pd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(dst))
    pd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.005, max_nn=30))
    best = None
    est = o3d.pipelines.registration.TransformationEstimationPointToPlane()
    crit = o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=30)
    for k in range(starts):
        a = 2 * np.pi * k / starts
        Rz = np.eye(4)
        Rz[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
        init = A @ Rz @ np.linalg.inv(B)
        r = o3d.pipelines.registration.registration_icp(ps, pd, 4 * max_dist, init, est, crit)
        r = o3d.pipelines.registration.registration_icp(ps, pd, max_dist, r.transformation,
                                                        est, crit)
        if r.fitness < 0.5:
            continue
        if best is None or r.inlier_rmse < best[1].inlier_rmse:
            best = (k, r)
    if best is None:
        return {"ok": False, "why": "no start overlapped half of the skin within "
                                    f"{max_dist * 1000:.0f} mm"}
    k, r = best
    T = np.asarray(r.transformation)
    ang = float(np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1))))
    return {"ok": True, "dst_T_src": T, "rmse_m": float(r.inlier_rmse),
            "fitness": float(r.fitness), "start_turn_deg": 360.0 * k / starts,
            "rotation_deg": ang, "translation_m": float(np.linalg.norm(T[:3, 3]))}


def compare_runs(config):
    """The ``measure --compare`` stage body: see the module docstring."""
    import json

    from surfcli.runs import layout
    from surfcli.runs.clouds import Cloud, write_cloud
    from surfcli.runs.jsonio import write_json
    from surfcli.stages.result import StageResult

    a_dir, b_dir = config.compare
    if Path(a_dir).resolve() == Path(b_dir).resolve():
        raise InputError("--compare needs two different runs")
    run_a, body_a, rim_a, pts_a, src_a = _load_visit(a_dir)
    run_b, body_b, rim_b, pts_b, src_b = _load_visit(b_dir)
    inner = config.measure.ring_inner_mm / 1000
    skin_a, bed_a = _skin_and_bed(pts_a, rim_a, body_a["frame"], inner, 0.06)
    skin_b, bed_b = _skin_and_bed(pts_b, rim_b, body_b["frame"], inner, 0.06)
    if skin_a.sum() < 100 or skin_b.sum() < 100:
        from surfcli.errors import NoAnswerError

        raise NoAnswerError("compare failed: too little periwound skin recorded to register "
                            "the visits")
    rng = np.random.default_rng(config.measure.seed)

    def sample(p, k=10000):
        return p if len(p) <= k else p[rng.choice(len(p), k, replace=False)]

    reg = register_skin(sample(pts_b[skin_b]), sample(pts_a[skin_a]), body_b["frame"],
                        body_a["frame"])
    changes = {}
    for name, qa in body_a["measures"].items():
        qb = body_b["measures"].get(name)
        if qb is None or qa["value"] is None or qb["value"] is None:
            continue
        changes[name] = {"a": qa["value"], "b": qb["value"], "change": qb["value"] - qa["value"],
                         "relative": ((qb["value"] - qa["value"]) / qa["value"]
                                      if qa["value"] else None),
                         "uncertainty": float(np.hypot(qa["uncertainty"], qb["uncertainty"])),
                         "unit": qa["unit"]}
    files = []
    run_b.ensure()
    registration = {k: v for k, v in reg.items()}
    registration["method"] = ("point-to-plane ICP (Open3D) of visit b's periwound skin "
                              f"({config.measure.ring_inner_mm:g}-60 mm outside its rim) onto "
                              "visit a's, 12 starts about the matched skin normals; lowest "
                              "RMS residual with at least half the points within 4 mm")
    with run_b.record("measure", {"compare": [str(a_dir), str(b_dir)]},
                      seed=config.measure.seed) as r:
        for p in (run_a.path(layout.MEASURE_JSON), run_b.path(layout.MEASURE_JSON), src_a,
                  src_b):
            r.input(p)
        if reg["ok"]:
            from scipy.spatial import cKDTree

            T = reg["dst_T_src"]
            bed = pts_b[bed_b] @ T[:3, :3].T + T[:3, 3]
            ref = pts_a[bed_a] if bed_a.sum() >= 10 else pts_a
            d, i = cKDTree(ref).query(bed, workers=-1)
            n = np.asarray(body_a["frame"]["normal"], float)
            signed = (bed - ref[i]) @ n    # + : visit b's bed lies higher (filling in)
            lim = max(float(np.percentile(np.abs(signed), 98)), 1e-4)
            t = np.clip(0.5 + 0.5 * signed / lim, 0, 1)
            col = np.column_stack((t, 0.3 * np.ones_like(t), 1 - t))
            files.append(write_cloud(run_b.path(layout.MEASURE_DIFFERENCE), Cloud(
                bed, col, attributes={"signed_distance_m": signed.astype(np.float32),
                                      "nearest_m": d.astype(np.float32)})))
            registration["difference"] = {
                "file": layout.MEASURE_DIFFERENCE, "frame": "visit a's input",
                "mean_signed_m": float(np.mean(signed)),
                "median_abs_m": float(np.median(np.abs(signed))),
                "note": "visit b's bed points registered to visit a, signed distance to a's "
                        "nearest bed point along a's skin normal (+: b higher, filling in)"}
        out = write_json(run_b.path(layout.MEASURE_COMPARE_JSON), "measure-compare", 1, {
            "a": str(a_dir), "b": str(b_dir), "registration": registration,
            "changes": changes})
        files.append(out)
        for f in files:
            r.output(f)
        r.results["registration_ok"] = bool(reg["ok"])
    body = json.loads(out.read_text())
    rows = [("registration", (f"rmse {reg['rmse_m'] * 1000:.2f} mm, fitness "
                              f"{reg['fitness']:.2f}, turn {reg['rotation_deg']:.1f} deg")
             if reg["ok"] else f"failed: {reg['why']}")]
    for name in ("opening_area", "bed_area", "volume", "max_depth", "perimeter"):
        if name in changes:
            c = changes[name]
            rows.append((name, f"{c['a']:.4g} -> {c['b']:.4g} ({c['change']:+.3g} ± "
                               f"{c['uncertainty']:.2g} {c['unit']})"))
    rows.append(("file", out))
    warnings = [] if reg["ok"] else [f"registration failed: {reg['why']}"]
    return StageResult("measure", out, body, f"measure --compare {a_dir} {b_dir}", rows,
                       files=files, warnings=warnings)
