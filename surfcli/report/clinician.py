"""The clinician's part of ``report.html``: what a person at the bedside acts on, first.

A wound run opens with the measurements in clinical units (cm, cm², ml; from
``measure/measure.json``, SI in the file) with their uncertainties and the share of each that
the scan saw, the tissue colour shares, a 3D view of the wound with its rim and a depth map,
and one plain line: "Scan complete" or "Scan incomplete: <what is missing>". A RUS run opens
with "Probe plan ready" or "Probe plan not ready: <why>". The research detail (the stages'
own sections, ``report_sections``) follows.

Decisions where no paper speaks (the papers record and plan; they do not decide for a
clinician):

- **Scan complete** needs all of: the NBV loop ended by its own criterion (``stop_reason``
  ``complete``: no boundary left that a reachable view could see, Filko §5.6; or ``max views``
  reached by the views aimed at the unseen bed after that criterion had stopped it, with
  ``completeness`` ``complete``), no failure,
  ``measure.json`` (when present) saying ``complete``, and, when the run holds an ``eval`` of
  the phantom's wound (simulation), at least ``WOUND_COVERAGE_MIN`` of the wound's true
  surface recorded within τ. The last check is there because NBV's own criterion says
  "complete" on an undercut wound whose hidden walls no view can see (docs/nbv.md: 9-15 %
  coverage); on a patient there is no ground truth and the first three decide.
- **Probe plan ready** needs: a plan (``usplan/trajectory.json``) whose every pose and the
  approach are reachable, a subject that was localised (localize's cluster, not the
  table-removal fallback) or at least found, every registration in the run valid (each
  ``register/*/transforms.json`` ``status`` ``ok``: the validity checks of
  docs/registration.md), the latest ``usplan`` and ``localize`` commands exiting 0, and, with
  ground truth (simulation), the targets of docs/usplan.md: vessel coverage ≥ 0.9, normal
  error median ≤ 3°, p95 ≤ 8°.

A malformed ``measure.json`` or ``rim.json`` does not stop the page (the same rule as every
stage file, docs/report.md): the clinician section still says whether the scan is complete,
shows a warning in place of the measurements, and the warning is listed at the top of the
page and returned to ``surfcli report``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from surfcli.errors import InputError, SurfcliError
from surfcli.report import report_figures as rf
from surfcli.report.report_sections import (Context, Section, esc, kv_table, note,
                                            read_cloud_quietly)
from surfcli.runs import layout

WOUND_COVERAGE_MIN = 0.9
"""Share of the phantom wound's true surface (``eval`` coverage within τ) below which a
scan is called incomplete. The usplan vessel-coverage target (docs/usplan.md) is the same."""
VESSEL_COVERAGE_MIN = 0.9
NORMAL_MEDIAN_MAX_DEG = 3.0
NORMAL_P95_MAX_DEG = 8.0
"""usplan's targets against ground truth (docs/usplan.md, Evaluation)."""
SEEN_WARN = 0.95
"""A measure of which the scan saw less than this share is marked as partly seen."""
MAX_CLINICAL_POINTS = 30_000
"""Points of the wound's neighbourhood drawn in the clinician's 3D view."""

READ_ERRORS = (SurfcliError, KeyError, TypeError, ValueError, IndexError, OSError,
               AttributeError)
"""What a file the clinician's part reads can raise when it is malformed (as html.py's)."""

MEASURE_SCHEMA = ("measure", 1)
# name -> (label a clinician reads, the SI unit the file must give; None: any of UNITS)
MEASURES: dict[str, tuple[str, str | None]] = {
    "length": ("length (longest axis)", "m"),
    "width": ("width (perpendicular to the length)", "m"),
    "opening_area": ("area of the opening (surface spanning the rim)", "m2"),
    "opening_area_projected": ("area of the opening, projected on its plane", "m2"),
    "bed_area": ("wound-bed surface area", "m2"),
    "perimeter": ("perimeter (rim length)", "m"),
    "max_depth": ("maximum depth", "m"),
    "mean_depth": ("mean depth", "m"),
    "volume": ("volume", "m3"),
    "undermined_volume": ("undermined volume", "m3"),
    "undermining_extent": ("undermining extent under the rim", None),
}
UNITS: dict[str, tuple[float, str]] = {"m": (100.0, "cm"), "m2": (1e4, "cm²"),
                                       "m3": (1e6, "ml"), "1": (1.0, "")}
"""SI unit in measure.json -> (factor, clinical unit)."""
TISSUE = (("red", "red (granulation)", "#c0392b"), ("yellow", "yellow (slough)", "#e1b12c"),
          ("black", "black (necrosis)", "#1f2933"))
