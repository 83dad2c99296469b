"""``report.html``: one self-contained page of what a run did and found.

The page holds everything it shows, so it opens offline from a USB stick or an e-mail: the
PNG figures the stages wrote (base64 data URIs), the tables of their JSON results, the
provenance from ``run.json`` and interactive Plotly figures (the optimisation history, the
best height profile, the 3D view of the subject, RoI and probe trajectory or of the wound
model with its recording poses). plotly.js comes from the ``plotly`` Python package and is
embedded once, gzip-compressed and base64-encoded (1.9 MB instead of 4.6 MB); the page
unpacks it with the browser's ``DecompressionStream`` (Chrome/Edge 80, Firefox 113,
Safari 16.4 and later) and then draws the figures. Nothing is fetched from the network: the
page references no external script, style sheet, font or image.

The page opens with the clinician's part (``clinician.BUILDERS``: the wound's measurements and
"scan complete / incomplete", or "probe plan ready / not ready"), under a title that names
the job, the subject and the date; the research detail follows.

Sections appear only for the stages whose files exist (``report_sections.BUILDERS``), so any
run directory gives a page: a lone capture, a RUS job, a wound job, a failed run. A stage
file that is corrupt or of a foreign schema does not stop the report: its section is
replaced by a visible warning, the warning is listed at the top of the page and returned
(``surfcli report`` prints it on stderr). A run directory that is missing, has no
``run.json`` or whose ``run.json`` is not ``surfcli/run@1`` is refused (``InputError``,
exit 2).

The page is a deterministic function of the run directory: no clock, no random ids, seeded
subsamples; the manifest records of ``report`` itself are left out of the provenance, so
writing the report twice gives the same bytes.
"""

from __future__ import annotations

import base64
import functools
import gzip
import json
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Callable

from surfcli.errors import InputError, SurfcliError
from surfcli.report import clinician
from surfcli.report.report_sections import (BUILDERS, Context, Section, esc, kv_table,
                                            provenance_section)

REPORT_NAME = "report.html"

# Failures of one stage's files that become a warning section instead of a failed report.
_SECTION_ERRORS = (SurfcliError, KeyError, TypeError, ValueError, IndexError, OSError,
                   AttributeError)


@dataclass
class Report:
    """A rendered report: the page and what went into it."""

    html: str
    sections: list[str]
    """Ids of the sections shown, in page order."""
    warnings: list[str] = field(default_factory=list)
    """One line per section skipped because its files were unreadable."""
    inputs: list[Path] = field(default_factory=list)
    """The run files read."""
    figures: int = 0
    """Interactive (Plotly) figures."""

    @property
    def size_bytes(self) -> int:
        return len(self.html.encode("utf-8"))


def plotly_bundle() -> bytes:
    """plotly.js as shipped with the installed ``plotly`` package."""
    try:
        return resources.files("plotly").joinpath("package_data", "plotly.min.js").read_bytes()
    except (ModuleNotFoundError, FileNotFoundError) as exc:
        raise InputError(f"plotly.js is not available ({exc})",
                         hint="install the 'plotly' package (scripts/setup.sh does)") from None


@functools.lru_cache(maxsize=1)
def _plotly_gz_b64() -> str:
    """The bundle gzip-compressed (level 9, zero time stamp) and base64-encoded, once per
    process: compressing 4.6 MB costs about half a second, and a batch or a test writes many
    reports."""
    gz = gzip.compress(plotly_bundle(), compresslevel=9, mtime=0)
    return base64.b64encode(gz).decode("ascii")


def _read_manifest(root: Path) -> dict[str, Any]:
    from surfcli.runs.rundir import RunDir

    if not root.exists():
        raise InputError(f"{root}: no such run directory")
    if not root.is_dir():
        raise InputError(f"{root}: not a directory")
    doc = RunDir(root).require().read_manifest()
    cmds = doc.get("commands", [])
    if not isinstance(cmds, list) or not all(isinstance(c, dict) for c in cmds):
        raise InputError(f"{root / 'run.json'}: 'commands' must be a list of command records")
    return doc


