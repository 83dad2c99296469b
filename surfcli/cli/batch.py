"""``surfcli batch``: many tasks (recordings, studies) from a manifest, on Dask."""

from __future__ import annotations

import click

from surfcli.cli.options import field_option, json_option
from surfcli.jobs.batch import BatchOptions


@click.command("batch")
@click.argument("manifest", type=click.Path(dir_okay=False))
@click.option("--out", "out", required=True, type=click.Path(file_okay=False),
              help="Folder of the batch: OUT/<id>/ per row, results.csv, results.parquet, "
                   "summary.html.")
@field_option(BatchOptions, "workers", "--workers", type=int, default=None,
              show_default="2")
@field_option(BatchOptions, "scheduler", "--scheduler", metavar="ADDRESS")
@field_option(BatchOptions, "threads_per_worker", "--threads-per-worker", type=int)
@field_option(BatchOptions, "retries", "--retries", type=int)
@field_option(BatchOptions, "resume", "--resume", is_flag=True)
@json_option
def batch(manifest, out, workers, scheduler, as_json, **options) -> None:
    """Run every row of MANIFEST (CSV or Parquet, one task per row) in its own run
    directory OUT/<id>/, on the workers of a Dask cluster, and write OUT/results.csv,
    OUT/results.parquet and OUT/summary.html.

    Columns: id (default: the row number), job (scan-rus, scan-wound, steps,
    study-optimize, noop), the job's options (seed, scene, phantom, quick, side, step,
    max_views, report; steps: a ';' list of stages; study-optimize: reeval; noop:
    sleep_s), and <step>.<setting> columns that set one setting of one step's stage
    config (optimize.optimizer = bo). Every row is checked before any runs: a bad
    manifest exits 2 naming the row, and nothing is written. A row that fails is recorded
    with its exit code and message and the others go on; a row whose worker died is run
    again (--retries). Exit 0: every row succeeded; 1: some failed. See docs/batch.md.

    \b
    Examples:
      surfcli batch recipes/sweeps_to_target.csv --out runs/sweeps --workers 2
      surfcli batch rows.csv --out runs/b --scheduler tcp://head:8786 --json
      surfcli batch rows.csv --out runs/b --resume     # after an interruption
    """
    import sys

    from surfcli import console
    from surfcli.errors import InputError
    from surfcli.jobs.batch import run_batch

    if workers is not None and scheduler:
        raise InputError("give --workers (a local cluster) or --scheduler, not both")
    opts = BatchOptions(workers=2 if workers is None else workers, scheduler=scheduler,
                        **options)
    summary = run_batch(manifest, out, opts)
    if as_json:
        console.emit_json(summary)
    else:
        console.emit(summary["results"])
    console.table(f"batch -> {summary['out']}", [(k, summary[k]) for k in (
        "tasks", "ok", "failed", "skipped", "seconds", "summary")])
    if summary["failed"]:
        console.error(f"{summary['failed']} of {summary['tasks']} rows failed (their "
                      f"messages are in {summary['results']})")
        sys.exit(1)  # not an error of the command: the summary above is its result