RIM_COLOUR = "#00b8d9"


# -- the job, the subject, the date: the page title ---------------------------------------
# run.json's job (scan's, or a batch row's) -> the kind of page
_JOBS = {"rus": "rus", "wound": "wound", "scan-rus": "rus", "scan-wound": "wound",
         "study-optimize": "study"}


def job_kind(manifest: dict[str, Any], root: Path) -> str | None:
    """``rus``, ``wound``, ``study`` (batch's optimiser study: research only, no clinician's
    part) or None: from the manifest's job, else from the stages present."""
    job = _JOBS.get(str(manifest.get("job")))
    if job is not None:
        return job
    if (root / layout.NBV_DIR).is_dir() or (root / layout.MEASURE_DIR).is_dir():
        return "wound"
    if any((root / s).is_dir() for s in ("localize", "optimize", "usplan")):
        return "rus"
    return None


JOB_TITLES = {"rus": "Robotic ultrasound (RUS)", "wound": "Wound recording",
              "study": "Optimiser study (RUS sweep heights)", None: "Scan"}


def _scene_generator(p: Path) -> str | None:
    """``phantom KIND, seed N`` (or the scene's name) from a scene folder's scene.json."""
    try:
        doc = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict):
        return None
    gen = doc.get("generator") if isinstance(doc.get("generator"), dict) else {}
    if gen.get("kind"):
        seed = gen.get("seed")
        return f"phantom {gen['kind']}" + (f", seed {seed}" if seed is not None else "")
    return f"scene {doc['name']}" if doc.get("name") else None


def subject_of(manifest: dict[str, Any], root: Path) -> str:
    """What was scanned: the phantom (kind and seed) the run generated or was given, an
    imported recording, or "subject not recorded"."""
    own = root / layout.SCENE / "scene.json"
    if own.is_file():
        got = _scene_generator(own)
        if got:
            return got
    cmds = [c for c in manifest.get("commands", []) if isinstance(c, dict)]
    for c in cmds:  # a scene given with --scene DIR: its scene.json is among the inputs
        for i in c.get("inputs") or []:
            path = str(i.get("path", "")) if isinstance(i, dict) else ""
            if path.endswith("scene.json"):
                p = Path(path) if Path(path).is_absolute() else root / path
                got = _scene_generator(p) if p.is_file() else None
                if got:
                    return got
    for c in cmds:
        res = c.get("results") if isinstance(c.get("results"), dict) else {}
        if c.get("command") == "import" and res.get("source"):
            fmt = f" ({res['format']})" if res.get("format") else ""
            return f"imported {Path(str(res['source'])).name}{fmt}"
    return "subject not recorded"


def scan_date(manifest: dict[str, Any]) -> str:
    """The day (UTC) of the first recording command, else the run's creation day."""
    for c in manifest.get("commands", []):
        if isinstance(c, dict) and c.get("command") in ("capture", "nbv", "import", "scan") \
                and c.get("start"):
            return str(c["start"])[:10]
    return str(manifest.get("created") or "date not recorded")[:10]


def page_title(manifest: dict[str, Any], root: Path) -> str:
    """``<job> · <subject> · <date>``, the page's title and heading."""
    return " · ".join([JOB_TITLES[job_kind(manifest, root)], subject_of(manifest, root),
                       scan_date(manifest)])


# -- measure.json ---------------------------------------------------------------------------
@dataclass
class Measure:
    """One measurement of ``measure.json`` (SI units), checked."""

    name: str
    value: float | None
    unit: str
    uncertainty: float | None
    seen_fraction: float | None
    method: str


@dataclass
class MeasureDoc:
    """``measure/measure.json``, checked, and its rim polyline."""

    path: Path
    complete: bool
    missing: list[str]
    measures: dict[str, Measure]
    tissue: dict[str, float] | None
    thresholds: str
    classified_share: float | None
    """Share of the bed area the colour classes cover (the shares are then of that part)."""
    notes: list[str]
    rim: np.ndarray | None
    """(n, 3) float, metres, the closed rim polyline (first point not repeated)."""
    rim_source: str
    skin_model: str
    body_axis: str
    input: str
    figure: Path | None


def _number(v: Any, what: str, path: Path) -> float | None:
    """A finite number or None (JSON null: not measured); anything else is refused."""
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise InputError(f"{path}: {what} must be a finite number, found {v!r}")
    return float(v)


