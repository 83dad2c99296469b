"""The one console module: progress and human summaries on stderr, results on stdout.

Every command prints through here so that ``surfcli x ... --json | jq`` works: stdout carries
only results (one JSON object with ``--json``), stderr carries progress bars and tables.
"""

from __future__ import annotations

import json
import os
import sys
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any, Iterable, Iterator

from rich.console import Console

if TYPE_CHECKING:  # rich's progress and table modules load when a bar or table is drawn
    from rich.progress import Progress

err = Console(stderr=True, highlight=False)
"""Console on stderr for progress, warnings and the human summary."""


_nested_depth = 0
"""> 0 while a command runs as a step of ``surfcli scan``: its lines and tables are not shown."""
_job_bar: Progress | None = None
"""The one progress display of a whole job; a step's own bars become rows of it."""


def _quiet() -> bool:
    return _nested_depth > 0 or os.environ.get("SURFCLI_QUIET", "") not in ("", "0")


@contextmanager
def nested() -> Iterator[None]:
    """Run a command as a step of a job: its info lines and tables are suppressed (warnings
    and errors still show) and its progress bars join the job's display."""
    global _nested_depth
    _nested_depth += 1
    try:
        yield
    finally:
        _nested_depth -= 1


def _progress_disabled() -> bool:
    return (os.environ.get("SURFCLI_QUIET", "") not in ("", "0")
            or not err.is_terminal and os.environ.get("SURFCLI_PROGRESS") != "1")


def _plain_progress() -> bool:
    """Progress as plain lines: stderr is a log (not a terminal), progress is not silenced
    and no bar was forced with ``SURFCLI_PROGRESS=1``."""
    return (os.environ.get("SURFCLI_QUIET", "") in ("", "0") and not err.is_terminal
            and os.environ.get("SURFCLI_PROGRESS") != "1")


PLAIN_PERIOD_S = 10.0
"""Plain progress lines come at least this often (and at the start and end of the work)."""


class _PlainTask:
    """A progress bar for a log: one line at the start, one at least every
    ``PLAIN_PERIOD_S`` seconds while the work runs (from a timer thread, so a long step
    without advances still shows it is alive), and one at the end."""

    def __init__(self, description: str, total: int | None):
        import threading
        import time

        self.description, self.total, self.done = description, total, 0
        self._t0 = time.monotonic()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._line("started")
        self._thread = threading.Thread(target=self._tick, daemon=True)
        self._thread.start()

    def _tick(self) -> None:
        while not self._stop.wait(PLAIN_PERIOD_S):
            self._line()

    def _line(self, what: str = "") -> None:
        import time

        with self._lock:
            count = f"{self.done}/{self.total}" if self.total else f"{self.done}"
            elapsed = time.monotonic() - self._t0
            err.print(f"{self.description}: {count}{' ' + what if what else ''} "
                      f"({elapsed:.0f} s)", soft_wrap=True, highlight=False, markup=False)

    def advance(self, n: int = 1) -> None:
        self.done += n

    def update(self, **kw: Any) -> None:
        if "description" in kw:
            self.description = str(kw["description"]).strip()
        if "completed" in kw:
            self.done = int(kw["completed"])

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self._line("done")


@contextmanager
def _plain(description: str, total: int | None) -> Iterator[_PlainTask]:
    task = _PlainTask(description, total)
    try:
        yield task
    finally:
        task.close()


def _bar(disable: bool) -> Progress:
    """The one look of surfcli's progress bars, on stderr."""
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                               TimeElapsedColumn, TimeRemainingColumn)

    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), TimeRemainingColumn(), console=err, disable=disable,
                    transient=False)


@contextmanager
def job_progress(description: str, total: int | None) -> Iterator["_Task"]:
    """The single progress display of a job (``surfcli scan``): one row for the job, and one
    row for each bar a step opens with ``progress`` while it runs."""
    global _job_bar
    if _plain_progress():
        with _plain(description, total) as task:
            yield task  # type: ignore[misc]
        return
    bar = _bar(_progress_disabled())
    with bar:
        task_id = bar.add_task(description, total=total)
        _job_bar = bar
        try:
            yield _Task(bar, task_id)
        finally:
            _job_bar = None


def info(message: str) -> None:
    """A line of human information on stderr."""
    if not _quiet():
        err.print(message)


def warn(message: str) -> None:
    """A warning on stderr (always shown)."""
    err.print(f"[yellow]warning:[/yellow] {message}")


def error(message: str) -> None:
    """The one-line error of a failed command, on stderr."""
    err.print(f"[bold red]error:[/bold red] {message}", soft_wrap=True)


def emit_json(obj: Any) -> None:
    """Print one JSON object on stdout (the ``--json`` result)."""
    sys.stdout.write(json.dumps(obj, indent=None, sort_keys=False, default=_json_default) + "\n")
    sys.stdout.flush()


def emit(text: str) -> None:
    """Print a plain result line on stdout."""
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    return str(o)


def table(title: str, rows: Iterable[tuple[str, Any]]) -> None:
    """A two-column summary table on stderr."""
    if _quiet():
        return
    from rich.table import Table

    t = Table(title=title, show_header=False, title_justify="left")
    t.add_column(style="bold")
    t.add_column()
    for k, v in rows:
        t.add_row(str(k), str(v))
    err.print(t)


@contextmanager
def progress(description: str, total: int | None) -> Iterator["_Task"]:
    """A progress bar on stderr; ``with progress("capture", n) as p: p.advance()``.

    Inside a job (``job_progress``) the bar is a row of the job's display, removed when done.
    """
    if _job_bar is not None:
        job_bar = _job_bar
        task_id = job_bar.add_task(f"  {description}", total=total)
        try:
            yield _Task(job_bar, task_id)
        finally:
            job_bar.remove_task(task_id)
        return
    if _plain_progress():
        with _plain(description.strip(), total) as task:
            yield task  # type: ignore[misc]
        return
    disable = _quiet() or _progress_disabled()
    bar = _bar(disable)
    with bar:
        task_id = bar.add_task(description, total=total)
        yield _Task(bar, task_id)


class _Task:
    def __init__(self, bar: Progress, task_id: Any):
        self._bar, self._id = bar, task_id

    def advance(self, n: int = 1) -> None:
        self._bar.advance(self._id, n)

    def update(self, **kw: Any) -> None:
        self._bar.update(self._id, **kw)