def _status(manifest: dict[str, Any]) -> tuple[str, list[str]]:
    """``ok`` / ``failed`` / ``empty`` from the latest record of each command, with the
    failures' one-line errors."""
    latest: dict[str, dict[str, Any]] = {}
    for c in manifest.get("commands", []):
        if c.get("command") != "report":
            latest[str(c.get("command"))] = c
    if not latest:
        return "empty", []
    bad = [f"{k}: exit {c.get('exit_status')}: {c.get('error') or 'no message'}"
           for k, c in latest.items() if c.get("exit_status") != 0]
    return ("failed" if bad else "ok"), bad


def _job(manifest: dict[str, Any], root: Path) -> str:
    if manifest.get("job"):
        return str(manifest["job"])
    kind = clinician.job_kind(manifest, root)
    return f"{kind} (from the stages present)" if kind else "not set"


def make_report(run_dir: str | Path) -> Report:
    """Render the report of ``run_dir`` (nothing is written).

    Raises
    ------
    InputError
        ``run_dir`` is missing, not a directory, has no ``run.json``, or its ``run.json`` is
        unreadable or of another schema.
    """
    root = Path(run_dir)
    manifest = _read_manifest(root)
    ctx = Context(root, manifest, inputs=[root / "run.json"])
    sections: list[Section] = []
    warnings: list[str] = []
    n_clinical = 0
    for sid, title, build in [*clinician.BUILDERS, *BUILDERS]:
        n_fig = dict(ctx.figures)
        n_warn = len(ctx.warnings)
        try:
            sec = build(ctx)
        except _SECTION_ERRORS as exc:
            ctx.figures = n_fig  # drop a half-made section's figures
            msg = f"{title} section skipped: {exc}"
            warnings.append(msg)
            sec = Section(sid, title, "", warning=msg)
        warnings.extend(ctx.warnings[n_warn:])  # what a section worked around
        if sec is not None:
            sections.append(sec)
            n_clinical += sid.startswith("clinician")
    sections.append(provenance_section(ctx))
    page = _page(root, manifest, sections, warnings, ctx.figures, n_clinical)
    return Report(page, [s.id for s in sections], warnings,
                  list(dict.fromkeys(ctx.inputs)), len(ctx.figures))


def write_report(run_dir: str | Path, *, out: str | Path | None = None, record: bool = True,
                 argv: list[str] | None = None,
                 on_warning: Callable[[str], None] | None = None) -> Path:
    """Write the report of ``run_dir`` atomically to ``out`` (default RUN_DIR/report.html).

    Parameters
    ----------
    record : bool
        Append a ``report`` record (inputs, output and its sha256, warnings) to ``run.json``.
    argv : list of str, optional
        The command line for that record (default: what ``RunDir.record`` takes, the
        process's command line).
    on_warning : callable, optional
        Called with each warning line (a section skipped because its files were unreadable);
        default: ``surfcli.console.warn`` (stderr). The warnings are also in the page.

    Returns
    -------
    Path
        The file written.

    Raises
    ------
    InputError
        As :func:`make_report`, or ``out`` is a directory.
    """
    return save_report(run_dir, out=out, record=record, argv=argv, on_warning=on_warning)[0]


def save_report(run_dir: str | Path, *, out: str | Path | None = None, record: bool = True,
                argv: list[str] | None = None,
                on_warning: Callable[[str], None] | None = None) -> tuple[Path, Report]:
    """:func:`write_report`, returning the path and the :class:`Report`."""
    from surfcli.runs.atomic import write_text
    from surfcli.runs.rundir import RunDir

    root = Path(run_dir)
    target = Path(out) if out is not None else root / REPORT_NAME
    if target.is_dir():
        raise InputError(f"{target}: is a directory", hint="give --out a file name")
    report = make_report(root)
    if on_warning is None:
        from surfcli.console import warn as on_warning
    for w in report.warnings:
        on_warning(w)
    if not record:
        write_text(target, report.html)
        return target, report
    with RunDir(root).record("report", {"out": str(target)}, seed=None, argv=argv) as rec:
        for p in report.inputs:
            rec.input(p)
        write_text(target, report.html)
        rec.output(target)
        rec.results.update({"path": str(target), "bytes": report.size_bytes,
                            "sections": report.sections, "figures": report.figures,
                            "warnings": report.warnings})
    return target, report


