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

from surfcli.measure.wound import MeasureConfig
from surfcli.stages.result import StageResult

RIM_SOURCES = ("auto", "colour", "mask", "polyline")
MESH_SUFFIXES = (".obj", ".stl", ".off", ".glb", ".gltf")
"""Always meshes; a ``.ply`` is a mesh when it has faces."""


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
    measure: MeasureConfig = field(default_factory=MeasureConfig)
    """The method's settings (skin model, rim smoothing, colour thresholds)."""


def run(run, config: Config) -> StageResult:
    """Measure the wound of ``run`` (or compare two visits, ``config.compare``)."""
    import json

    import numpy as np

    from surfcli import console
    from surfcli.errors import InputError
    from surfcli.measure import rim as rimlib
    from surfcli.measure.wound import measure_wound
    from surfcli.runs import layout
    from surfcli.runs.jsonio import write_json

    if config.compare is not None:
        from surfcli.measure.compare import compare_runs

        return compare_runs(config)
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
    run.ensure()
    files = []
    with run.record("measure", _config_dict(config), seed=cfg.seed) as r:
        r.input(path)
        if config.rim_file:
            r.input(config.rim_file)
        m = measure_wound(points, colors, wound=wound, rim=rim, body_axis=axis, config=cfg)
        rim_file = write_json(run.path(layout.MEASURE_RIM), "measure-rim", 1, {
            "frame": "input", "units": "m", "closed": True, "source": m.rim_source,
            "points": m.rim_xyz})
        files.append(rim_file)
        body = {"input": _rel(run, path), "input_kind": kind, "units": "m",
                "complete": m.complete, "missing": m.missing,
                "rim": {"source": m.rim_source, "points": int(len(m.rim_xyz)),
                        "file": layout.MEASURE_RIM},
                **{k: v for k, v in m.body().items() if k not in ("complete", "missing")}}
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


def read_surface(path, units: str = "m", spacing_mm: float = 0.5, seed: int = 0):
    """Points, colours (or None), per-point attributes and ``"cloud"``/``"mesh"`` of a cloud
    file or a mesh file (sampled uniformly by area at ``spacing_mm``, colours interpolated).

    Raises
    ------
    InputError
        Missing, unreadable or empty file, a unit that does not fit the data.
    """
    from pathlib import Path

    import numpy as np

    from surfcli.errors import InputError
    from surfcli.runs.clouds import UNITS, Cloud, check_cloud, read_cloud

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    suffix = path.suffix.lower()
    is_mesh = suffix in MESH_SUFFIXES or (suffix == ".ply" and _ply_has_faces(path))
    if not is_mesh:
        c = read_cloud(path, min_points=100, units=units)
        return c.points, c.colors, c.attributes, "cloud"
    import open3d as o3d

    from surfcli.stdio import native_stdout_to_stderr

    if suffix == ".ply":
        from surfcli.runs.ply import check_ply

        check_ply(path)
    with native_stdout_to_stderr():
        mesh = o3d.io.read_triangle_mesh(str(path))
    V = np.asarray(mesh.vertices, float) * UNITS.get(units, 1.0)
    T = np.asarray(mesh.triangles, np.int64)
    if len(V) == 0 or len(T) == 0:
        raise InputError(f"{path}: no triangles in the mesh")
    if not np.all(np.isfinite(V)):
        raise InputError(f"{path}: mesh has non-finite vertices")
    cols = np.asarray(mesh.vertex_colors, float) if mesh.has_vertex_colors() else None
    tri = V[T]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = float(area.sum())
    if not total > 0:
        raise InputError(f"{path}: the mesh has no area")
    n = int(min(3_000_000, max(1000, np.ceil(total / (spacing_mm / 1000) ** 2))))
    rng = np.random.default_rng(seed)
    k = rng.choice(len(T), n, p=area / total)
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    w = np.column_stack((1 - r1, r1 * (1 - r2), r1 * r2))
    pts = np.einsum("nk,nkd->nd", w, tri[k])
    col = None if cols is None else np.einsum("nk,nkd->nd", w, cols[T[k]])
    c = check_cloud(Cloud(pts, col), str(path), 100, "m")
    return c.points, c.colors, {}, "mesh"


def _ply_has_faces(path) -> bool:
    with open(path, "rb") as f:
        head = f.read(4096)
    end = head.find(b"end_header")
    for line in head[:end if end >= 0 else None].decode("ascii", "replace").splitlines():
        w = line.split()
        if len(w) >= 3 and w[0] == "element" and w[1] == "face":
            try:
                return int(w[2]) > 0
            except ValueError:
                return False
    return False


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
