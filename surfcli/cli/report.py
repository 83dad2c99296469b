"""``surfcli report``: write RUN_DIR/report.html, the one page a person looks at."""

from __future__ import annotations

import click

from surfcli.cli.options import json_option


@click.command("report")
@click.argument("run_dir", type=click.Path(file_okay=False))
@click.option("--out", "out_path", type=click.Path(dir_okay=False), default=None,
              help="Write the page here instead of RUN_DIR/report.html.")
@json_option
def report(run_dir, out_path, as_json) -> None:
    """Write a self-contained HTML report of a run directory (default RUN_DIR/report.html).

    One file that opens offline in any current browser: the run's provenance (run.json),
    the rig, and one section per stage that ran (localize, optimize, register, score, eval,
    usplan, nbv, captures) with its figures and tables; an interactive 3D view of the
    subject, RoI and probe trajectory (RUS) or of the wound model with its recording poses;
    the optimisation history. Nothing is loaded from the network.

    A stage file that cannot be read (corrupt, or another schema) does not stop the report:
    its section is replaced by a warning in the page and on stderr. A missing run directory,
    or one without a readable surfcli/run@1 run.json, exits 2. See docs/report.md.

    \b
    Examples:
      surfcli report runs/demo
      surfcli report runs/demo --out /tmp/demo.html --json | jq .bytes
    """
    import time
    from pathlib import Path

    from surfcli import console
    from surfcli.report.html import save_report

    t0 = time.perf_counter()
    path, rep = save_report(Path(run_dir), out=Path(out_path) if out_path else None,
                            on_warning=console.warn)
    seconds = time.perf_counter() - t0
    if as_json:
        console.emit_json({"path": str(path), "bytes": rep.size_bytes,
                           "seconds": round(seconds, 3), "sections": rep.sections,
                           "figures": rep.figures, "warnings": rep.warnings})
    else:
        console.emit(str(path))
    console.table("report", [("file", path), ("size", f"{rep.size_bytes / 1e6:.1f} MB"),
                             ("sections", ", ".join(rep.sections)),
                             ("warnings", len(rep.warnings)), ("time", f"{seconds:.1f} s")])