# -- the page --------------------------------------------------------------------------------
def _json_script(fid: str, spec: dict) -> str:
    text = json.dumps(spec, separators=(",", ":"), allow_nan=False)
    text = text.replace("</", "<\\/")  # never close the script element early
    return f'<script type="application/json" id="{fid}-data">{text}</script>'


def _page(root: Path, manifest: dict[str, Any], sections: list[Section], warnings: list[str],
          figures: dict[str, dict], n_clinical: int = 0) -> str:
    """The page: the clinician's sections (the first ``n_clinical`` of ``sections``), the
    summary, then the research detail."""
    name = root.resolve().name or str(root)
    title = clinician.page_title(manifest, root)
    status, failures = _status(manifest)
    job = _job(manifest, root)
    badge = {"ok": "ok", "failed": "bad", "empty": "muted"}[status]
    keys = [kv for s in sections for kv in s.key_numbers]
    toc_items = [f'<li><a href="#{esc(s.id)}">{esc(s.title)}</a>'
                 f'{" <span class=warn-mark title=warning>⚠</span>" if s.warning else ""}</li>'
                 for s in sections]
    toc = "".join(toc_items[:n_clinical]) + '<li><a href="#overview">Summary</a></li>' + \
        "".join(toc_items[n_clinical:])
    cmds = [c for c in manifest.get("commands", []) if c.get("command") != "report"]
    head_meta = [f"run folder <b>{esc(name)}</b>", f"job <b>{esc(job)}</b>",
                 f"{len(cmds)} command{'s' if len(cmds) != 1 else ''}",
                 f"created {esc(str(manifest.get('created', '?'))[:19].replace('T', ' '))} UTC",
                 f"surfcli {esc(manifest.get('surfcli_version', '?'))}"]
    overview = ['<section id="overview" class="card"><h2>Summary</h2>']
    if failures:
        overview.append('<div class="alert bad"><b>The run failed.</b><ul>'
                        + "".join(f"<li>{esc(f)}</li>" for f in failures) + "</ul></div>")
    if warnings:
        overview.append('<div class="alert warn"><b>Some files could not be read; what '
                        "they hold is not shown.</b><ul>"
                        + "".join(f"<li>{esc(w)}</li>" for w in warnings) + "</ul></div>")
    if keys:
        overview.append(kv_table(keys, cls="kv summary"))
    elif not failures:
        overview.append('<p class="note">No stage results yet: the run holds '
                        + ("only captures." if (root / "captures").is_dir() else "no stages.")
                        + "</p>")
    overview.append(f'<p class="note">Run directory: <code>{esc(str(root.resolve()))}</code></p>'
                    "</section>")
    body = []
    for i, s in enumerate(sections):
        inner = s.body if s.warning is None else \
            f'<div class="alert warn">{esc(s.warning)}</div>'
        cls = "card clinician" if i < n_clinical else "card"
        body.append(f'<section id="{esc(s.id)}" class="{cls}"><h2>{esc(s.title)}</h2>{inner}'
                    "</section>")
    part = ('<h2 class="part" id="research">Research detail</h2><p class="note part-note">'
            "What each stage did and found, for the engineer and the researcher.</p>"
            if n_clinical else "")
    scripts = ""
    if figures:
        scripts = ("".join(_json_script(fid, spec) for fid, spec in figures.items())
                   + '<script type="application/octet-stream" id="plotly-js-gz">'
                   + _plotly_gz_b64() + "</script>"
                   + f"<script>{_LOADER}</script>")
    return f"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<meta name="generator" content="surfcli report">