def read_measure(ctx: Context) -> MeasureDoc | None:
    """``measure/measure.json`` (surfcli/measure@1) and its rim, or None when absent.

    Raises
    ------
    InputError
        Not JSON, another schema, a field of the wrong type, a unit that is not the one the
        measure has (an area in m), a share outside 0..1, a rim file that is missing, outside
        the run directory or not an (n >= 3, 3) polyline of finite numbers.
    """
    p = ctx.path(layout.MEASURE_JSON)
    if not p.is_file():
        return None
    doc = ctx.json(p, *MEASURE_SCHEMA)
    if doc.get("units", "m") != "m":
        raise InputError(f"{p}: units must be 'm', found {doc.get('units')!r}")
    complete = doc.get("complete")
    if not isinstance(complete, bool):
        raise InputError(f"{p}: 'complete' must be true or false, found {complete!r}")
    missing = doc.get("missing") or []
    if not isinstance(missing, list) or not all(isinstance(m, str) for m in missing):
        raise InputError(f"{p}: 'missing' must be a list of sentences")
    raw = doc.get("measures")
    if not isinstance(raw, dict):
        raise InputError(f"{p}: 'measures' must be an object of name -> measure")
    measures: dict[str, Measure] = {}
    for name, m in raw.items():
        if not isinstance(m, dict):
            raise InputError(f"{p}: measure {name!r} must be an object")
        unit = m.get("unit")
        if unit not in UNITS:
            raise InputError(f"{p}: measure {name!r}: unit {unit!r} is not one of "
                             f"{', '.join(UNITS)}")
        want = MEASURES.get(name, (None, None))[1]
        if want is not None and unit != want:
            raise InputError(f"{p}: measure {name!r} is in {want}, found {unit!r}")
        value = _number(m.get("value"), f"{name}.value", p)
        unc = _number(m.get("uncertainty"), f"{name}.uncertainty", p)
        if unc is not None and unc < 0:
            raise InputError(f"{p}: {name}.uncertainty must be >= 0, found {unc}")
        seen = _number(m.get("seen_fraction"), f"{name}.seen_fraction", p)
        if seen is not None and not 0.0 <= seen <= 1.0:
            raise InputError(f"{p}: {name}.seen_fraction must be within 0..1, found {seen}")
        measures[str(name)] = Measure(str(name), value, unit, unc, seen,
                                      str(m.get("method") or ""))
    tissue, thresholds, classified = None, "", None
    t = doc.get("tissue")
    if t is not None:
        if not isinstance(t, dict):
            raise InputError(f"{p}: 'tissue' must be an object")
        tissue = {}
        for k, _, _ in TISSUE:
            v = _number(t.get(k), f"tissue.{k}", p)
            if v is not None and not 0.0 <= v <= 1.0:
                raise InputError(f"{p}: tissue.{k} must be a share within 0..1, found {v}")
            tissue[k] = v
        total = sum(v for v in tissue.values() if v is not None)
        if total > 1.0 + 1e-6:
            raise InputError(f"{p}: the tissue shares add up to {total:.3f}, more than 1")
        thresholds = str(t.get("thresholds") or "")
        classified = _number(t.get("classified_share"), "tissue.classified_share", p)
        if classified is not None and not 0.0 <= classified <= 1.0:
            raise InputError(f"{p}: tissue.classified_share must be within 0..1, found "
                             f"{classified}")
    notes = doc.get("notes") or []
    if not isinstance(notes, list) or not all(isinstance(n, str) for n in notes):
        raise InputError(f"{p}: 'notes' must be a list of sentences")
    rim_info = doc.get("rim") if isinstance(doc.get("rim"), dict) else {}
    rim = None
    if rim_info.get("file"):
        rim = _read_rim(ctx, str(rim_info["file"]))
    fig = ctx.path(layout.MEASURE_FIGURE)
    return MeasureDoc(p, complete, list(missing), measures, tissue, thresholds, classified,
                      list(notes), rim,
                      str(rim_info.get("source") or "?"), str(doc.get("skin_model") or ""),
                      str(doc.get("body_axis") or "unknown"), str(doc.get("input") or ""),
                      fig if fig.is_file() else None)


def _read_rim(ctx: Context, rel: str) -> np.ndarray:
    p = (ctx.root / rel).resolve()
    if ctx.root.resolve() not in p.parents:
        raise InputError(f"{ctx.path(layout.MEASURE_JSON)}: rim file {rel!r} is outside the "
                         "run directory")
    if not p.is_file():
        raise InputError(f"{ctx.root / rel}: no such file (the rim that measure.json names)")
    try:
        doc = json.loads(p.read_text())
    except ValueError as exc:
        raise InputError(f"{ctx.root / rel}: not valid JSON ({exc})") from None
    pts = doc.get("points") if isinstance(doc, dict) else None
    try:
        a = np.asarray(pts, float)
    except (TypeError, ValueError):
        a = np.zeros((0,))
    if a.ndim != 2 or a.shape[1] != 3 or len(a) < 3 or not np.isfinite(a).all():
        raise InputError(f"{ctx.root / rel}: 'points' must be a closed polyline of at least "
                         "3 finite [x, y, z] points")
    ctx.inputs.append(ctx.root / rel)
    if len(a) > 3 and np.allclose(a[0], a[-1]):
        a = a[:-1]  # closed by repeating the first point
    return a


