"""Wound measurement benchmark: ``surfcli measure`` against phantom ground truth.

For each wound phantom (wound-pressure and wound-venous, seeds 0-2; wound-undercut seed 0),
the phantom is generated, recorded by next-best-view (``stages.nbv``, at most 4 views, UR5e +
PhoXi M as Filko; and UR3e + D435i) and measured (``stages.measure``). The measured opening
area, bed area, perimeter, maximum depth and volume are compared with ground truth computed
from the phantom's own geometry (``_truth``), not from the measurement's method:

- opening area: the generator's (the rim polyline's area on its best-fit plane);
- perimeter: the length of the generator's rim polyline after the same 1 mm resampling and
  Gaussian smoothing the measurement applies (the surface-nets rim zig-zags on its grid);
- bed area: the surface inside the rim seen straight along the rim plane's normal (rays cast
  down on a 0.25 mm grid, first hits triangulated as a height field; Open3D ray casting):
  the open cavity's floor and walls and, where a wall is undercut, the face across the
  pocket's mouth (docs/measure.md, "What the bed area includes under a flap"). Beside it
  (``bed_area_visible``) the wound mesh's area seen from a point 25 cm above the opening's
  centre, and the whole wound area (with the undermined pocket, the tunnel and overhung
  walls);
- max depth, volume: the cavity (inside the intact body, outside the wounded one, from the
  generator's signed-distance functions) sampled on a grid in the measurement's frame
  (columns along the skin normal n): the "open" cavity is the part of each column above the
  first body sample from outside; volume = open cavity, max depth = the longest open column,
  undermined volume = whole cavity - open cavity; the deepest columns' skin and bed are
  then located by bisection on the signed-distance functions.

Run: PYTHONPATH=. nice -n 10 .venv/bin/python bench/bench_measure.py --record, then --study
(--phoxi: the PhoXi M only), --case KIND SEED SENSOR, --split KIND SEED SENSOR (the
volume's error split by source, ``split_volume_error``), --split-bed RUN SCENE (the bed
area's, ``split_bed_area_error``; RUN and SCENE are folder names in the cache) or --compare (the recordings are cached in the folder
SURFCLI_BENCH_MEASURE, default /tmp/surfcli-bench-measure; --record makes 21: 14 for the study,
a repeat and 6 shrunk wounds for --compare). ``run()`` returns the rows for bench/run.py.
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
    for kind, seed, kw in SHRUNK_PAIRS:
        one(kind, seed, "phoxi-m", **kw)
    for kind, seed in CASES:
        one(kind, seed, "d435i")


COMPARE_REPEAT = {"nbv_seed": 7}
COMPARE_SMALL = {"params": {"wound_size": 0.08}, "tag": "-small"}
SHRUNK_PAIRS = [
    # the smaller pressure ulcer recorded again with NBV seed 7 (4 views)
    ("wound-pressure", 0, {**COMPARE_SMALL, "nbv_seed": 7}),
    ("wound-pressure", 1, COMPARE_SMALL),
    ("wound-pressure", 2, COMPARE_SMALL),
    ("wound-venous", 0, {"params": {"wound_size": 0.044}, "tag": "-small"}),
    ("wound-venous", 1, {"params": {"wound_size": 0.044}, "tag": "-small"}),
]
"""--compare on more shrunk wounds: each against its phantom's default-size recording."""


if __name__ == "__main__" and "--record" in sys.argv:
    record_all()


def _geometry(kind: str, seed: int, params: dict):
    """The generator's geometry object (its signed-distance functions), rebuilt from the
    scene's kind, seed and parameters exactly as the generator builds it."""
    from surfcli.rig.sim.phantoms import wound_pressure as wp, wound_undercut as wu, \
        wound_venous as wv

    cls = {"wound-pressure": (wp.PressureParams, wp.PressureGeometry),
           "wound-venous": (wv.VenousParams, wv.VenousGeometry),
           "wound-undercut": (wu.UndercutParams, wu.UndercutGeometry)}[kind]
    p = cls[0](**params).check()
    return cls[1](p, np.random.default_rng(seed))


def _rim_frame(sc, rim: np.ndarray):
    """The rim's best-fit plane: ``(centre, normal away from the wound, the SVD's vt, the
    wound mesh)``."""
    c = rim.mean(axis=0)
    _, _, vt = np.linalg.svd(rim - c, full_matrices=False)
    n = vt[2]
    wound = next(m for m in sc.meshes if m.role == "wound")
    if np.mean((wound.vertices - c) @ n) > 0:
        n = -n
    return c, n, vt, wound


