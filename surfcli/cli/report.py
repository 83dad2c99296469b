"""``surfcli report``: write RUN_DIR/report.html, the one page a person looks at."""

from __future__ import annotations

import click

from surfcli.cli.options import field_option, json_option, print_result
from surfcli.stages.report import Config


@click.command("report")
@click.argument("run_dir", type=click.Path(file_okay=False))
@field_option(Config, "out", "--out", type=click.Path(dir_okay=False))
@json_option
def report(run_dir, out, as_json) -> None:
    """Write a self-contained HTML report of a run directory (default RUN_DIR/report.html).

    It opens with what a clinician acts on: for a wound run "Scan complete" or "Scan
    incomplete: <what is missing>" and the measurements of measure/measure.json in cm, cm²
    and ml (or "not measured"); for a RUS run "Probe plan ready" or "Probe plan not ready:
    <why>". Its title names the job, the subject and the date. The research detail follows.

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
    from surfcli.runs.rundir import RunDir
    from surfcli.stages import report as stage

    print_result(stage.run(RunDir(run_dir), Config(out=out)), as_json)
