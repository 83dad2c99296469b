"""The ``measure`` stage: the wound measurements wound care charts (docs/measure.md).

One visit: the rim, perimeter, opening and bed area, length and width, depth, volume,
undermining and tissue colour shares of the recorded wound (``surfcli.measure.wound``),
each with an uncertainty and the share of it that was seen, written to
``measure/measure.json`` (surfcli/measure@1), the rim to ``measure/rim.json`` and the depth
map to ``measure/measure.png``. Two visits (``compare``): the second registered to the first
on the periwound skin, every measure's change, ``measure/compare.json`` and a difference
cloud (``surfcli.measure.compare``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from surfcli import cores
from surfcli.measure.wound import MeasureConfig
from surfcli.stages.result import StageResult

RIM_SOURCES = ("auto", "colour", "mask", "polyline")


@dataclass
class Config:
    """What ``measure`` measures (one visit, or two with ``compare``) and how."""

    input: str | None = None
    """The recorded wound: a cloud (PLY, PCD, NPZ) or a mesh (PLY with faces, OBJ, STL, OFF)
    (default: the run's nbv/final.ply)."""
    units: str = "m"
    """Length unit of --input and --rim-file: m, or mm (converted to metres)."""
    rim: str = "auto"
    """Where the rim comes from: colour (the recorded tissue colours), mask (a per-point
    wound flag in the input, --mask-attribute), polyline (--rim-file), or auto (polyline if
    a rim file is given, else mask if the input has the attribute, else colour)."""
    rim_file: str | None = None
    """A closed rim polyline (JSON points or x y z lines) in the input's frame."""
    mask_attribute: str = "wound"
    """Per-point attribute of the input that flags wound points (nonzero) for --rim mask."""
    body_axis: tuple[float, float, float] | None = None
    """Head-to-toe direction in the input's frame: length is measured along it and width
    across it (default: unknown; length is the longest extent)."""
    scene: str | None = None
    """A phantom's scene folder: its generator's ground truth is added to measure.json
    (``ground_truth``) beside the measures."""
    mesh_spacing_mm: float = 0.5
    """A mesh input is sampled uniformly at about this spacing (seeded)."""
    figure: bool = True
    """Draw measure/measure.png (the depth map with the rim)."""
    compare: tuple[str, str] | None = None
    """Two run directories (first visit, second visit) whose measure.json to compare;
    compare.json and difference.ply go to the second's measure/."""
    colour_registration: bool = True
    """On the run's own NBV recording (no --input), estimate the colour camera's
    registration offset from the recorded views' agreement and re-colour the recording with
    it before the rim is found by colour (``surfcli.measure.colour_reg``)."""
    measure: MeasureConfig = field(default_factory=MeasureConfig)
    """The method's settings (skin model, rim smoothing, colour thresholds)."""


def run(run, config: Config) -> StageResult:
    """Measure the wound of ``run`` (or compare two visits, ``config.compare``)."""
    import json

    import numpy as np

    from surfcli import console
    from surfcli.errors import InputError
    from surfcli.measure import rim as rimlib
    from surfcli.measure.surface import read_surface
    from surfcli.measure.wound import measure_wound
    from surfcli.runs import layout
    from surfcli.runs.jsonio import write_json

    if config.compare is not None:
        return _compare(config)
    cfg = config.measure
    _check(config)
    if config.input is None:
        run.require()
        path = run.path(layout.NBV_FINAL)
        if not path.is_file():
            raise InputError(f"{run.root}: no wound recording ({layout.NBV_FINAL} is missing)",
                             hint="record one with 'surfcli nbv' or 'surfcli scan --job "
                                  "wound', or give --input CLOUD|MESH")
    else:
        from pathlib import Path

        path = Path(config.input)
    points, colors, attrs, kind = read_surface(path, config.units, config.mesh_spacing_mm,
                                               cfg.seed)
    source = config.rim
    if source == "auto":
        source = ("polyline" if config.rim_file else
                  "mask" if config.mask_attribute in attrs else "colour")
    wound = rim = None
    if source == "polyline":
        if not config.rim_file:
            raise InputError("--rim polyline needs --rim-file FILE")
        rim = rimlib.read_rim(config.rim_file, config.units)
    elif source == "mask":
        if config.mask_attribute not in attrs:
            raise InputError(f"{path}: no per-point attribute {config.mask_attribute!r} for "
                             "--rim mask", hint="its attributes: " +
                             (", ".join(sorted(attrs)) or "none"))
        wound = np.asarray(attrs[config.mask_attribute]) != 0
    elif colors is None:
        raise InputError(f"{path}: no colours, so the rim cannot be found by colour",
                         hint="give --rim-file or a mask attribute")
    axis = None if config.body_axis is None else np.asarray(config.body_axis, float)
    registration = None
    if config.input is None and source == "colour" and config.colour_registration:
        from surfcli.measure.colour_reg import register_recording

        colors, registration = register_recording(run, points, colors, cfg.seed)
    run.ensure()
    files = []
    with run.record("measure", _config_dict(config), seed=cfg.seed) as r:
        r.input(path)
        if config.rim_file:
            r.input(config.rim_file)
        m = measure_wound(points, colors, wound=wound, rim=rim, body_axis=axis,
                          unseen_audit=_unseen_audit(run) if config.input is None else None,
                          config=cfg)
        rim_file = write_json(run.path(layout.MEASURE_RIM), "measure-rim", 1, {
            "frame": "input", "units": "m", "closed": True, "source": m.rim_source,
            "points": m.rim_xyz})
        files.append(rim_file)
        body = {"input": _rel(run, path), "input_kind": kind, "units": "m",
                "complete": m.complete, "missing": m.missing,
                "rim": {"source": m.rim_source, "points": int(len(m.rim_xyz)),
                        "file": layout.MEASURE_RIM},
                **{k: v for k, v in m.body().items() if k not in ("complete", "missing")}}
        if registration is not None:
            body["colour_registration"] = registration.to_dict()
        if config.scene:
            body["ground_truth"] = _ground_truth(config.scene, m.measures)
        out = write_json(run.path(layout.MEASURE_JSON), "measure", 1, body)
        files.append(out)
        if config.figure:
            from surfcli.measure.figure import write_measure_figure

            files.append(write_measure_figure(m, run.path(layout.MEASURE_FIGURE)))
        files.append(run.write_config("measure", _config_dict(config)))
        for f in files:
            r.output(f)
        q = m.measures
        r.results.update({k: q[k]["value"] for k in ("opening_area", "volume", "max_depth")})
        r.results["complete"] = m.complete
    for line in m.missing:
        console.warn(f"measure: {line}")
    q = m.measures
    rows = [("rim", f"{m.rim_source}, {len(m.rim_xyz)} points"),
            ("perimeter", _pm(q["perimeter"], 100, "cm")),
            ("opening area", _pm(q["opening_area"], 1e4, "cm²")),
            ("bed area", _pm(q["bed_area"], 1e4, "cm²")),
            ("length × width", f"{q['length']['value'] * 100:.2f} × "
                               f"{q['width']['value'] * 100:.2f} cm"),
            ("max / mean depth", f"{q['max_depth']['value'] * 1000:.1f} / "
                                 f"{q['mean_depth']['value'] * 1000:.1f} mm"),
            ("volume", _pm(q["volume"], 1e6, "ml")),
            ("undermining", f"{q['undermining_extent']['value'] * 1000:.1f} mm, "
                            f"{q['undermined_volume']['value'] * 1e6:.2f} ml seen"),
            ("tissue red/yellow/black", " / ".join(
                "-" if m.tissue[k] is None else f"{100 * m.tissue[k]:.0f} %"
                for k in ("red", "yellow", "black"))),
            ("complete", "yes" if m.complete else "no: " + "; ".join(m.missing)),
            ("file", out)]
    return StageResult("measure", out, json.loads(out.read_text()), "measure", rows,
                       files=files, warnings=list(m.missing))


def _unseen_audit(run) -> dict | None:
    """The NBV recording's unknown-space audit (``nbv/summary.json`` ``unseen``), or None
    when the run has none (no NBV summary, or one written without the audit: a recording
    without its views' rays cannot tell it). A summary that is not an NBV summary (bad JSON,
    another schema) raises: completeness would otherwise be judged without it."""
    from surfcli.runs import layout
    from surfcli.runs.jsonio import read_json

    path = run.path(layout.NBV_SUMMARY)
    if not path.is_file():
        return None
    a = read_json(path, "nbv-summary", 1).get("unseen")
    return a if isinstance(a, dict) and "unseen_depth_mm" in a else None


def _pm(q: dict, scale: float, unit: str) -> str:
    return f"{q['value'] * scale:.2f} ± {q['uncertainty'] * scale:.2f} {unit}"


def _rel(run, path) -> str:
    from pathlib import Path

    p = Path(path).resolve()
    try:
        return str(p.relative_to(run.root.resolve()))
    except ValueError:
        return str(p)


def _config_dict(config: Config) -> dict:
    import dataclasses

    return dataclasses.asdict(config)


def _check(config: Config) -> None:
    from surfcli.errors import InputError
    from surfcli.runs.clouds import UNITS

    if config.units not in UNITS:
        raise InputError(f"unknown units {config.units!r}", hint="valid: " + ", ".join(UNITS))
    if config.rim not in RIM_SOURCES:
        raise InputError(f"unknown rim source {config.rim!r}",
                         hint="valid: " + ", ".join(RIM_SOURCES))
    if not config.mesh_spacing_mm > 0:
        raise InputError("--mesh-spacing-mm must be > 0")
    c = config.measure
    if not 0 <= c.ring_inner_mm < c.ring_outer_mm:
        raise InputError("the periwound ring needs 0 <= inner < outer")
    if c.pixel_mm is not None and not 0.05 <= c.pixel_mm <= 5:
        raise InputError("--pixel-mm must be in [0.05, 5]")
    if config.body_axis is not None:
        import numpy as np

        a = np.asarray(config.body_axis, float)
        if a.shape != (3,) or not np.all(np.isfinite(a)) or not np.linalg.norm(a) > 0:
            raise InputError("--body-axis must be three finite numbers, not all zero")


def _ground_truth(scene: str, measures: dict) -> dict:
    """The phantom generator's ground truth beside the matching measures (relative error)."""
    from pathlib import Path

    from surfcli.errors import InputError
    from surfcli.runs.jsonio import read_json

    p = Path(scene) / "scene.json"
    if not p.is_file():
        raise InputError(f"{scene}: not a scene folder (no scene.json)")
    doc = read_json(p, "scene", 1)
    gt = (doc.get("generator") or {}).get("ground_truth")
    if not gt:
        raise InputError(f"{scene}: the scene has no generator ground truth (not a phantom)")
    pairs = {"opening_area_projected": "opening_area_m2", "max_depth": "max_depth_m",
             "undermining_extent": "undermining_m"}
    out = {"generator": gt, "errors": {}}
    for name, key in pairs.items():
        if key in gt and gt[key]:
            v = measures[name]["value"]
            out["errors"][name] = {"truth": gt[key], "error": v - gt[key],
                                   "relative": (v - gt[key]) / gt[key]}
    out["note"] = ("the generator's wound_area_m2 and volume_m3 include the undermined pocket "
                   "and the tunnel (bed_area and volume do not); its max_depth_m is nominal "
                   "for wound-pressure and wound-venous; bench/bench_measure.py computes the "
                   "matching truths")
    return out


def _load_visit(run_dir: str):
    """A measured visit: its run, measure.json body, rim (k, 3), input points and path."""
    from pathlib import Path

    import numpy as np

    from surfcli.errors import InputError
    from surfcli.runs import layout
    from surfcli.runs.jsonio import read_json
    from surfcli.runs.rundir import RunDir
    from surfcli.measure.surface import read_surface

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


def _compare(config) -> StageResult:
    """Two visits (``surfcli.measure.compare``): register, changes, difference cloud;
    writes the second visit's measure/compare.json and difference.ply."""
    import json
    from pathlib import Path

    import numpy as np

    from surfcli.errors import InputError
    from surfcli.measure.compare import register_skin, skin_and_bed

    from surfcli.runs import layout
    from surfcli.runs.clouds import Cloud, write_cloud
    from surfcli.runs.jsonio import write_json

    a_dir, b_dir = config.compare
    if Path(a_dir).resolve() == Path(b_dir).resolve():
        raise InputError("--compare needs two different runs")
    run_a, body_a, rim_a, pts_a, src_a = _load_visit(a_dir)
    run_b, body_b, rim_b, pts_b, src_b = _load_visit(b_dir)
    inner = config.measure.ring_inner_mm / 1000
    skin_a, bed_a = skin_and_bed(pts_a, rim_a, body_a["frame"], inner, 0.06)
    skin_b, bed_b = skin_and_bed(pts_b, rim_b, body_b["frame"], inner, 0.06)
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
    # a change is as complete as the two measurements it is made of: what either visit
    # did not see is in that visit's missing list, and in the change's uncertainty
    visits = {k: {"complete": bool(b.get("complete", False)),
                  "missing": list(b.get("missing", []))}
              for k, b in (("a", body_a), ("b", body_b))}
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
            d, i = cKDTree(ref).query(bed, workers=cores.scipy_workers())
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
            "visits": visits, "complete": all(v["complete"] for v in visits.values()),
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
    rows.append(("visits complete", ", ".join(
        f"{k}: " + ("yes" if v["complete"] else "no (" + "; ".join(v["missing"]) + ")")
        for k, v in visits.items())))
    rows.append(("file", out))
    warnings = [] if reg["ok"] else [f"registration failed: {reg['why']}"]
    warnings += [f"visit {k} is incomplete, its changes carry what it did not see: "
                 + "; ".join(v["missing"]) for k, v in visits.items() if not v["complete"]]
    from surfcli import console

    for w in warnings:
        console.warn(f"measure --compare: {w}")
    return StageResult("measure", out, body, f"measure --compare {a_dir} {b_dir}", rows,
                       files=files, warnings=warnings)
