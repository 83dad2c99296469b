"""report.html in a real browser: headless Chromium (Debian's ``chromium`` package) driven
by Playwright.

Checks, for a RUS and a wound fixture run (tests/test_report.py): no page errors and no
console errors; every Plotly figure is drawn (``.main-svg`` inside it); the 3D view's WebGL
canvas really draws the cloud (pixels of the fixture's subject colour appear in a screenshot
of the figure, and vanish when the canvas is hidden); the page makes no request other than
the file itself. A full-page screenshot of each is kept in $SURFCLI_TEST_ARTIFACTS (default
tests/artifacts/).

Skipped when /usr/bin/chromium or Playwright is missing. WebGL without a GPU: Chromium's
SwiftShader (``--use-angle=swiftshader --enable-unsafe-swiftshader``).
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
import pytest

from test_report import (SUBJECT_RGB, WOUND_RGB, build_rus_run, build_wound_run,
                         write_measure, write_scene)

CHROMIUM = Path("/usr/bin/chromium")
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run",
        "--disable-default-apps", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not CHROMIUM.is_file(),
                       reason="headless browser test needs Debian's chromium at "
                              "/usr/bin/chromium (apt-get install chromium)"),
]


def artifacts_dir() -> Path:
    d = Path(os.environ.get("SURFCLI_TEST_ARTIFACTS") or
             Path(__file__).resolve().parent / "artifacts")
    d.mkdir(parents=True, exist_ok=True)
    return d


@pytest.fixture(scope="module")
def browser():
    sync_api = pytest.importorskip("playwright.sync_api",
                                   reason="Playwright's Python package is not installed")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=ARGS)
        yield b
        b.close()


def _colour_pixels(png: bytes, rgb, tol: int = 40) -> int:
    from PIL import Image

    a = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), np.int16)
    return int((np.abs(a - np.array(rgb, np.int16)).max(axis=2) <= tol).sum())


def _open(browser, page_path: Path, shot_name: str):
    """Open the page, wait until the figures are drawn, return (page, problems, requests)."""
    ctx = browser.new_context(viewport={"width": 1400, "height": 1000})
    page = ctx.new_page()
    problems: list[str] = []
    requests: list[str] = []
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}")
            if m.type == "error" else None)
    page.on("requestfailed", lambda r: problems.append(f"request failed: {r.url}"))
    page.on("request", lambda r: requests.append(r.url))
    # anything but the file itself is refused (and recorded above)
    ctx.route("**/*", lambda route: route.continue_() if route.request.url.startswith("file:")
              else route.abort())
    url = page_path.resolve().as_uri()
    page.goto(url)
    page.wait_for_function("document.body.getAttribute('data-plots') !== 'pending'",
                           timeout=90_000)
    state = page.evaluate("document.body.getAttribute('data-plots')")
    page.wait_for_timeout(500)  # let WebGL finish its first frame
    page.screenshot(path=str(artifacts_dir() / shot_name), full_page=True)
    return page, state, problems, [u for u in requests if u != url], ctx


def _check_page(browser, page_path: Path, shot: str, plot3d_id: str, rgb,
                check=None) -> None:
    """The page's figures and its 3D view (above); then ``check(page)``, if given."""
    page, state, problems, others, ctx = _open(browser, page_path, shot)
    try:
        if check is not None:
            check(page)
        assert state == "drawn", state
        assert problems == [], problems
        assert others == [], others  # no network, no second file
        ids = page.eval_on_selector_all("div[data-figure]", "els => els.map(e => e.id)")
        assert plot3d_id in ids and len(ids) >= 1
        for fid in ids:
            assert page.locator(f"#{fid}.js-plotly-plot .main-svg").count() >= 1, fid
        # the 3D scene: a WebGL canvas whose pixels show the cloud
        el = page.locator(f"#{plot3d_id}")
        assert page.locator(f"#{plot3d_id} canvas").count() >= 1
        el.scroll_into_view_if_needed()
        page.wait_for_timeout(300)
        drawn = el.screenshot()
        n_drawn = _colour_pixels(drawn, rgb)
        page.evaluate(f"document.querySelectorAll('#{plot3d_id} canvas')"
                      ".forEach(c => c.style.visibility = 'hidden')")
        n_hidden = _colour_pixels(el.screenshot(), rgb)
        assert n_drawn > 2000, n_drawn  # thousands of cloud pixels...
        assert n_hidden < n_drawn / 20, (n_drawn, n_hidden)  # ...drawn by WebGL, not SVG
        from PIL import Image

        a = np.asarray(Image.open(io.BytesIO(drawn)).convert("L"), float)
        assert a.std() > 5.0  # not a blank canvas
    finally:
        ctx.close()