def truth(scene_dir: Path, h: float = 0.0005, dw: float = 0.00025) -> dict:
    """Ground truth of a wound phantom in the scene frame (see the module docstring)."""
    from surfcli.measure import rim as rimlib
    from surfcli.rig.sim.scene import load_scene

    sc = load_scene(scene_dir)
    gen = sc.generator
    g = _geometry(gen["kind"], gen["seed"], gen["params"])
    rim = np.asarray(sc.polylines["wound_boundary"], float)
    gt = dict(gen["ground_truth"])
    smooth = rimlib.smooth_closed(rimlib.resample_closed(rim, 0.0005), 0.0015 / 0.0005)
    out = {"perimeter": rimlib.closed_length(smooth),
           "opening_area_projected": gt["opening_area_m2"],
           "wound_area_all": gt["wound_area_m2"], "cavity_volume_all": gt["volume_m3"]}
    c, n, vt, wound = _rim_frame(sc, rim)
    e1, e2 = vt[0], np.cross(n, vt[0])
    uv = np.column_stack(((rim - c) @ e1, (rim - c) @ e2))
    lo, hi = uv.min(axis=0) - 0.005, uv.max(axis=0) + 0.005
    wv_ = (wound.vertices - c) @ n
    ws = np.arange(wv_.min() - 0.003, 0.006, dw)[::-1]      # top down
    us, vs = np.arange(lo[0], hi[0], h), np.arange(lo[1], hi[1], h)
    U, V = np.meshgrid(us, vs, indexing="ij")
    cols = np.column_stack((U.ravel(), V.ravel()))
    open_vol = 0.0
    cand = []
    for k in range(0, len(cols), 4000):
        cc = cols[k:k + 4000]
        P = (c + cc[:, None, 0:1] * e1 + cc[:, None, 1:2] * e2 + ws[None, :, None] * n)
        flat = P.reshape(-1, 3)
        intact = (g.intact_sdf(flat) < 0).reshape(len(cc), -1)
        body = (g.sdf(flat) < 0).reshape(len(cc), -1)
        cav = intact & ~body
        above = np.cumsum(body, axis=1) > 0        # a body sample at or above (top down)
        opn = cav & ~above
        open_vol += float(opn.sum()) * h * h * dw
        top_i = np.where(intact.any(axis=1), intact.argmax(axis=1), -1)
        has = opn.any(axis=1) & (top_i >= 0)
        if has.any():
            low = opn.shape[1] - 1 - np.argmax(opn[:, ::-1], axis=1)
            d = (low[has] - top_i[has] + 1) * dw
            cand.append(np.column_stack((cc[has], ws[top_i[has]], ws[low[has]], d)))
    # max depth: the deepest columns' two surfaces located by bisection (a sample grid
    # alone overstates the deepest column by up to one sample)
    cand = np.concatenate(cand)
    cand = cand[np.argsort(cand[:, 4])[-64:]]

    def crossing(fn, w_in, w_out):
        """Where ``fn`` < 0 (inside at w_in) turns >= 0 (at w_out), per column."""
        a, b = w_in.copy(), w_out.copy()
        for _ in range(30):
            mid = 0.5 * (a + b)
            q = c + cand[:, 0:1] * e1 + cand[:, 1:2] * e2 + mid[:, None] * n
            inside = fn(q) < 0
            a, b = np.where(inside, mid, a), np.where(inside, b, mid)
        return 0.5 * (a + b)

    top_w = crossing(g.intact_sdf, cand[:, 2], cand[:, 2] + dw)    # intact skin above
    low_w = crossing(g.sdf, cand[:, 3] - dw, cand[:, 3])           # the body below
    max_depth = float(np.max(top_w - low_w))
    out.update({"volume": open_vol, "max_depth": max_depth,
                "undermined_volume": gt["volume_m3"] - open_vol})
    # bed area: the wound surface seen from a point above the opening, and the plan-view
    # surface (the open cavity's floor and walls seen along n)
    out["bed_area_visible"] = _visible_wound_area(sc, wound, c, n)
    out["bed_area"], out["bed_area_sectors"] = _plan_bed_area(sc, rim, c, n, e1, e2)
    return out


