"""The run directory and its manifest ``run.json``.

Layout (``docs/run-directory.md`` is the contract)::

    RUN_DIR/
      run.json             manifest (schema surfcli/run@1)
      config/<stage>.json  resolved configuration of each stage that ran
      rig/                 rig.json: sensor model, intrinsics, hand-eye, robot, base_T_scene
      captures/<name>/     frame_000000.npz ..., trajectory.json
      <stage>/             each stage's outputs

A command opens a :class:`CommandRecord` (``with run.record(...) as rec``); inputs and outputs
are registered with their sha256 and the record (argv, version, config, seed, timing, exit
status) is appended to the manifest when the block ends, whether it succeeds or fails. The
manifest is rewritten atomically under an exclusive lock, so concurrent commands on one run
directory cannot lose each other's records.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import re
import socket
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator

from surfcli import __version__
from surfcli.errors import InputError, SurfcliError, interrupt_in
from surfcli.runs import layout
from surfcli.runs.jsonio import dumps, read_json, write_json

MANIFEST = "run.json"
RUN_KIND, RUN_VERSION = "run", 1
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def check_name(name: str, what: str = "name") -> str:
    """Capture and stage names become folder names: keep them short and portable."""
    if not _NAME_RE.match(name):
        raise InputError(f"invalid {what} {name!r}",
                         hint="use letters, digits, '.', '_' or '-', at most 64 characters")
    return name


_steps: list[str] = []
"""Stack of job step names: a stage run as a step of ``surfcli scan`` (or a batch task) is
recorded with the job's command line and the step's name."""


@contextmanager
def as_step(name: str) -> Iterator[None]:
    """Record the stages run inside this block as step ``name`` of a job."""
    _steps.append(name)
    try:
        yield
    finally:
        _steps.pop()


def _current_argv() -> list[str]:
    return list(sys.argv)


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


@dataclass
class RunDir:
    """A run directory on disk. Creating the object does not touch the disk."""

    root: Path

    def __post_init__(self) -> None:
        self.root = Path(self.root)

    # -- layout -------------------------------------------------------------------------
    def path(self, rel: str) -> Path:
        """A file of the run directory by its name in ``runs/layout.py``."""
        return self.root / rel

    @property
    def manifest_path(self) -> Path:
        return self.root / MANIFEST

    def config_path(self, stage: str) -> Path:
        return self.root / "config" / f"{check_name(stage, 'stage')}.json"

    @property
    def rig_dir(self) -> Path:
        return self.root / "rig"

    def capture_dir(self, name: str) -> Path:
        return self.root / "captures" / check_name(name, "capture name")

    def stage_dir(self, stage: str) -> Path:
        return self.root / check_name(stage, "stage")

    def captures(self) -> list[str]:
        d = self.root / "captures"
        return sorted(p.name for p in d.iterdir() if (p / "trajectory.json").is_file()) \
            if d.is_dir() else []

    def choose_capture(self, name: str | None, registered: bool = False) -> str:
        """The capture a stage reads: the one named, or the run's only one. ``registered``:
        of several, the only one that has been registered (``register/<name>/``), which is
        the reconstruction a user scores or evaluates after ``register`` (a scan's
        ``final``: its top frame and the optimiser's sweeps are never registered)."""
        names = self.captures()
        if name is None and registered and len(names) > 1:
            done = [n for n in names if (self.root / layout.REGISTER_DIR / n).is_dir()]
            if len(done) == 1:
                return done[0]
        if name is not None:
            if name not in names:
                raise InputError(f"{self.root}: no capture {name!r}",
                                 hint=("captures: " + ", ".join(names)) if names else
                                 "the run has no captures")
            return name
        if not names:
            raise InputError(f"{self.root}: the run has no captures",
                             hint="record one with 'surfcli capture' or pass --input FILE")
        if len(names) > 1:
            raise InputError(f"{self.root}: the run has {len(names)} captures; choose one with "
                             "--capture", hint="captures: " + ", ".join(names))
        return names[0]

    # -- manifest -----------------------------------------------------------------------
    def ensure(self) -> "RunDir":
        """Create the directory and an empty manifest if there is none; refuse a folder that
        holds something other than a surfcli run."""
        if self.root.exists() and not self.root.is_dir():
            raise InputError(f"{self.root}: exists and is not a directory")
        if self.root.is_dir() and not self.manifest_path.exists():
            foreign = [p.name for p in self.root.iterdir() if not p.name.startswith(".")]
            if foreign:
                raise InputError(f"{self.root}: not a surfcli run directory (no run.json, but "
                                 f"holds {', '.join(sorted(foreign)[:3])})",
                                 hint="choose a new or empty folder")
        self.root.mkdir(parents=True, exist_ok=True)
        if not self.manifest_path.exists():
            with self._locked():
                if not self.manifest_path.exists():
                    write_json(self.manifest_path, RUN_KIND, RUN_VERSION,
                               {"surfcli_version": __version__, "created": _now(),
                                "job": None, "commands": []})
        else:
            self.read_manifest()
        from surfcli.runs.stale import clear_stale

        # a killed command's half-written captures go (only those whose process is gone)
        self.stale = clear_stale(self.root / "captures")
        return self

    def exists(self) -> bool:
        return self.manifest_path.is_file()

    def require(self) -> "RunDir":
        """For commands that read a run: it must exist."""
        if not self.exists():
            raise InputError(f"{self.root}: not a surfcli run directory (no run.json)",
                             hint="run 'surfcli capture' into it first")
        self.read_manifest()
        return self

    def read_manifest(self) -> dict[str, Any]:
        return read_json(self.manifest_path, RUN_KIND, RUN_VERSION)

    @contextmanager
    def _locked(self) -> Iterator[None]:
        lock = self.root / ".run.lock"
        with open(lock, "a+") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    def update_manifest(self, fn) -> None:
        """Apply ``fn(doc) -> None`` to the manifest under the lock and rewrite it atomically."""
        with self._locked():
            doc = self.read_manifest()
            fn(doc)
            body = {k: v for k, v in doc.items() if k != "schema"}
            from surfcli.runs.atomic import write_text

            write_text(self.manifest_path, dumps(RUN_KIND, RUN_VERSION, body))

    @contextmanager
    def record(self, command: str, config: dict[str, Any] | None = None,
               seed: int | None = None, argv: list[str] | None = None) -> Iterator["CommandRecord"]:
        """Record one command in the manifest: see the module docstring."""
        self.ensure()
        rec = CommandRecord(self, command, argv if argv is not None else _current_argv(),
                            config or {}, seed, step=_steps[-1] if _steps else None)
        try:
            yield rec
        except SurfcliError as exc:
            rec.finish(exc.exit_code, str(exc))
            raise
        except KeyboardInterrupt:
            rec.finish(130, "interrupted")
            raise
        except BaseException as exc:
            ki = interrupt_in(exc)  # a signal during compiled code
            if ki is not None:
                rec.finish(130, "interrupted")
                raise ki from None
            rec.finish(getattr(exc, "code", 1) if isinstance(exc, SystemExit) else 1,
                       f"{type(exc).__name__}: {exc}")
            raise
        else:
            rec.finish(0, None)

    def check_job(self, doc: dict[str, Any], job: str) -> None:
        """Refuse a manifest ``doc`` that another job (``rus`` or ``wound``) has claimed."""
        if doc.get("job") not in (None, job):
            raise InputError(f"{self.root}: this run belongs to the {doc['job']!r} job, "
                             f"not {job!r}", hint="choose a new run directory")

    def set_job(self, job: str) -> None:
        """Claim the run for a job; refuse a run of another job (``check_job``)."""
        def claim(doc):
            self.check_job(doc, job)
            doc["job"] = job
        self.update_manifest(claim)

    def write_config(self, stage: str, config: dict[str, Any]) -> Path:
        return write_json(self.config_path(stage), "config", 1, {"stage": stage,
                                                                  "config": config})

    def rel(self, path: Path) -> str:
        path = Path(path)
        try:
            return str(path.resolve().relative_to(self.root.resolve()))
        except ValueError:
            return str(path.resolve())


@dataclass
class CommandRecord:
    run: RunDir
    command: str
    argv: list[str]
    config: dict[str, Any]
    seed: int | None
    step: str | None = None
    """The job step this command ran as (``scan``), or None when typed by hand."""
    start: str = field(default_factory=_now)
    _t0: float = field(default_factory=time.perf_counter)
    inputs: list[dict[str, str]] = field(default_factory=list)
    outputs: list[dict[str, str]] = field(default_factory=list)
    results: dict[str, Any] = field(default_factory=dict)

    def input(self, path: str | Path) -> None:
        p = Path(path)
        if p.is_file():
            self.inputs.append({"path": self.run.rel(p), "sha256": sha256_file(p)})

    def output(self, path: str | Path, sha256: str | None = None) -> None:
        """Record an output file; ``sha256``: its digest when the writer hashed the bytes it
        wrote (the file is not read again)."""
        p = Path(path)
        if p.is_file():
            self.outputs.append({"path": self.run.rel(p),
                                 "sha256": sha256 if sha256 is not None else sha256_file(p)})

    def finish(self, status: int, error: str | None) -> None:
        entry = {"command": self.command, "argv": self.argv, "surfcli_version": __version__,
                 "config": self.config, "seed": self.seed, "inputs": self.inputs,
                 "outputs": self.outputs, "results": self.results, "start": self.start,
                 "end": _now(), "seconds": round(time.perf_counter() - self._t0, 3),
                 "exit_status": status, "error": error, "host": socket.gethostname(),
                 "pid": os.getpid()}
        if self.step is not None:
            entry["step"] = self.step
        try:
            self.run.update_manifest(lambda doc: doc.setdefault("commands", []).append(entry))
        except (OSError, json.JSONDecodeError):  # never mask the command's own error
            pass
