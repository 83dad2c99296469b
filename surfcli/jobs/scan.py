"""``surfcli scan`` as a function: start or resume a job over a run directory.

The command layer parses options into ``ScanOptions`` and calls ``start`` (or ``resume``);
batch workers call the same functions. Everything is checked before the first step runs:
the options, the scene or phantom, the run directory, and every step's config (each built as
its stage will build it), so bad input exits 2 with nothing written.
"""

from __future__ import annotations

from typing import Any

from surfcli.errors import InputError, SurfcliError
from surfcli.jobs.engine import Job, interruptible, run_step
from surfcli.jobs.plans import DEFAULT_PHANTOM, ScanOptions, build_steps
from surfcli.runs.rundir import RunDir


def new_options(job: str | None, scene: str | None, phantom: str | None,
                **options: Any) -> ScanOptions:
    """The options of a new scan, checked (``InputError`` names what is wrong)."""
    if job is None:
        raise InputError("give --job rus or --job wound (or --resume to continue a scan)")
    if scene and phantom:
        raise InputError("give --scene or --phantom, not both")
    if options.get("rig") == "hardware" and not options.get("rig_file"):
        raise InputError("--rig hardware needs --rig-file (the robot's address, the camera and "
                         "the safety envelope)", hint="see docs/hardware.md")
    opts = ScanOptions(job=job, scene=scene,
                       phantom=None if scene else (phantom or DEFAULT_PHANTOM[job]), **options)
    check_inputs(opts)
    return opts


def resumed_options(run: RunDir, given: dict[str, Any]) -> tuple[ScanOptions, dict[str, Any]]:
    """The options and state of the scan saved in ``run``; ``given`` (job, scene, phantom
    the user repeated) must agree with them."""
    if not run.exists():
        raise InputError(f"{run.root}: nothing to resume (no run.json)",
                         hint="start it with 'surfcli scan RUN_DIR --job rus|wound'")
    state = Job.read_state(run)
    if state is None:
        raise InputError(f"{run.root}: no scan to resume (no scan/state.json)",
                         hint="this run was not made by 'surfcli scan'; start a new one")
    opts = ScanOptions.from_dict(state.get("options", {}))
    clash = {k: v for k, v in given.items() if v is not None and getattr(opts, k) != v}
    if clash:
        raise InputError("--resume continues the scan with its own options; "
                         f"{', '.join(f'--{k} {v}' for k, v in clash.items())} differs from "
                         "them", hint="drop those options, or scan into a new folder")
    if opts.scene:
        check_inputs(opts)
    return opts, state


def check_new_run(run: RunDir, job: str) -> None:
    """A new scan goes into a new folder, or one that holds nothing but this job's claim."""
    if not run.exists():
        return
    if Job.read_state(run) is not None:
        raise InputError(f"{run.root}: already holds a scan",
                         hint="continue it with --resume, or choose a new folder")
    manifest = run.read_manifest()
    run.check_job(manifest, job)
    if manifest.get("commands"):
        raise InputError(f"{run.root}: already holds results of other commands",
                         hint="scan into a new folder")


def check_inputs(opts: ScanOptions) -> None:
    """Refuse a missing scene or an unknown phantom before anything is written."""
    if opts.scene:
        from surfcli.rig.sim.scene import load_scene

        load_scene(opts.scene)  # exit 2 with the reason when it is not a scene
    elif opts.phantom:
        from surfcli.rig.sim.phantoms import PHANTOM_JOB, PHANTOMS

        if opts.phantom not in PHANTOMS:
            raise InputError(f"unknown phantom {opts.phantom!r}",
                             hint="valid: " + ", ".join(PHANTOMS))
        if PHANTOM_JOB[opts.phantom] != opts.job:
            fit = [k for k, j in PHANTOM_JOB.items() if j == opts.job]
            raise InputError(f"phantom {opts.phantom!r} is not a {opts.job} subject",
                             hint=f"--job {opts.job} scans " + ", ".join(fit) +
                                  (" (legs with femoral vessels)" if opts.job == "rus" else
                                   " (wound phantoms)"))
    if not opts.step_m > 0:
        raise InputError(f"--step must be a positive number of metres, got {opts.step_m}")
    if opts.max_views is not None and opts.max_views < 1:
        raise InputError(f"--max-views must be >= 1, got {opts.max_views}")


def run_scan(run: RunDir, opts: ScanOptions, state: dict[str, Any] | None = None,
             steps: list | None = None):
    """Run (``state``: resume) the scan; returns ``(job, summary)``, or ``(None, None)``
    after a hardware dry run. Raises what the failing step raised, its message naming the
    step. ``steps``: the job's steps with settings changed (``surfcli batch``'s per-row
    overrides); default ``build_steps(opts)``."""
    from surfcli import console
    from surfcli.jobs.summary import job_summary

    steps = build_steps(opts) if steps is None else steps
    for step in steps:  # every step's config, checked as its stage will build it
        step.build(run.root)
    if opts.rig == "hardware" and not opts.execute:
        dry_run(run, steps)
        return None, None
    run.ensure()
    run.set_job(opts.job)
    job = Job(run, opts.job, opts.to_dict(), steps)
    redo: list[str] = []
    if state is not None:
        job.adopt(state)
        redo = job.verify()
    todo = job.pending()
    if state is not None:
        console.info(f"resuming {run.root}: {len(steps) - len(todo)} of {len(steps)} steps "
                     "complete" + (f"; {', '.join(redo)} changed since and run again"
                                   if redo else ""))
    with interruptible(), console.job_progress(f"scan {opts.job}", len(steps)) as bar:
        bar.advance(len(steps) - len(todo))

        def on_step(step, what):
            if what == "start":
                bar.update(description=f"scan {opts.job}: {step.title or step.name}")
            elif what == "done":
                bar.advance()

        try:
            job.run_all(on_step)
        except KeyboardInterrupt as exc:
            exc.args = (f"interrupted during step {_current(job)}; the run directory keeps "
                        f"every step completed before the signal (continue with 'surfcli "
                        f"scan {run.root} --resume')",)
            raise
        except SurfcliError as exc:
            failed = [s for s in job.steps if job.states[s.name].status == "failed"]
            if failed:
                exc.message = f"scan step {failed[0].name} ({failed[0].stage}): {exc.message}"
                exc.hint = exc.hint or ("fix the cause and continue with 'surfcli scan "
                                        f"{run.root} --resume'")
            raise
        bar.update(description=f"scan {opts.job}: complete")
    return job, job_summary(run, opts, job)


def dry_run(run: RunDir, steps) -> None:
    """Hardware without --execute: the first motion step plans, checks and prints what it
    would do, sending nothing and writing nothing. Every later step needs the frames that
    step records, so the dry run ends there."""
    from surfcli import console

    first = next(s for s in steps if s.stage in ("capture", "nbv"))
    console.err.print(f"dry run of step {first.name} ({first.stage})")
    result = run_step(run, first, quiet=False)
    for line in result.lines:  # the commands it would send, on stderr: scan's stdout is its own
        console.err.print(line, markup=False, highlight=False)
    console.table(*result.table())
    console.err.print("dry run complete: nothing was sent to the arm and nothing was written. "
                      "The next steps need the frames this step records; add --execute to run "
                      f"the scan ({len(steps)} steps: {', '.join(s.name for s in steps)})")


def _current(job: Job) -> str:
    names = [s.name for s in job.steps if job.states[s.name].status == "interrupted"]
    return names[0] if names else "?"