def _plan_bed_area(sc, rim, c, n, e1, e2, h: float = 0.00025, sectors: int = 12):
    """Area of the surface inside the rim seen straight along ``-n``: rays cast down along
    ``-n`` on an ``h`` grid over the opening, their first hits triangulated as a height
    field (two triangles per grid cell), the triangles whose centre lies inside the rim (in
    the plane) summed. This is the open cavity's boundary below the opening (its floor and
    walls; where a wall is undercut, the vertical face from the undercut's lip down to the
    floor beneath it, across the mouth of the pocket): the surface that, with the opening,
    closes the open cavity whose volume is ``volume``. Also the area per angular sector of
    the opening (``sectors``, counter-clockwise from e1 about the rim's centroid)."""
    import open3d as o3d
    from matplotlib.path import Path as MplPath

    rs = o3d.t.geometry.RaycastingScene()
    for m in sc.meshes:
        if m.role in ("subject", "wound"):
            rs.add_triangles(o3d.core.Tensor(m.vertices.astype(np.float32)),
                             o3d.core.Tensor(m.triangles.astype(np.uint32)))
    uv = np.column_stack(((rim - c) @ e1, (rim - c) @ e2))
    lo, hi = uv.min(axis=0) - 0.002, uv.max(axis=0) + 0.002
    us, vs = np.arange(lo[0], hi[0], h), np.arange(lo[1], hi[1], h)
    U, V = np.meshgrid(us, vs, indexing="ij")
    top = float(np.max((rim - c) @ n)) + 0.02
    start = c + U.ravel()[:, None] * e1 + V.ravel()[:, None] * e2 + top * n
    rays = np.hstack((start, np.tile(-n, (len(start), 1)))).astype(np.float32)
    t = rs.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(float)
    W = np.where(np.isfinite(t), top - t, np.nan).reshape(U.shape)
    P = np.stack((U, V, W), axis=-1)
    a, b, cc, d = P[:-1, :-1], P[1:, :-1], P[:-1, 1:], P[1:, 1:]
    tris = np.concatenate([np.stack((a, b, d), axis=-2).reshape(-1, 3, 3),
                           np.stack((a, d, cc), axis=-2).reshape(-1, 3, 3)])
    ok = np.all(np.isfinite(tris[:, :, 2]), axis=1)
    tris = tris[ok]
    cen = tris[:, :, :2].mean(axis=1)
    inside = MplPath(uv).contains_points(cen)
    tris, cen = tris[inside], cen[inside]
    area = 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]),
                                axis=1)
    ang = np.mod(np.arctan2(cen[:, 1] - uv[:, 1].mean(), cen[:, 0] - uv[:, 0].mean()),
                 2 * np.pi)
    k = np.minimum((ang / (2 * np.pi) * sectors).astype(int), sectors - 1)
    return float(area.sum()), np.bincount(k, weights=area, minlength=sectors).tolist()


def bed_area_grid_orientations(scene_dir: Path, turns=(0, 15, 30, 45, 60, 75)) -> dict:
    """The true bed area (``truth``'s ``_plan_bed_area``, the same rim, normal and 0.25 mm
    grid) with the grid turned about the normal by each of ``turns`` (degrees) from the
    scene's x axis projected on the rim's plane (one reference for every visit of a phantom;
    ``truth`` orients it along the rim's principal axis). A height field triangulated on a
    grid spans a near-vertical wall or a step (an undercut's mouth) by a staircase of
    triangles whose area depends on the step's direction to the grid, so the spread over
    the turns is the truth's own numerical uncertainty on steep walls (m^2: ``areas``,
    ``spread`` = max - min, and ``principal_turn_deg``: where ``truth``'s grid lies)."""
    from surfcli.rig.sim.scene import load_scene

    sc = load_scene(scene_dir)
    rim = np.asarray(sc.polylines["wound_boundary"], float)
    c, n, vt, wound = _rim_frame(sc, rim)
    x = np.array([1.0, 0.0, 0.0]) - n[0] * n
    x /= np.linalg.norm(x)
    y = np.cross(n, x)
    areas = []
    for t in np.radians(np.asarray(turns, float)):
        e1 = np.cos(t) * x + np.sin(t) * y
        areas.append(_plan_bed_area(sc, rim, c, n, e1, np.cross(n, e1))[0])
    return {"turns_deg": list(turns), "areas": areas, "spread": max(areas) - min(areas),
            "principal_turn_deg": float(np.degrees(np.arctan2(vt[0] @ y, vt[0] @ x)))}


def _visible_wound_area(sc, wound, c, n) -> float:
    """Area of the wound triangles seen from a viewpoint 25 cm above the opening's centre
    (the ray from each triangle's centre to it is unobstructed): the wound surface that a
    view through the opening sees; the undermined pocket and the tunnel are hidden."""
    import open3d as o3d

    rs = o3d.t.geometry.RaycastingScene()
    for m in sc.meshes:
        if m.role in ("subject", "wound"):
            rs.add_triangles(o3d.core.Tensor(m.vertices.astype(np.float32)),
                             o3d.core.Tensor(m.triangles.astype(np.uint32)))
    tri = wound.vertices[wound.triangles]
    cen = tri.mean(axis=1)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    eye = c + 0.25 * n
    d = eye - cen
    dist = np.linalg.norm(d, axis=1)
    d /= dist[:, None]
    start = cen + 2e-4 * d
    rays = np.hstack((start, d)).astype(np.float32)
    t = rs.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    seen = ~np.isfinite(t) | (t >= dist - 2e-4)
    return float(area[seen].sum())


NAMES = ("opening_area_projected", "bed_area", "perimeter", "max_depth", "volume")
TARGETS = {"opening_area_projected": ("rel", 0.02), "bed_area": ("rel", 0.02),
           "perimeter": ("rel", 0.02), "max_depth": ("abs", 0.0005), "volume": ("rel", 0.05)}


