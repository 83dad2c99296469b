"""``surfcli scan``: the whole job in one command, for the bedside (resumable)."""

from __future__ import annotations

import click

from surfcli.cli.options import field_option, json_option
from surfcli.jobs.plans import ScanOptions


@click.command("scan")
@click.argument("run_dir", type=click.Path(file_okay=False))
@click.option("--job", type=click.Choice(["rus", "wound"]), default=None,
              help="rus: localize the legs, optimise the sweep, plan the probe (RUS paper); "
                   "wound: record a wound by next-best-view (Filko et al.). Required unless "
                   "--resume.")
@field_option(ScanOptions, "rig", "--rig", type=click.Choice(["sim", "hardware"]))
@field_option(ScanOptions, "rig_file", "--rig-file", type=click.Path(dir_okay=False))
@field_option(ScanOptions, "execute", "--execute", is_flag=True)
@field_option(ScanOptions, "scene", "--scene", type=click.Path(file_okay=False))
@field_option(ScanOptions, "phantom", "--phantom", metavar="KIND")
@field_option(ScanOptions, "seed", "--seed", type=int)
@field_option(ScanOptions, "quick", "--quick", is_flag=True)
@field_option(ScanOptions, "side", "--side", type=click.Choice(["left", "right"]))
@field_option(ScanOptions, "step_m", "--step", type=float)
@field_option(ScanOptions, "max_views", "--max-views", type=int)
@field_option(ScanOptions, "robot", "--robot",
              type=click.Choice(["ur3e", "ur5e", "ur10e", "free"], case_sensitive=False))
@field_option(ScanOptions, "sweep_extent", "--sweep-extent",
              type=click.Choice(["auto", "subject", "region"]))
@click.option("--no-report", is_flag=True,
              help="Do not write report.html at the end (nor the stages' figures).")
@click.option("--resume", is_flag=True,
              help="Continue an interrupted scan of RUN_DIR from its last complete step, with "
                   "the options it was started with.")
@json_option
def scan(run_dir, job, scene, phantom, no_report, resume, as_json, **options) -> None:
    """Run the whole job into RUN_DIR, step by step, and write RUN_DIR/report.html.

    Each step runs the stage its subcommand runs, in this process, with the config the
    subcommand would build: it leaves the same files as if typed by hand (its run.json
    record names the step), so a scan can be inspected, re-run or continued step by step.
    RUN_DIR/scan/state.json lists the steps and the files each one wrote. Every step's
    options are checked before the first one runs. Killed at any moment (Ctrl-C, SIGTERM), a
    scan leaves a consistent run directory; `--resume` skips the steps whose files are intact
    and runs the rest, with the same results as an uninterrupted run.

    \b
    rus:   phantom -> top frame -> localize -> placement -> optimize (CEM) -> final sweep
           -> register -> score -> eval -> usplan -> report
    wound: phantom -> nbv -> eval -> report

    \b
    Examples:
      surfcli scan runs/leg --job rus --phantom leg --seed 0
      surfcli scan runs/leg --job rus --quick          # about a minute, for a demonstration
      surfcli scan runs/leg --resume                   # after an interruption
      surfcli scan runs/adult --job rus --phantom adult-leg --quick
      surfcli scan runs/wound --job wound --phantom wound-pressure --json | jq .summary
    """
    from surfcli import console
    from surfcli.jobs import scan as jobs
    from surfcli.jobs.summary import print_summary
    from surfcli.runs.rundir import RunDir

    run = RunDir(run_dir)
    if resume:
        opts, state = jobs.resumed_options(run, {"job": job, "scene": scene, "phantom": phantom})
    else:
        opts, state = jobs.new_options(job, scene, phantom, report=not no_report, **options), None
        jobs.check_new_run(run, opts.job)
    _, summary = jobs.run_scan(run, opts, state)
    if summary is None:  # a hardware dry run: nothing written
        return
    if as_json:
        console.emit_json(summary)
    else:
        console.emit(str(run.root / "report.html") if opts.report else str(run.root))
    print_summary(summary)
