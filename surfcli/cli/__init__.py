"""The ``surfcli`` command line: a click group whose subcommands load lazily.

``surfcli --help`` imports only click and this module: each subcommand's module (and with it
numpy, Open3D, ...) is imported when that command runs. Every command is thin (STYLE.md):
parse options, load inputs, call one core function, write outputs, print the summary.

Errors: a ``SurfcliError`` from any layer becomes one line on stderr and its exit code (1 no
answer, 2 bad input, 3 safety); click's usage errors exit 2; an unexpected exception is a
bug and prints one line asking for a report (``SURFCLI_DEBUG=1`` shows the traceback).
"""

from __future__ import annotations

import importlib
import os
import sys

import click

# name -> (module, attribute, one-line help). Help is here so --help needs no imports.
COMMANDS: dict[str, tuple[str, str, str]] = {
    "capture": ("surfcli.cli.capture", "capture", "Record RGB-D frames from the rig into a run directory."),
    "import": ("surfcli.cli.import_", "import_", "Import a recorded dataset (RealSense, ROS bag, MCAP, TUM, Open3D) as a capture."),
    "sim": ("surfcli.cli.sim", "sim", "Make simulated scenes and phantoms with ground truth."),
    "localize": ("surfcli.cli.localize", "localize", "Find the subject and the sweep's start/end points (RUS §III-C, D)."),
    "register": ("surfcli.cli.register", "register", "Stitch or align recordings into one cloud (RUS §III-E, Filko §5.3)."),
    "score": ("surfcli.cli.score", "score", "Reconstruction evaluation score, Eq. 2-5 (RUS §III-F)."),
    "eval": ("surfcli.cli.eval", "eval_", "Accuracy and coverage against the scene's ground truth."),
    "optimize": ("surfcli.cli.optimize", "optimize", "Optimise the sweep height profile with CEM (RUS §III-G)."),
    "usplan": ("surfcli.cli.usplan", "usplan", "Plan the ultrasound probe trajectory (RUS §III-H)."),
    "plan-placement": ("surfcli.cli.plan_placement", "plan_placement", "Propose where to put the robot so the sweep reaches the clinical region."),
    "nbv": ("surfcli.cli.nbv", "nbv", "Record a wound by next-best-view planning (Filko et al.)."),
    "measure": ("surfcli.cli.measure", "measure", "Wound measurements (area, depth, volume, tissue) and their change between visits."),
    "scan": ("surfcli.cli.scan", "scan", "Run the whole job (rus or wound) for the bedside."),
    "report": ("surfcli.cli.report", "report", "Write report.html for a run directory."),
    "batch": ("surfcli.cli.batch", "batch", "Run a manifest of tasks (scans, studies) on Dask, one run directory each."),
}


class LazyGroup(click.Group):
    def list_commands(self, ctx: click.Context) -> list[str]:
        return list(COMMANDS)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name not in COMMANDS:
            return None
        module, attr, _ = COMMANDS[name]
        return getattr(importlib.import_module(module), attr)

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        rows = [(n, h) for n, (_, _, h) in COMMANDS.items()]
        with formatter.section("Commands"):
            formatter.write_dl(rows)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"],
                                              "max_content_width": 100})
@click.version_option(package_name="surfcli", prog_name="surfcli")
def cli() -> None:
    """Robotic RGB-D surface scanning for medicine, on a simulated or real rig.

    Every command reads and writes files in a run directory (see docs/run-directory.md):
    results go to stdout (one JSON object with --json), progress and summaries to stderr.
    Exit codes: 0 success, 1 no answer found, 2 bad input or usage, 3 refused for safety
    or no hardware.
    """