def measure_case(run_dir: Path, scene_dir: Path) -> dict:
    from surfcli.runs import layout
    from surfcli.runs.rundir import RunDir
    from surfcli.stages import measure

    t0 = time.perf_counter()
    res = measure.run(RunDir(run_dir), measure.Config(figure=True))
    secs = time.perf_counter() - t0
    tr = truth(scene_dir)
    q = res.body["measures"]
    row = {"run": run_dir.name, "seconds": round(secs, 1), "complete": res.body["complete"]}
    for name in NAMES + ("undermined_volume",):
        v, t = q[name]["value"], tr[name]
        row[name] = {"value": v, "truth": t, "error": v - t,
                     "relative": (v - t) / t if t else None,
                     "uncertainty": q[name]["uncertainty"]}
    row["truth_all"] = {"wound_area_all": tr["wound_area_all"],
                        "cavity_volume_all": tr["cavity_volume_all"]}
    row["undermined_seen_share"] = (q["undermined_volume"]["value"] / tr["undermined_volume"]
                                    if tr["undermined_volume"] > 1e-9 else None)
    (run_dir / layout.MEASURE_DIR / "bench.json").write_text(json.dumps(row, indent=1))
    return row


def study(out: Path = OUT, sensors=("phoxi-m", "d435i")) -> list[dict]:
    rows = []
    for sensor in sensors:
        for kind, seed in CASES:
            run_dir = out / f"{kind}-s{seed}-{sensor}-n{seed}"
            if not (run_dir / "nbv" / "final.ply").is_file():
                continue
            r = measure_case(run_dir, out / "scenes" / f"{kind}-s{seed}")
            r["sensor"] = sensor
            rows.append(r)
            print(json.dumps({"run": r["run"], **{k: (round(r[k]["relative"] * 100, 2)
                                                      if TARGETS[k][0] == "rel" else
                                                      round(r[k]["error"] * 1000, 3))
                                                  for k in NAMES},
                              "undermined_seen": r["undermined_seen_share"]}), flush=True)
    return rows