# -- formatting -----------------------------------------------------------------------------
def decimals(unc: float | None) -> int:
    """Decimals that show the uncertainty to one significant digit (1..3; 2 without one)."""
    if unc is None or unc <= 0:
        return 2
    return int(min(3, max(1, -math.floor(math.log10(unc)))))


def clinical(m: Measure) -> tuple[str, str, str]:
    """(value, ± uncertainty, unit) of a measure in clinical units, as text."""
    factor, unit = UNITS[m.unit]
    if m.value is None:
        return "not measured", "", ""
    u = None if m.uncertainty is None else m.uncertainty * factor
    nd = decimals(u)
    return (f"{m.value * factor:.{nd}f}", "" if u is None else f"± {u:.{nd}f}", unit)


def _measure_row(m: Measure) -> str:
    v, u, unit = clinical(m)
    label = MEASURES.get(m.name, (m.name.replace("_", " "), None))[0]
    seen = "—" if m.seen_fraction is None else f"{m.seen_fraction * 100:.0f} %"
    partly = m.seen_fraction is not None and m.seen_fraction < SEEN_WARN
    si = "" if m.value is None else f' data-si="{m.value!r}"'
    return (f'<tr data-measure="{esc(m.name)}"><th>{esc(label)}</th>'
            f'<td class="num clin-value"{si}>{esc(v)}{(" " + esc(unit)) if unit else ""}</td>'
            f'<td class="num clin-unc">{esc(u)}{(" " + esc(unit)) if u and unit else ""}</td>'
            f'<td class="num clin-seen{" partly" if partly else ""}">{esc(seen)}</td>'
            f'<td class="clin-method">{esc(m.method)}</td></tr>')


def _measure_table(md: MeasureDoc) -> str:
    order = [n for n in MEASURES if n in md.measures] + \
        sorted(n for n in md.measures if n not in MEASURES)
    rows = "".join(_measure_row(md.measures[n]) for n in order)
    head = ("<thead><tr><th></th><th class=num>value</th><th class=num>uncertainty</th>"
            "<th class=num>seen</th><th>how it was measured</th></tr></thead>")
    return (f'<div class="scroll"><table class="grid clin-measures">{head}<tbody>{rows}'
            "</tbody></table></div>")


def _headline(md: MeasureDoc) -> str:
    """``L × W cm, area A cm², depth D cm, volume V ml``: what goes in the chart."""
    def part(name: str) -> str | None:
        m = md.measures.get(name)
        if m is None or m.value is None:
            return None
        v, _, unit = clinical(m)
        return f"{v} {unit}".strip()
    bits = []
    L, W = part("length"), part("width")
    if L and W:
        bits.append(f"{L.split()[0]} × {W}")
    for name, word in (("opening_area", "area"), ("max_depth", "depth"), ("volume", "volume")):
        got = part(name)
        if got:
            bits.append(f"{word} {got}")
    return ", ".join(bits)


def _tissue_block(md: MeasureDoc) -> str:
    if md.tissue is None:
        return note("Tissue colour: not classified in measure.json.")
    bar, rows = [], []
    of = "of the bed area" if md.classified_share is None else "of the classified bed area"
    for key, label, colour in TISSUE:
        v = md.tissue.get(key)
        rows.append((label, "—" if v is None else f"{v * 100:.0f} % {of}"))
        if v:
            bar.append(f'<span style="width:{v * 100:.2f}%;background:{colour}" '
                       f'title="{esc(label)}"></span>')
    other = 1.0 - sum(v for v in md.tissue.values() if v is not None)
    if other > 0.005:
        rows.append(("other / unclassified", f"{other * 100:.0f} %"))
    if md.classified_share is not None:
        rows.append(("classified", f"{md.classified_share * 100:.0f} % of the bed area has a "
                                   "colour class"))
    out = '<h3>Tissue colour</h3><div class="tissue-bar">' + "".join(bar) + "</div>"
    out += '<table class="kv clin-tissue">' + "".join(
        f'<tr data-tissue="{k}"><th>{esc(lab)}</th><td>{esc(val)}</td></tr>'
        for (k, _, _), (lab, val) in zip(TISSUE, rows[:3])) + \
        "".join(f"<tr><th>{esc(lab)}</th><td>{esc(val)}</td></tr>" for lab, val in rows[3:]) \
        + "</table>"
    if md.thresholds:
        out += note(f"Thresholds: {md.thresholds}")
    return out