def test_rus_report_renders_in_chromium(browser, tmp_path):
    from surfcli.report.html import write_report

    build_rus_run(tmp_path / "run")
    p = write_report(tmp_path / "run", record=False)

    def probe_plan_line(page):
        assert page.evaluate("document.querySelector('main > section').id") == "clinician-rus"
        line = page.inner_text("#clinician-rus .verdict")
        assert line.startswith("Probe plan not ready: 1 of 5 probe poses cannot be reached"), \
            line
        assert page.locator("#clinician-rus .verdict").is_visible()

    _check_page(browser, p, "report_rus.png", "fig-3d-rus", SUBJECT_RGB, probe_plan_line)


def test_wound_report_renders_in_chromium(browser, tmp_path):
    from surfcli.report.html import write_report

    build_wound_run(tmp_path / "w")
    p = write_report(tmp_path / "w", record=False)

    def not_measured(page):  # no measure.json: the scan line, and "not measured"
        text = page.inner_text("#clinician-wound")
        assert "Scan complete" in text and "Wound not measured: run surfcli measure RUN" in text
        assert page.locator("#clinician-wound tr[data-measure]").count() == 0

    _check_page(browser, p, "report_wound.png", "fig-3d-wound", WOUND_RGB, not_measured)


# measure.json's SI units -> the clinician's (written out here, independent of the report)
CLINICAL = {"m": (100.0, "cm"), "m2": (1e4, "cm²"), "m3": (1e6, "ml")}
RIM_RGB = (0, 184, 217)


def test_wound_clinician_section_matches_measure_json_in_chromium(browser, tmp_path):
    """The clinician's card is first, says "Scan complete", and every number the browser
    shows is measure.json's value in cm / cm² / ml, to the digits shown; the 3D view draws
    the rim of rim.json."""
    import json
    import re

    from surfcli.report.html import write_report

    root = tmp_path / "w"
    build_wound_run(root)
    write_scene(root)
    write_measure(root)
    doc = json.loads((root / "measure" / "measure.json").read_text())
    rim = np.array(json.loads((root / "measure" / "rim.json").read_text())["points"])
    p = write_report(root, record=False)

    def clinician(page):
        assert page.title() == "Wound recording · phantom wound-venous, seed 3 · 2026-01-01"
        assert page.evaluate("document.querySelector('main > section').id") == \
            "clinician-wound"
        assert page.inner_text("#clinician-wound .verdict") == "Scan complete"
        rows = page.eval_on_selector_all(
            "#clinician-wound tr[data-measure]",
            "rs => rs.map(r => [r.dataset.measure, r.cells[1].innerText, r.cells[2].innerText,"
            " r.cells[3].innerText])")  # cells[0] is the label
        assert {r[0] for r in rows} == set(doc["measures"])
        for name, value, unc, seen in rows:
            m = doc["measures"][name]
            if m["value"] is None:
                assert value == "not measured", (name, value)
                continue
            factor, unit = CLINICAL[m["unit"]]
            got = re.fullmatch(r"(-?\d+\.(\d+)) (\S+)", value)
            assert got and got.group(3) == unit, (name, value)
            step = 10.0 ** -len(got.group(2))
            assert abs(float(got.group(1)) - m["value"] * factor) <= 0.5 * step + 1e-9, \
                (name, value, m["value"])
            u = re.fullmatch(r"± (\d+\.\d+) (\S+)", unc)
            assert u and abs(float(u.group(1)) - m["uncertainty"] * factor) <= 0.5 * step \
                + 1e-9, (name, unc)
            if m["seen_fraction"] is not None:
                assert seen == f"{m['seen_fraction'] * 100:.0f} %", (name, seen)
        tissue = page.inner_text("#clinician-wound table.clin-tissue")
        for k in ("red", "yellow", "black"):
            assert f"{doc['tissue'][k] * 100:.0f} % of the bed area" in tissue
        # the rim as Plotly drew it (closed), from the figure's own data in the page
        xyz = page.evaluate("""() => { const t = document.getElementById('fig-clin-wound')
            .data.find(t => t.name.startsWith('rim')); return [t.x, t.y, t.z]; }""")
        np.testing.assert_allclose(np.array(xyz, float).T[:-1], rim, atol=1e-6)

    _check_page(browser, p, "report_wound_clinician.png", "fig-clin-wound", RIM_RGB,
                clinician)


def test_plots_fail_visibly_without_decompression_stream(browser, tmp_path):
    """An old browser (no DecompressionStream) gets a message in place of each figure and
    no script error; the rest of the page is intact."""
    from surfcli.report.html import write_report

    build_rus_run(tmp_path / "run")
    p = write_report(tmp_path / "run", record=False)
    ctx = browser.new_context()
    ctx.add_init_script("delete window.DecompressionStream;")
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    try:
        page.goto(p.resolve().as_uri())
        page.wait_for_function("document.body.getAttribute('data-plots') === 'failed'",
                               timeout=30_000)
        assert errors == []
        assert "cannot unpack the interactive figures" in page.inner_text("#fig-3d-rus")
        assert page.locator("section#usplan table").count() >= 1
    finally:
        ctx.close()