def markdown(rows: list[dict]) -> str:
    """The study's rows as the docs/benchmarks.md "measure" table: each measure's error
    (relative, or mm for max depth) and, after the slash, |error| / stated uncertainty."""
    head = ("| sensor | run | opening area (projected) | bed area | perimeter | max depth | "
            "volume | undermined (truth, share seen) | complete | s |")
    lines = [head, "| " + " | ".join(["---"] * 10) + " |"]
    for r in sorted(rows, key=lambda r: (r["sensor"], r["run"])):
        cells = []
        for k in NAMES:
            q = r[k]
            ratio = abs(q["error"]) / q["uncertainty"] if q["uncertainty"] > 0 else float("inf")
            v = (f"{100 * q['relative']:+.1f} %" if TARGETS[k][0] == "rel"
                 else f"{1000 * q['error']:+.2f} mm")
            cells.append(f"{v} / {ratio:.2f}")
        und = r["undermined_volume"]["truth"]
        seen = r["undermined_seen_share"]
        cells.append("none" if und < 5e-8 else
                     f"{und * 1e6:.1f} ml, seen {100 * (seen or 0):.2f} %")
        cells.append("yes" if r["complete"] else "no")
        cells.append(f"{r['seconds']:.1f}")
        lines.append(f"| {r['sensor']} | {r['run']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def compare_study(out: Path = OUT) -> dict:
    """--compare: the repeat recording with a rigid motion applied to it, and the smaller
    wound."""
    from surfcli.measure.colour_reg import register_recording
    from surfcli.runs.clouds import Cloud, read_cloud, write_cloud
    from surfcli.runs.rundir import RunDir
    from surfcli.stages import measure

    a = out / "wound-pressure-s0-phoxi-m-n0"
    rep = out / "wound-pressure-s0-phoxi-m-n7"
    moved = out / "wound-pressure-s0-phoxi-m-n7-moved"
    c = read_cloud(rep / "nbv" / "final.ply")
    # the repeat's colours registered from its own views, as measuring its run does (the
    # moved cloud is an --input, which has no views)
    cols, _ = register_recording(RunDir(rep), c.points, c.colors)
    ang = np.radians(25.0)                   # the patient turned 25 deg and moved 6 cm
    R = np.array([[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1]])
    moved_ply = out / "wound-pressure-s0-phoxi-m-n7-moved.ply"
    write_cloud(moved_ply, Cloud(c.points @ R.T + [0.06, -0.03, 0.01], cols))
    measure.run(RunDir(a), measure.Config(figure=False))
    measure.run(RunDir(moved), measure.Config(input=str(moved_ply), figure=False))
    r1 = measure.run(RunDir(moved), measure.Config(compare=(str(a), str(moved)))).body
    small = out / "wound-pressure-s0-small-phoxi-m-n0"
    measure.run(RunDir(small), measure.Config(figure=False))
    r2 = measure.run(RunDir(small), measure.Config(compare=(str(a), str(small)))).body
    ta, ts = truth(out / "scenes" / "wound-pressure-s0"), truth(out / "scenes" /
                                                                "wound-pressure-s0-small")
    pairs = [shrunk_pair(a, small, ta, ts, out)]
    for kind, seed, kw in SHRUNK_PAIRS:
        big = out / f"{kind}-s{seed}-phoxi-m-n{seed}"
        sm = out / f"{kind}-s{seed}{kw['tag']}-phoxi-m-n{kw.get('nbv_seed', seed)}"
        if not (sm / "nbv" / "final.ply").is_file():
            continue
        measure.run(RunDir(big), measure.Config(figure=False))
        measure.run(RunDir(sm), measure.Config(figure=False))
        pairs.append(shrunk_pair(big, sm, truth(out / "scenes" / f"{kind}-s{seed}"),
                                 truth(out / "scenes" / f"{kind}-s{seed}{kw['tag']}"), out))
    return {"repeat_moved": r1, "small": r2,
            "small_truth_change": {k: ts[k] - ta[k] for k in NAMES}, "pairs": pairs}


def shrunk_pair(a: Path, b: Path, ta: dict, tb: dict, out: Path = OUT) -> dict:
    """--compare of two measured visits of wounds of known sizes: per measure the true
    change (from each phantom's ``truth``), the measured one, its error relative to the
    true change and whether that is within 5 % (max depth: within 0.5 mm, its own
    target), with each visit's completeness."""
    from surfcli.runs.rundir import RunDir
    from surfcli.stages import measure

    body = measure.run(RunDir(b), measure.Config(compare=(str(a), str(b)))).body
    row = {"a": a.name, "b": b.name, "visits": body["visits"]}
    for k in NAMES:
        want, got = tb[k] - ta[k], body["changes"][k]["change"]
        ok = (abs(got - want) <= 0.0005 if k == "max_depth"
              else abs(got - want) <= 0.05 * abs(want))
        row[k] = {"true_change": want, "change": got, "error": got - want,
                  "relative": (got - want) / want if want else None, "ok": ok,
                  "uncertainty": body["changes"][k]["uncertainty"]}
    return row


def compare_markdown(pairs: list[dict]) -> str:
    """The shrunk-wound pairs as a table: per measure the true change, the measured change
    and its error relative to the true change (max depth: the error in mm)."""
    head = ("| pair (a -> b) | complete a / b | opening area | bed area | perimeter | "
            "volume | max depth |")
    lines = [head, "| " + " | ".join(["---"] * 7) + " |"]
    fmt = {"opening_area_projected": (1e4, "cm^2"), "bed_area": (1e4, "cm^2"),
           "perimeter": (1e3, "mm"), "volume": (1e6, "ml")}
    for p in pairs:
        cells = [f"{p['a']} -> {p['b']}", " / ".join(
            "yes" if p["visits"][k]["complete"] else "no" for k in ("a", "b"))]
        for k in ("opening_area_projected", "bed_area", "perimeter", "volume"):
            q, (sc, unit) = p[k], fmt[k]
            cells.append(f"{sc * q['true_change']:+.2f} -> {sc * q['change']:+.2f} {unit} "
                         f"({100 * q['relative']:+.1f} %{'' if q['ok'] else ', not met'})")
        q = p["max_depth"]
        cells.append(f"{1e3 * q['true_change']:+.2f} -> {1e3 * q['change']:+.2f} mm "
                     f"({1e3 * q['error']:+.2f} mm)")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _registered_measurement(run_dir: Path, scene_dir: Path):
    """``measure_wound`` on the run's recording registered to the generator's meshes by
    point-to-plane ICP (the base frame's recording sits a millimetre or two from the
    scene's), in the scene frame: (the measurement, the generator's geometry, an Open3D ray
    casting scene of its subject and wound meshes)."""
    import open3d as o3d

    from surfcli.measure.colour_reg import register_recording
    from surfcli.measure.wound import measure_wound
    from surfcli.rig.sim.scene import load_scene
    from surfcli.runs.clouds import read_cloud
    from surfcli.runs.rundir import RunDir

    c = read_cloud(run_dir / "nbv" / "final.ply")
    colors, _ = register_recording(RunDir(run_dir), c.points, c.colors, 0)
    sc = load_scene(scene_dir)
    gen = sc.generator
    g = _geometry(gen["kind"], gen["seed"], gen["params"])
    T = np.asarray(json.loads((run_dir / "rig" / "rig_wound.json").read_text())["base_T_scene"])
    Ti = np.linalg.inv(T)
    meshes = [m for m in sc.meshes if m.role in ("subject", "wound")]
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
        np.vstack([m.vertices for m in meshes])))
    target.estimate_normals()
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(c.points @ Ti[:3, :3].T
                                                             + Ti[:3, 3]))
    for thr in (0.006, 0.003, 0.0015):
        r = o3d.pipelines.registration.registration_icp(
            src, target, thr, np.eye(4),
            o3d.pipelines.registration.TransformationEstimationPointToPlane())
        src.transform(r.transformation)
    m = measure_wound(np.asarray(src.points), colors)
    rs = o3d.t.geometry.RaycastingScene()
    for mesh in meshes:
        rs.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                         o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    return m, g, rs