# -- completeness ---------------------------------------------------------------------------
def _read(ctx: Context, p: Path, kind: str, why: list[str]) -> dict[str, Any] | None:
    """A stage file, or None with the reason appended to ``why``: a file that cannot be read
    cannot show that the scan is complete or the plan ready (its own section says more)."""
    try:
        return ctx.json(p, kind)
    except READ_ERRORS as exc:
        why.append(f"{ctx.rel(p)} could not be read ({exc})")
        return None


def _latest(manifest: dict[str, Any], command: str) -> dict[str, Any] | None:
    found = None
    for c in manifest.get("commands", []):
        if isinstance(c, dict) and c.get("command") == command:
            found = c
    return found


def _nbv_missing(summary: dict[str, Any]) -> list[str]:
    """What the NBV summary says was not recorded (empty: complete by its criterion)."""
    out = []
    if summary.get("failure"):
        out.append(f"the recording failed: {summary['failure']}")
    stop = str(summary.get("stop_reason") or "")
    cycles = [c for c in summary.get("cycles") or [] if isinstance(c, dict)]
    last = next((c for c in reversed(cycles) if not c.get("empty")), None) or {}
    cls = last.get("classes") or {}
    frontier, dplanes = cls.get("frontier"), last.get("dplanes")
    open_parts = []
    if isinstance(frontier, int) and frontier:
        open_parts.append(f"{frontier:,} boundary points")
    if isinstance(dplanes, int) and dplanes:
        open_parts.append(f"{dplanes} unseen surface patch{'es' if dplanes != 1 else ''}")
    still = (" (" + " and ".join(open_parts) + " still open)") if open_parts else ""
    if stop == "complete" or summary.get("failure"):
        return out  # complete by NBV's criterion, or the failure says it all
    bed = summary.get("bed") if isinstance(summary.get("bed"), dict) else {}
    if stop == "max views" and summary.get("completeness") == "complete" and \
            isinstance(bed.get("views_planned"), int) and bed["views_planned"] > 0:
        # the loop's own criterion had stopped it, and the last views, aimed at the bed
        # measure's rule found unseen, left its checks satisfied
        return out
    if stop == "max views":
        out.append(f"the view limit ({summary.get('views')} views) was reached before the "
                   f"wound was fully seen{still}")
    elif stop.startswith("no reachable hypothesis"):
        out.append(f"parts of the wound are visible only from views the arm cannot reach"
                   f"{still}")
    elif stop:
        out.append(f"the recording stopped: {stop}{still}")
    else:
        out.append("the recording has no stop reason")
    return out


def _wound_eval(ctx: Context) -> dict[str, Any] | None:
    d = ctx.path(layout.EVAL_DIR)
    for p in sorted(d.glob("*.json")) if d.is_dir() else []:
        try:
            e = ctx.json(p, "eval")
        except SurfcliError:
            continue  # the accuracy section reports it
        if e.get("target") == "wound" or "wound" in (e.get("target_meshes") or []):
            return e
    return None


def wound_completeness(ctx: Context, md: MeasureDoc | None) -> tuple[bool, list[str],
                                                                     list[tuple[str, str]]]:
    """(complete, what is missing, the evidence as (label, value) rows)."""
    missing: list[str] = []
    evidence: list[tuple[str, str]] = []
    sp = ctx.path(layout.NBV_SUMMARY)
    s = _read(ctx, sp, "nbv-summary", missing) if sp.is_file() else None
    if s is not None:
        missing += _nbv_missing(s)
        evidence.append(("recording", f"{s.get('views')} views, stopped: "
                                      f"{s.get('stop_reason') or '—'}"))
    elif not sp.is_file() and md is not None:
        # an imported scan or a user's mesh, measured with --input: no NBV loop to ask, so
        # the measurement's own account of what it saw decides
        evidence.append(("recording", "not made by surfcli nbv; completeness as measure.json "
                                      "states it"))
    elif not sp.is_file():
        nbv = _latest(ctx.manifest, "nbv")
        missing.append("the wound was not recorded (no nbv/summary.json"
                       + (f"; nbv: {nbv.get('error')}" if nbv and nbv.get("error") else "")
                       + ")")
    ev = _wound_eval(ctx)
    if ev is not None:
        cov = (ev.get("coverage") or {}).get("within_tau")
        tau = ev.get("tau_m")
        if isinstance(cov, (int, float)):
            evidence.append(("wound surface recorded (phantom ground truth)",
                             f"{cov * 100:.1f} % within {tau * 1000:.0f} mm"
                             if isinstance(tau, (int, float)) else f"{cov * 100:.1f} %"))
            if cov < WOUND_COVERAGE_MIN:
                missing.append(f"only {cov * 100:.1f} % of the wound's surface was recorded "
                               f"(phantom ground truth; {WOUND_COVERAGE_MIN * 100:.0f} % "
                               "needed)")
    if md is not None and (not md.complete or md.missing):
        # a sentence of what was not seen makes the scan incomplete even beside
        # "complete": true; calling a partial scan complete is the worse mistake
        missing += md.missing or ["the measurement says the scan is incomplete"]
    return not missing, missing, evidence


