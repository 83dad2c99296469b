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

from test_report import SUBJECT_RGB, WOUND_RGB, build_rus_run, build_wound_run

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


def _check_page(browser, page_path: Path, shot: str, plot3d_id: str, rgb) -> None:
    page, state, problems, others, ctx = _open(browser, page_path, shot)
    try:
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
    _check_page(browser, p, "report_rus.png", "fig-3d-rus", SUBJECT_RGB)


def test_wound_report_renders_in_chromium(browser, tmp_path):
    from surfcli.report.html import write_report

    build_wound_run(tmp_path / "w")
    p = write_report(tmp_path / "w", record=False)
    _check_page(browser, p, "report_wound.png", "fig-3d-wound", WOUND_RGB)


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