def split_bed_area_error(run_dir: Path, scene_dir: Path, h: float = 0.00025,
                         turns=(0.0, 22.5, 45.0, 67.5)) -> dict:
    """The bed area's error on one recording split by where it comes from (cm^2), on the
    recording registered to the generator's meshes (``_registered_measurement``). The true
    surface is the generator's, ray cast along the measurement's ``-n`` on an ``h`` grid
    and triangulated as a height field (as ``truth`` does along the generator rim's
    normal); each true triangle belongs to the measured bed triangle over its centre. Per
    measured triangle k (area a_k, true area under it t_k, both times the measurement's
    plan-area scale):

    - ``recorded``: sum (a_k - t_k) over the triangles farther than 3 mm (plan) from every
      bridged one (unrecorded share > 0): recorded surface;
    - the bridged spans and their 3 mm borders (a span's ends and the walls beside it move
      sideways between the measured and the true surface, so the true area beside a span
      lands under its neighbours), split into ``bridged_mouth`` (within 3 mm of a bridged
      triangle over an undermined pocket's mouth: a true triangle under it has a corner on
      a column whose ray, past the first surface, leaves the body into the wound cavity,
      i.e. under a flap) and ``bridged_wall`` (the rest: walls and floor no view recorded);
    - ``footprint``: sum t_k minus the true surface inside the measured rim (the kept
      triangles reach past the rim; the scale to the rim's plan area);
    - ``rim``: the true surface inside the measured rim minus inside the generator's rim
      (both in the measurement's plan), with the parts inside one rim only
      (``rim_outside_true``: inside the measured rim only, ``rim_inside_true``: inside the
      generator's only; ``rim_plan_*``: their plan areas);
    - ``truth_grid``: the true surface inside the generator's rim on this grid (the
      measurement's normal, the grid turned) minus ``truth``'s (the rim plane's normal,
      its grid along the rim's principal axis): a grid triangulated over a near-vertical
      wall or a step spans it by a staircase whose area depends on the grid's direction
      (``bed_area_grid_orientations``); the normals differ by < 1 degree.

    Each term is the mean over the true grid turned by ``turns`` (degrees) in the
    measurement's plane; ``*_spread`` is its range over them (the truth's own numerical
    uncertainty in that term). They sum to the error against ``truth``'s ``bed_area``.
    ``sector_*``: per twelfth of the opening (counter-clockwise from e1 about the generator
    rim's centroid), the local error (recorded + bridged), the bridged area and the rim
    term."""
    from matplotlib.path import Path as MplPath
    from scipy.spatial import cKDTree

    import open3d as o3d

    from surfcli.rig.sim.scene import load_scene

    m, g, rs = _registered_measurement(run_dir, scene_dir)
    f, bt = m.frame, m.bed
    sc = load_scene(scene_dir)
    tr = truth(scene_dir)
    gen_rim = f.to_uvh(np.asarray(sc.polylines["wound_boundary"], float))[:, :2]
    c0 = gen_rim.mean(axis=0)
    box = np.vstack((bt.tri[:, :, :2].reshape(-1, 2), gen_rim))
    half = float(np.max(np.linalg.norm(box - c0, axis=1))) + 0.002
    top = float(np.max(bt.tri[:, :, 2])) + 0.02
    s_ = bt.scale
    nk = len(bt.kept)
    k_of = np.full(len(bt.delaunay.simplices), -1)
    k_of[bt.kept] = np.arange(nk)
    cen_k = bt.tri[:, :, :2].mean(axis=1)
    br = bt.gap > 0
    d_br = cKDTree(cen_k[br]).query(cen_k)[0] if br.any() else np.full(nk, np.inf)
    by_br = d_br <= 0.003

    def sector(uv):
        ang = np.mod(np.arctan2(uv[:, 1] - c0[1], uv[:, 0] - c0[0]), 2 * np.pi)
        return np.minimum((ang / (2 * np.pi) * 12).astype(int), 11)

    sk = sector(cen_k)
    runs = []
    for turn in np.radians(np.asarray(turns, float)):
        # the true grid, turned by ``turn`` about c0 in the measurement's plane
        ax = np.arange(-half, half, h)
        A_, B_ = np.meshgrid(ax, ax, indexing="ij")
        U = c0[0] + np.cos(turn) * A_ - np.sin(turn) * B_
        V = c0[1] + np.sin(turn) * A_ + np.cos(turn) * B_
        start = f.to_xyz(np.column_stack((U.ravel(), V.ravel(), np.full(U.size, top))))
        down = np.tile(-f.n, (len(start), 1))

        def cast(p):
            r = rs.cast_rays(o3d.core.Tensor(np.hstack((p, down)).astype(np.float32)))
            return r["t_hit"].numpy().astype(float)

        t1 = cast(start)
        W = np.where(np.isfinite(t1), top - t1, np.nan).reshape(U.shape)
        # under a flap: past the first surface the ray leaves the body (second hit) into the
        # cavity (the wound's open space inside the intact body) before its third hit
        def fin(t):
            return np.where(np.isfinite(t), t, 0.0)[:, None]

        p1 = start + fin(t1) * down + 1e-5 * down
        t2 = cast(p1)
        p2 = p1 + fin(t2) * down + 1e-5 * down
        t3 = cast(p2)
        mid = p2 + 0.5 * fin(t3) * down
        under = (np.isfinite(t1) & np.isfinite(t2) & np.isfinite(t3)
                 & (g.intact_sdf(mid) < 0) & (g.sdf(mid) > 0)).reshape(U.shape)
        P = np.stack((U, V, W), axis=-1)
        a, b, cc, d = P[:-1, :-1], P[1:, :-1], P[:-1, 1:], P[1:, 1:]
        ua, ub, uc, ud = under[:-1, :-1], under[1:, :-1], under[:-1, 1:], under[1:, 1:]
        tris = np.concatenate([np.stack((a, b, d), axis=-2).reshape(-1, 3, 3),
                               np.stack((a, d, cc), axis=-2).reshape(-1, 3, 3)])
        flap = np.concatenate([(ua | ub | ud).ravel(), (ua | ud | uc).ravel()])
        ok = np.all(np.isfinite(tris[:, :, 2]), axis=1)
        tris, flap = tris[ok], flap[ok]
        cen = tris[:, :, :2].mean(axis=1)
        ta = 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]),
                                  axis=1)
        in_meas = MplPath(m.rim_uv).contains_points(cen)
        in_true = MplPath(gen_rim).contains_points(cen)
        simplex = bt.delaunay.find_simplex(cen)
        k = np.where(simplex >= 0, k_of[np.maximum(simplex, 0)], -1)
        hit = k >= 0
        t_k = np.bincount(k[hit], weights=ta[hit], minlength=nk)
        mouth_k = np.bincount(k[hit], weights=(ta * flap)[hit], minlength=nk) > 0
        mo = br & mouth_k
        d_mo = cKDTree(cen_k[mo]).query(cen_k)[0] if mo.any() else np.full(nk, np.inf)
        by_mo = d_mo <= 0.003
        err = (bt.area - t_k) * s_
        T_meas, T_gen_f = float(ta[in_meas].sum()), float(ta[in_true].sum())
        st = sector(cen)
        runs.append({
            "recorded": float(np.sum(err[~by_br])),
            "bridged_mouth": float(np.sum(err[by_mo])),
            "bridged_wall": float(np.sum(err[by_br & ~by_mo])),
            "footprint": float(t_k.sum() * s_) - T_meas,
            "rim": T_meas - T_gen_f,
            "rim_outside_true": float(ta[in_meas & ~in_true].sum()),
            "rim_inside_true": float(ta[in_true & ~in_meas].sum()),
            "truth_grid": T_gen_f - tr["bed_area"],
            "bridged_mouth_area": float((bt.area * bt.gap * mo).sum() * s_),
            "sector_local": np.bincount(sk, weights=err, minlength=12),
            "sector_rim": (np.bincount(st, weights=ta * in_meas, minlength=12)
                           - np.bincount(st, weights=ta * in_true, minlength=12))})
        plan_a = 0.5 * h * h
        runs[-1]["rim_plan_outside_true"] = float(np.sum(in_meas & ~in_true)) * plan_a
        runs[-1]["rim_plan_inside_true"] = float(np.sum(in_true & ~in_meas)) * plan_a
    out = {"run": run_dir.name, "bed_area": bt.area_m2 * 1e4,
           "truth": tr["bed_area"] * 1e4,
           "bridged": bt.bridged_m2 * 1e4,
           "uncertainty": m.measures["bed_area"]["uncertainty"] * 1e4}
    out["error"] = out["bed_area"] - out["truth"]
    for key in runs[0]:
        v = np.array([r[key] for r in runs]) * 1e4
        if key.startswith("sector_"):
            out[key] = np.round(v.mean(axis=0), 2).tolist()
        else:
            out[key] = float(v.mean())
            if key in ("recorded", "bridged_mouth", "bridged_wall", "footprint", "rim",
                       "truth_grid"):
                out[key + "_spread"] = float(v.max() - v.min())
    out["sector_bridged"] = np.round(np.bincount(sk, weights=bt.area * bt.gap * s_,
                                                 minlength=12) * 1e4, 2).tolist()
    return out