# -- the 3D view ----------------------------------------------------------------------------
def _wound_cloud(ctx: Context, md: MeasureDoc | None):
    """The measured reconstruction (measure's input when readable, else nbv/final.ply)."""
    cands = []
    if md is not None and md.input:
        cands.append(ctx.root / md.input)
    cands.append(ctx.path(layout.NBV_FINAL))
    for p in cands:
        if p.is_file() and p.suffix.lower() in (".ply", ".pcd", ".npz"):
            cloud = read_cloud_quietly(p)
            ctx.inputs.append(p)
            return cloud, p
    return None, None


def rim_depth(points: np.ndarray, rim: np.ndarray, outward: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Depth of ``points`` below the best-fit plane of the rim, for the points inside it.

    Parameters
    ----------
    points : (n, 3) float
    rim : (k, 3) float, k >= 3, a closed polyline
    outward : (3,) float, optional
        A direction out of the body (towards the cameras); the plane's normal is turned to
        it. Default +z.

    Returns
    -------
    inside : (n,) bool
        Points whose projection on the plane falls inside the rim's projection.
    depth : (n,) float
        Distance below the plane (positive into the body), metres.
    normal : (3,) float
        The plane's unit normal, outward.
    """
    from matplotlib.path import Path as PolyPath

    P, R = np.asarray(points, float), np.asarray(rim, float)
    c = R.mean(axis=0)
    _, _, vt = np.linalg.svd(R - c, full_matrices=False)
    n = vt[2]
    up = np.array([0.0, 0.0, 1.0]) if outward is None else np.asarray(outward, float)
    if n @ up < 0:
        n = -n
    u, v = vt[0], np.cross(n, vt[0])
    inside = PolyPath(np.column_stack([(R - c) @ u, (R - c) @ v])).contains_points(
        np.column_stack([(P - c) @ u, (P - c) @ v]))
    return inside, -(P - c) @ n, n


def _clinical_figure(ctx: Context, md: MeasureDoc) -> tuple[str, str]:
    """(figure html, its caption) of the wound with its rim, points inside the rim coloured
    by their depth below the rim's plane."""
    cloud, src = _wound_cloud(ctx, md)
    rim = md.rim
    pts = cols = depth = None
    outward = None
    tp = ctx.path(layout.NBV_TRANSFORMS)
    if tp.is_file():
        from surfcli.runs.jsonio import matrix4

        tr = ctx.json(tp, "nbv-transforms")
        cams = [matrix4(r["base_T_cam"], "nbv recording pose")[:3, 3]
                for r in tr.get("recordings", [])]
        if cams:
            outward = np.mean(cams, axis=0) - rim.mean(axis=0)
    if cloud is not None and len(cloud):
        lo, hi = rim.min(axis=0), rim.max(axis=0)
        pad = 0.5 * float(np.max(hi - lo)) + 0.005
        near = np.flatnonzero(np.all((cloud.points >= lo - pad) & (cloud.points <= hi + pad),
                                     axis=1))
        near = near[rf.subsample(len(near), MAX_CLINICAL_POINTS)]
        pts = cloud.points[near]
        cols = cloud.colors[near] if cloud.colors is not None else None
        inside, d, _ = rim_depth(pts, rim, outward)
        depth = np.where(inside, d, np.nan)
    normal = rim_depth(rim, rim, outward)[2]
    # measure works in its input's frame: the robot base for the NBV recording
    frame = "robot base" if src is None or src == ctx.path(layout.NBV_FINAL) else \
        "the measured cloud's"
    spec = rf.wound_measure_figure(pts, cols, depth, rim, view_dir=normal, frame=frame)
    cap = ("The wound seen face-on, with its rim (cyan, measure/rim.json: " + md.rim_source
           + ", "
           f"{len(rim)} points). Inside the rim, points are coloured by their depth below the "
           "rim's best-fit plane, a display aid; the depths in the table are measured below "
           f"the reconstructed skin ({md.skin_model or 'measure.json states no skin model'})."
           + (f" Cloud: {ctx.rel(src)}." if src is not None else " No cloud to draw."))
    return ctx.plot("fig-clin-wound", spec, cls="plot plot3d"), cap


# -- sections -------------------------------------------------------------------------------
def _verdict(ok: bool, yes: str, no: str, why: list[str]) -> str:
    if ok:
        return f'<p class="verdict ok-box" data-verdict="ready">{esc(yes)}</p>'
    return (f'<p class="verdict bad-box" data-verdict="not-ready">{esc(no)}: '
            f'{esc("; ".join(why))}</p>')


def wound_clinician_section(ctx: Context) -> Section | None:
    if job_kind(ctx.manifest, ctx.root) != "wound":
        return None
    md, problem = None, None
    try:
        md = read_measure(ctx)
    except READ_ERRORS as exc:
        problem = f"Wound measurements not shown: {exc}"
        ctx.warnings.append(problem)
    complete, missing, evidence = wound_completeness(ctx, md)
    parts = [_verdict(complete, "Scan complete", "Scan incomplete", missing)]
    keys = [("scan status", "complete" if complete else "incomplete")]
    if problem:
        parts.append(f'<div class="alert warn">{esc(problem)}. Fix or delete the file and run '
                     "<code>surfcli measure RUN</code> again.</div>")
    elif md is None:
        failed = _latest(ctx.manifest, "measure")
        why = (f" (the last <code>surfcli measure</code> exited "
               f"{esc(failed.get('exit_status'))}: {esc(failed.get('error') or 'no message')})"
               if failed is not None and failed.get("exit_status") not in (0, None) else "")
        parts.append(f'<p class="not-measured">Wound not measured{why}: run '
                     "<code>surfcli measure RUN</code>, then <code>surfcli report RUN</code>."
                     "</p>")
        keys.append(("wound measurements", "not measured"))
    else:
        head = _headline(md)
        if head:
            parts.append(f'<p class="clin-headline">{esc(head)}</p>')
            keys.append(("wound", head))
        parts.append(_measure_table(md))
        axis = ("head-to-toe (the body axis is known)" if md.body_axis == "known" else
                "the wound's own longest axis (the body's head-to-toe axis is not known)")
        parts.append(note(f"Units: cm, cm², ml (1 ml = 1 cm³). Length: {axis}. "
                          "Uncertainty: from the reconstruction's noise and coverage "
                          "(measure.json). Seen: the share of what each number spans that the "
                          "scan recorded; a number from a partly seen wound under-states it."))
        for n in md.notes:
            parts.append(note(n))
        parts.append(_tissue_block(md))
        if md.rim is not None:
            n_fig = dict(ctx.figures)
            try:
                fig, cap = _clinical_figure(ctx, md)
                parts.append("<h3>The wound, its rim and depth</h3>" + fig + note(cap))
            except READ_ERRORS as exc:
                ctx.figures = n_fig
                msg = f"Wound 3D view not shown: {exc}"
                ctx.warnings.append(msg)
                parts.append(f'<div class="alert warn">{esc(msg)}</div>')
        if md.figure is not None:
            parts.append(ctx.png(md.figure, "measure/measure.png: depth below the "
                                            "reconstructed skin, with the rim"))
    if evidence:
        parts.append(kv_table(evidence))
    return Section("clinician-wound", "For the clinician: the wound", "".join(parts), keys)


def _plan_reasons(ctx: Context) -> tuple[list[str], list[tuple[str, str]]]:
    """Why the probe plan is not ready (empty: ready), and the facts it was judged on."""
    why: list[str] = []
    facts: list[tuple[str, str]] = []
    for cmd in ("localize", "register", "usplan"):
        c = _latest(ctx.manifest, cmd)
        if c is not None and c.get("exit_status") not in (0, None):
            why.append(f"{cmd} failed (exit {c.get('exit_status')}): "
                       f"{c.get('error') or 'no message'}")
    lp = ctx.path(layout.LOCALIZE_JSON)
    loc = _read(ctx, lp, "localize", why) if lp.is_file() else None
    tp = ctx.path(layout.USPLAN_TRAJECTORY)
    plan = _read(ctx, tp, "usplan", why) if tp.is_file() else None
    if loc is not None:
        if loc.get("subject_label") is None:
            why.append("no subject was found in the localisation view")
        else:
            facts.append(("subject", f"localised ({loc.get('subject_points'):,} points)"
                          if isinstance(loc.get("subject_points"), int) else "localised"))
    if plan is not None and plan.get("subject") == "table-removal":
        facts.append(("subject on the reconstruction", "found by removing the table (the "
                                                       "colour localisation found none)"))
    reg = sorted(ctx.path(layout.REGISTER_DIR).glob(f"*/{layout.TRANSFORMS}")) \
        if ctx.path(layout.REGISTER_DIR).is_dir() else []
    for p in reg:
        t = _read(ctx, p, "transforms", why)
        if t is None:
            continue
        if t.get("status") != "ok":
            bad = sorted({r for e in t.get("edges") or [] if isinstance(e, dict)
                          for r in e.get("reasons") or []})
            why.append(f"the registration of {p.parent.name} is not valid"
                       + (f" (failed checks: {', '.join(bad)})" if bad else
                          f" ({t.get('reason')})" if t.get("reason") else ""))
        else:
            facts.append((f"registration {p.parent.name}", "valid (every check passed)"))
    if ctx.path(layout.REGISTER_DIR).is_dir() and not reg:
        facts.append(("registration", "frames placed by the robot's poses (stitched; no "
                                      "registration to check)"))
    if plan is None:
        if not tp.is_file():
            why.append("no probe plan has been made (run surfcli usplan RUN)")
        return why, facts
    s = plan.get("summary") or {}
    poses, reach = s.get("poses"), s.get("reachable")
    if isinstance(poses, int) and isinstance(reach, int) and reach < poses:
        reasons = sorted({str(p.get("reason")) for p in plan.get("poses") or []
                          if isinstance(p, dict) and not p.get("reachable", True)})
        why.append(f"{poses - reach} of {poses} probe poses cannot be reached"
                   + (f" ({', '.join(reasons)})" if reasons else ""))
    if s.get("approach_ok") is False:
        why.append("the approach pose cannot be reached")
    if isinstance(poses, int) and poses == 0:
        why.append("the plan has no probe poses")
    facts.append(("probe plan", f"{plan.get('side')} side, {poses} poses, "
                                f"{(s.get('path_length_m') or 0) * 100:.1f} cm, "
                                f"{s.get('duration_s') or 0:.0f} s at "
                                f"{s.get('force_n')} N"))
    ev = plan.get("evaluation") or {}
    cov = ev.get("vessel_coverage")
    if isinstance(cov, (int, float)):
        facts.append(("vessel coverage (phantom ground truth)", f"{cov * 100:.1f} %"))
        if cov < VESSEL_COVERAGE_MIN:
            why.append(f"the probe path covers the vessels at only {cov * 100:.1f} % of its "
                       f"poses (phantom ground truth; {VESSEL_COVERAGE_MIN * 100:.0f} % needed)")
    med, p95 = ev.get("normal_error_median_deg"), ev.get("normal_error_p95_deg")
    if isinstance(med, (int, float)) and isinstance(p95, (int, float)):
        facts.append(("probe tilt against the skin normal (ground truth)",
                      f"median {med:.1f}°, p95 {p95:.1f}°"))
        if med > NORMAL_MEDIAN_MAX_DEG or p95 > NORMAL_P95_MAX_DEG:
            why.append(f"the probe is off the skin normal by median {med:.1f}° / p95 "
                       f"{p95:.1f}° (limits {NORMAL_MEDIAN_MAX_DEG:g}° / "
                       f"{NORMAL_P95_MAX_DEG:g}°)")
    return why, facts


def rus_clinician_section(ctx: Context) -> Section | None:
    if job_kind(ctx.manifest, ctx.root) != "rus":
        return None
    why, facts = _plan_reasons(ctx)
    body = _verdict(not why, "Probe plan ready", "Probe plan not ready", why)
    if facts:
        body += kv_table(facts)
    if not why and ctx.path(layout.USPLAN_PROGRAM).is_file():
        body += note("The robot program is usplan/program.script (URScript, force mode).")
    return Section("clinician-rus", "For the clinician: the probe plan", body,
                   [("probe plan status", "ready" if not why else "not ready")])


BUILDERS = [
    ("clinician-wound", "For the clinician: the wound", wound_clinician_section),
    ("clinician-rus", "For the clinician: the probe plan", rus_clinician_section),
]
"""The clinician's sections, drawn before the summary and the research detail."""

__all__ = ["BUILDERS", "page_title", "job_kind", "subject_of", "scan_date", "read_measure",
           "rim_depth", "wound_completeness", "clinical", "decimals"]