def main(argv: list[str] | None = None) -> None:
    """Console entry point: run the group and map failures to exit codes.

    As the program itself (``argv`` None: the ``surfcli`` script, ``python -m surfcli``) it
    also sets the cyclic garbage collector for a short process: its first threshold at
    10,000 new objects instead of 700 (a command imports several hundred modules, and at 700
    a collection runs every few of them; `localize --input`: about 7 % less CPU), and every
    object frozen on the way out (``gc.freeze``), so that the interpreter's collections at
    exit do not walk them all again (about 0.07 s of the milk cloud's `localize`; the memory
    is returned when the process ends). It also keeps freed memory in the heap for reuse
    (``surfcli.malloc``: a quick RUS scan faults in its pages 2.6 times less often). Called
    with ``argv`` (tests, an embedding program) the collector and malloc are left alone."""
    import gc

    program = argv is None
    if program:
        gc.set_threshold(10_000, *gc.get_threshold()[1:])
        from surfcli import malloc

        malloc.tune()
    try:
        _main(argv)
    finally:
        if program:
            gc.freeze()


def _main(argv: list[str] | None) -> None:
    from surfcli.errors import SurfcliError, interrupt_in

    global _json_errors
    _json_errors = "--json" in (sys.argv[1:] if argv is None else argv)
    _results_only_on_stdout()
    try:
        cli.main(args=argv, prog_name="surfcli", standalone_mode=False)
    except SurfcliError as exc:
        _error(str(exc), exc.exit_code)
        sys.exit(exc.exit_code)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except click.ClickException as exc:
        exc.show()
        _json_error(exc.format_message(), exc.exit_code)
        sys.exit(exc.exit_code)
    except click.exceptions.Abort as exc:  # click's wrapping of Ctrl-C (or of SIGTERM)
        _interrupted(exc.__context__ if isinstance(exc.__context__, KeyboardInterrupt)
                     else None)
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM where a command turns it into this
        _interrupted(exc)
    except BrokenPipeError:
        sys.exit(0)
    except Exception as exc:  # noqa: BLE001 - a bug: one line, traceback on request
        ki = interrupt_in(exc)
        if ki is not None:  # a signal during compiled code
            _interrupted(ki)
        if os.environ.get("SURFCLI_DEBUG"):
            raise
        _error(f"internal error: {type(exc).__name__}: {exc} (a bug in surfcli; rerun with "
               "SURFCLI_DEBUG=1 for the traceback and report it)", 1)
        sys.exit(1)
    sys.exit(0)


def _results_only_on_stdout() -> None:
    """Point file descriptor 1 at stderr and give Python's ``sys.stdout`` its own copy of the
    real stdout, so that what native libraries print (Open3D's warnings, depthai's and
    ur_rtde's log lines go to fd 1 directly) lands on stderr and stdout carries only results
    (``--json | jq`` stays valid). Only for the real process stdout; a captured one (tests,
    an embedding program) is left alone."""
    try:
        if sys.stdout is None or sys.stdout.fileno() != 1 or getattr(sys, "_surfcli_fd1", 0):
            return
    except (AttributeError, ValueError, OSError):
        return
    import io

    if not isinstance(sys.stdout, io.TextIOWrapper):
        return
    sys.stdout.flush()
    results = os.dup(1)
    os.dup2(2, 1)
    sys.stdout = os.fdopen(results, "w", buffering=1, encoding=sys.stdout.encoding,
                           errors=sys.stdout.errors)
    sys._surfcli_fd1 = 1  # type: ignore[attr-defined]


def _interrupted(exc: KeyboardInterrupt | None) -> None:
    code = getattr(exc, "exit_code", 130)
    _error(str(exc) if exc is not None and str(exc) else
           "interrupted; the run directory keeps every file completed before the signal", code)
    sys.exit(code)


_json_errors = False
"""The command line asked for --json: a failure prints its JSON object on stdout too."""


def _error(message: str, exit_code: int) -> None:
    try:
        from surfcli.console import error
        error(message)
    except Exception:  # noqa: BLE001 - rich missing: plain stderr
        sys.stderr.write(f"error: {message}\n")
    _json_error(message, exit_code)


def _json_error(message: str, exit_code: int) -> None:
    """With --json: ``{"error": ..., "exit_code": N}`` on stdout, so a pipeline that parses
    stdout sees the failure as data (DESIGN.md, command conventions)."""
    if not _json_errors:
        return
    import json

    try:
        sys.stdout.write(json.dumps({"error": message, "exit_code": exit_code}) + "\n")
        sys.stdout.flush()
    except (OSError, ValueError):  # stdout closed: the exit code still says it
        pass