def split_volume_error(run_dir: Path, scene_dir: Path) -> dict:
    """The volume's error on one recording split by where it comes from (ml): the skin
    model (its height minus the intact skin's, inside the rim), the recorded bed (the plan
    view's top minus the generator's first surface below, on recorded pixels), the fill of
    unrecorded pixels (the same on them), and the rim (the true open cavity outside the rim
    minus the rim's pixels with none). The recording is first registered to the generator's
    meshes by point-to-plane ICP (the base frame's recording sits a millimetre or two from
    the scene's), so that the per-pixel truth is the generator's surfaces ray cast along the
    measurement's columns and the intact skin found by bisection on its signed distance."""
    from scipy import ndimage

    from surfcli.measure.planview import fill_nearest

    m, g, rs = _registered_measurement(run_dir, scene_dir)
    f, grid = m.frame, m.grid

    def at(uv, h):
        return f.origin + uv[:, 0:1] * f.e1 + uv[:, 1:2] * f.e2 + h[:, None] * f.n

    def skin_h(uv, lo=-0.08, hi=0.03, n=400):
        hs = np.linspace(hi, lo, n)
        P = (f.origin + uv[:, None, 0:1] * f.e1 + uv[:, None, 1:2] * f.e2
             + hs[None, :, None] * f.n)
        s_ = g.intact_sdf(P.reshape(-1, 3)).reshape(len(uv), n) < 0
        k = np.argmax(s_, axis=1)
        a, b = hs[np.maximum(k - 1, 0)], hs[k]
        for _ in range(30):
            mid = 0.5 * (a + b)
            ins = g.intact_sdf(at(uv, mid)) < 0
            a, b = np.where(ins, a, mid), np.where(ins, mid, b)
        return np.where(s_.any(axis=1), 0.5 * (a + b), np.nan)

    def hit_h(uv, top=0.05):
        start = at(uv, np.full(len(uv), top))
        rays = np.hstack((start, np.tile(-f.n, (len(uv), 1)))).astype(np.float32)
        return top - rs.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(float)

    known, mask = grid.seen, m.mask
    top = fill_nearest(np.where(known, grid.top, np.nan), known)
    S = m.depth + top
    big = ndimage.binary_dilation(mask, iterations=int(np.ceil(8e-3 / grid.px)))
    St = np.full(grid.shape, np.nan)
    Ht = np.full(grid.shape, np.nan)
    uvb = grid.uv_of(big)
    St[big], Ht[big] = skin_h(uvb), hit_h(uvb)
    Dt = np.maximum(St - Ht, 0.0)
    A = grid.px ** 2 * 1e6
    out = {"run": run_dir.name, "volume_ml": float(np.nansum(m.depth[mask]) * A),
           "truth_ml": float(np.nansum(Dt[big]) * A),
           "skin_model_ml": float(np.nansum((S - St)[mask]) * A),
           "recorded_bed_ml": float(np.nansum((Ht - top)[mask & known]) * A),
           "unrecorded_fill_ml": float(np.nansum((Ht - top)[mask & ~known]) * A),
           "rim_ml": float((np.nansum(Dt[mask]) - np.nansum(Dt[big])) * A),
           "uncertainty_ml": m.measures["volume"]["uncertainty"] * 1e6}
    out["error_ml"] = out["volume_ml"] - out["truth_ml"]
    return out