<title>{esc(title)}</title>
<style>{_CSS}</style>
</head>
<body data-plots="{'pending' if figures else 'none'}">
<header>
<div class="title"><h1>{esc(title)}</h1><span class="badge {badge}">{esc(status)}</span></div>
<p class="meta">{' · '.join(head_meta)}</p>
</header>
<div class="layout">
<nav class="toc"><h2>Contents</h2><ol>{toc}</ol></nav>
<main>
{''.join(body[:n_clinical])}
{part}
{''.join(overview)}
{''.join(body[n_clinical:])}
<footer>Written by <code>surfcli report</code> from the files of this run directory. The page
is self-contained: it loads nothing from the network.</footer>
</main>
</div>
{scripts}
</body>
</html>
"""


_LOADER = r"""
(function () {
  "use strict";
  var divs = Array.prototype.slice.call(document.querySelectorAll("div[data-figure]"));
  function fail(msg) {
    divs.forEach(function (d) { d.classList.add("plot-failed"); d.textContent = msg; });
    document.body.setAttribute("data-plots", "failed");
  }
  function draw() {
    var jobs = divs.map(function (div) {
      var fig = JSON.parse(document.getElementById(div.getAttribute("data-figure")).textContent);
      return window.Plotly.newPlot(div, fig.data, fig.layout, fig.config);
    });
    return Promise.all(jobs).then(function () {
      document.body.setAttribute("data-plots", "drawn");
    });
  }
  if (typeof DecompressionStream === "undefined") {
    fail("This browser cannot unpack the interactive figures (it lacks DecompressionStream: " +
         "use a current Chrome, Edge, Firefox or Safari). The tables and images are complete.");
    return;
  }
  var bin = atob(document.getElementById("plotly-js-gz").textContent);
  var bytes = new Uint8Array(bin.length);
  for (var i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
  var stream = new Blob([bytes]).stream().pipeThrough(new DecompressionStream("gzip"));
  new Response(stream).text().then(function (js) {
    var s = document.createElement("script");
    s.textContent = js;
    document.head.appendChild(s);
    return draw();
  }).catch(function (e) { fail("The interactive figures could not be drawn: " + e); });
})();
"""

_CSS = """
:root { --fg: #1f2933; --muted: #616e7c; --bg: #f0f4f8; --card: #fff; --line: #d9e2ec;
  --accent: #1d4ed8; --ok: #15803d; --bad: #b91c1c; --warn: #b45309; }
* { box-sizing: border-box; }
body { margin: 0; background: var(--bg); color: var(--fg);
  font: 15px/1.5 system-ui, -apple-system, "Segoe UI", Roboto, Helvetica, Arial, sans-serif; }
header { background: #102a43; color: #fff; padding: 18px 32px 14px; }
header .title { display: flex; align-items: center; gap: 14px; flex-wrap: wrap; }
header h1 { margin: 0; font-size: 26px; font-weight: 650; letter-spacing: .01em; }
header .meta { margin: 6px 0 0; color: #bcccdc; font-size: 14px; }
header .meta b { color: #fff; font-weight: 600; }
.badge { padding: 2px 12px; border-radius: 999px; font-size: 13px; font-weight: 700;
  text-transform: uppercase; letter-spacing: .06em; }
.badge.ok { background: #dcfce7; color: var(--ok); }
.badge.bad { background: #fee2e2; color: var(--bad); }
.badge.muted { background: #e4e7eb; color: var(--muted); }
.layout { display: flex; gap: 24px; padding: 24px 32px; align-items: flex-start; }
nav.toc { position: sticky; top: 16px; flex: 0 0 210px; background: var(--card);
  border: 1px solid var(--line); border-radius: 10px; padding: 12px 16px; font-size: 14px; }
nav.toc h2 { font-size: 12px; text-transform: uppercase; letter-spacing: .08em;
  color: var(--muted); margin: 0 0 6px; }
nav.toc ol { margin: 0; padding-left: 20px; }
nav.toc li { margin: 3px 0; }
nav.toc a { color: var(--fg); text-decoration: none; }
nav.toc a:hover { color: var(--accent); text-decoration: underline; }
.warn-mark { color: var(--warn); }
main { flex: 1 1 auto; min-width: 0; max-width: 1280px; }
.card { background: var(--card); border: 1px solid var(--line); border-radius: 10px;
  padding: 18px 22px; margin: 0 0 20px; box-shadow: 0 1px 2px rgba(16, 42, 67, .05); }
.card h2 { margin: 0 0 12px; font-size: 19px; font-weight: 650; }
.card h3 { margin: 18px 0 8px; font-size: 15px; color: var(--muted); font-weight: 650; }
table { border-collapse: collapse; font-size: 14px; }
table.kv th { text-align: left; font-weight: 600; color: var(--muted); padding: 4px 18px 4px 0;
  vertical-align: top; white-space: nowrap; }
table.kv td { padding: 4px 0; }
table.kv tr + tr th, table.kv tr + tr td { border-top: 1px solid #f0f4f8; }
table.summary { font-size: 15px; }
table.summary td { font-weight: 600; }
.scroll { overflow-x: auto; margin: 10px 0; }
table.grid { width: auto; min-width: 40%; }
table.grid.metrics td:first-child { white-space: nowrap; }
table.grid th { text-align: left; background: #f0f4f8; color: var(--muted); font-weight: 600;
  padding: 6px 10px; border-bottom: 1px solid var(--line); white-space: nowrap; }
table.grid td { padding: 5px 10px; border-bottom: 1px solid #f0f4f8; vertical-align: top; }
.nowrap { white-space: nowrap; }
table.grid .num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
table.grid tbody tr:hover { background: #f8fafc; }
code { font: 12.5px/1.4 ui-monospace, SFMono-Regular, Menlo, Consolas, monospace;
  background: #f0f4f8; padding: 1px 4px; border-radius: 4px; word-break: break-all; }
figure { margin: 14px 0; }
figure img { display: block; max-width: 100%; height: auto; border: 1px solid var(--line);
  border-radius: 6px; }
figcaption { color: var(--muted); font-size: 13px; margin-top: 4px; }
.thumbs { display: flex; flex-wrap: wrap; gap: 16px; }
.thumbs figure { margin: 8px 0; }
details { margin: 8px 0; }
details summary { cursor: pointer; color: var(--accent); }
.note { color: var(--muted); font-size: 13.5px; margin: 8px 0; }
.alert { border-radius: 8px; padding: 10px 14px; margin: 10px 0; font-size: 14px; }
.alert ul { margin: 6px 0 0; padding-left: 20px; }
.alert.warn { background: #fffbeb; border: 1px solid #fcd34d; color: #78350f; }
.alert.bad { background: #fef2f2; border: 1px solid #fca5a5; color: #7f1d1d; }
.ok { color: var(--ok); font-weight: 700; }
.bad { color: var(--bad); font-weight: 700; }
.plot { width: 100%; min-height: 340px; }
.plot3d { min-height: 640px; border: 1px solid var(--line); border-radius: 8px; }
.plot-failed { display: flex; align-items: center; justify-content: center; color: var(--warn);
  background: #fffbeb; border: 1px dashed #fcd34d; border-radius: 8px; min-height: 120px;
  padding: 12px; text-align: center; }
.card.clinician { border: 2px solid #102a43; }
.verdict { font-size: 20px; font-weight: 700; margin: 2px 0 12px; padding: 10px 14px;
  border-radius: 8px; }
.verdict.ok-box { background: #dcfce7; color: var(--ok); }
.verdict.bad-box { background: #fee2e2; color: var(--bad); }
.clin-headline { font-size: 18px; font-weight: 650; margin: 6px 0 10px; }
.not-measured { font-size: 16px; font-weight: 600; color: var(--warn); }
table.clin-measures th[scope], table.clin-measures tbody th { text-align: left;
  font-weight: 600; padding: 5px 10px; white-space: nowrap; }
table.clin-measures td.clin-value { font-weight: 700; font-size: 15px; }
table.clin-measures td.partly { color: var(--warn); font-weight: 700; }
table.clin-measures td.clin-method { color: var(--muted); font-size: 13px; }
.tissue-bar { display: flex; height: 16px; max-width: 480px; border-radius: 4px;
  overflow: hidden; background: #e4e7eb; margin: 4px 0 8px; }
.tissue-bar span { display: block; height: 100%; }
h2.part { font-size: 15px; text-transform: uppercase; letter-spacing: .08em;
  color: var(--muted); margin: 28px 2px 0; }
.part-note { margin: 2px 2px 14px; }
footer { color: var(--muted); font-size: 13px; padding: 4px 2px 24px; }
@media (max-width: 900px) { .layout { display: block; padding: 12px; }
  nav.toc { position: static; margin-bottom: 16px; } }
@media print { nav.toc { display: none; } .layout { display: block; } }
"""

__all__ = ["Report", "make_report", "save_report", "write_report", "plotly_bundle", "REPORT_NAME"]