def run() -> list[dict]:
    rows = []
    for r in study():
        for k in NAMES:
            kind, tol = TARGETS[k]
            if kind == "rel":
                rows.append({"name": f"{r['run']} {k} error", "unit": "%",
                             "value": round(100 * r[k]["relative"], 2),
                             "target": f"|e| <= {100 * tol:g}" if r["sensor"] == "phoxi-m"
                             else "reported"})
            else:
                rows.append({"name": f"{r['run']} {k} error", "unit": "mm",
                             "value": round(1000 * r[k]["error"], 3),
                             "target": f"|e| <= {1000 * tol:g}" if r["sensor"] == "phoxi-m"
                             else "reported"})
        rows.append({"name": f"{r['run']} undermined volume seen", "unit": "share",
                     "value": r["undermined_seen_share"] if r["undermined_seen_share"] is not
                     None else "-", "note": "measured lower bound / true undermined volume"})
    return rows


if __name__ == "__main__" and "--study" in sys.argv:
    sens = ("phoxi-m",) if "--phoxi" in sys.argv else ("phoxi-m", "d435i")
    print(markdown(study(sensors=sens)))
if __name__ == "__main__" and "--compare" in sys.argv:
    res = compare_study()
    print(json.dumps(res, indent=1, default=str))
    print(compare_markdown(res["pairs"]))
if __name__ == "__main__" and "--split" in sys.argv:
    # the volume's error split by source: --split KIND SEED SENSOR
    k, sd, sn = sys.argv[sys.argv.index("--split") + 1:][:3]
    print(json.dumps({key: (round(v, 3) if isinstance(v, float) else v) for key, v in
                      split_volume_error(OUT / f"{k}-s{sd}-{sn}-n{sd}",
                                         OUT / "scenes" / f"{k}-s{sd}").items()}))
if __name__ == "__main__" and "--split-bed" in sys.argv:
    # the bed area's error split by source (cm^2): --split-bed RUN_NAME SCENE_NAME
    rn, sn = sys.argv[sys.argv.index("--split-bed") + 1:][:2]
    print(json.dumps({key: (round(v, 3) if isinstance(v, float) else v) for key, v in
                      split_bed_area_error(OUT / rn, OUT / "scenes" / sn).items()}))
if __name__ == "__main__" and "--case" in sys.argv:
    # one case: --case KIND SEED SENSOR
    k, sd, sn = sys.argv[sys.argv.index("--case") + 1:][:3]
    r = measure_case(OUT / f"{k}-s{sd}-{sn}-n{sd}", OUT / "scenes" / f"{k}-s{sd}")
    print(json.dumps({"run": r["run"], **{n: (round(r[n]["relative"] * 100, 2)
                                              if TARGETS[n][0] == "rel" else
                                              round(r[n]["error"] * 1000, 3)) for n in NAMES},
                      "undermined_seen": r["undermined_seen_share"]}), flush=True)
