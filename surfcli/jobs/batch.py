"""``surfcli batch``: one task per manifest row, each in its own run directory, on Dask.

A manifest (CSV or Parquet) names one task per row: its job and the job's inputs and
parameters. Every row is checked before anything runs (``read_manifest``: unknown columns,
jobs, settings and values, missing scenes are refused with the row number, exit 2, nothing
written). Each task runs ``run_task`` on a Dask worker process: the job's stages, in that
process, into ``OUT/<id>/`` (the stage layer: no subprocess, no click), and leaves
``OUT/<id>/batch.json`` saying how it ended and with which checksum of its inputs and
parameters. The client collects the rows into ``OUT/results.csv``, ``results.parquet`` and
``summary.html`` (``write_results``).

Jobs (``JOBS``):

- ``scan-rus``, ``scan-wound``: ``surfcli scan --job rus|wound`` (``jobs/scan.py``), with the
  ``ScanOptions`` columns (seed, scene, phantom, quick, side, step_m, max_views, report) and
  ``<step>.<setting>`` columns that change one setting of one step's stage config (for
  example ``optimize.optimizer`` = bo, ``sweep.capture.sensor``); a setting of the stage's
  algorithm config may skip the group named after the stage (``optimize.optimizer`` stands for
  ``optimize.optimize.optimizer``).
- ``steps``: an explicit list of stages (``steps`` = ``capture;localize;score``), each
  configured by ``<stage>.<setting>`` columns (``{run}`` stands for the row's run directory).
- ``study-optimize``: the optimisation studies (RUS Table I, CEM vs BO sweeps-to-target): a
  phantom, the top frame, ``localize``, ``optimize``; with ``reeval`` = N the chosen
  trajectory is swept again on N fresh sensor-noise seeds (the winner's-curse check of
  docs/optimize.md) and its mean score reported.
- ``noop``: no stage (``sleep_s`` seconds of waiting): the batch machinery's own cost.

Parallelism comes from Dask: a task runs one stage at a time in one thread, so ``optimize``
runs its agents in the task's process (``workers`` = 1) rather than a pool of its own, and the
BLAS, OpenMP and numba thread pools of a worker and surfcli's own loops (Embree casts,
``surfcli.cores``) are capped (``thread_env``, and ``jobs/threadcap.ThreadCap`` on workers
this batch did not start), so N workers use N cores and do not oversubscribe them.

Retries: a task whose worker died (``KilledWorker``) is submitted again, up to ``retries``
times; a task that failed by itself (bad input, no answer) is recorded as it failed, with
its exit code and message, and the other rows go on.

Resume: a row whose ``batch.json`` says ``ok`` with the same checksum is not run again; the
rest run again, a scan row continuing its scan from its last complete step (``jobs/scan.py``).
Every stage is deterministic given its settings and seeds, so the results equal those of an
uninterrupted batch.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import shutil
import socket
import time
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

from surfcli.errors import InputError, SurfcliError
from surfcli.jobs.threads import THREAD_VARS, thread_env
from surfcli.runs.layout import BATCH_FILE
from surfcli.runs.layout import BATCH_REEVAL as REEVAL_FILE
from surfcli.runs.layout import BATCH_RESULTS_CSV as RESULTS_CSV
from surfcli.runs.layout import BATCH_RESULTS_PARQUET as RESULTS_PARQUET
from surfcli.runs.layout import BATCH_SUMMARY_HTML as SUMMARY_HTML
from surfcli.runs.layout import BATCH_TASK as TASK_FILE

JOBS = ("scan-rus", "scan-wound", "steps", "study-optimize", "noop")
"""The job names a manifest's ``job`` column may hold."""

BATCH_KIND, TASK_KIND, VERSION = "batch", "batch-task", 1

SCAN_COLUMNS = ("seed", "scene", "phantom", "quick", "side", "step_m", "max_views", "report")
"""``ScanOptions`` fields a scan row may set (the rig is the simulated one)."""
ALIASES = {"step": "step_m", "max-views": "max_views"}
"""The ``surfcli scan`` option names, accepted as column names too."""
STUDY_COLUMNS = ("seed", "scene", "phantom", "reeval")
COMMON_COLUMNS = ("id", "job")
BATCH_REPORT_DEFAULT = False
"""A scan row writes no report.html unless its ``report`` column says so: the batch's
summary.html is the report of a batch, and 1,000 copies of plotly.js are 4 GB."""

RESULT_COLUMNS = ("id", "job", "status", "exit_code", "message", "seconds", "attempts",
                  "worker", "worker_rss_mb")
KEY_COLUMNS = ("score", "fscore", "accuracy_mean_mm", "vessel_coverage", "views",
               "stop_reason", "sweep_length_m", "optimize_best_score", "optimize_sweeps",
               "optimize_height_min_m", "optimize_height_max_m", "reeval_score",
               "probe_poses", "probe_reachable", "probe_path_m", "recording_path_m")
"""The numbers the jobs report (``jobs/summary.key_results``), one column each; empty where
a job does not report it."""
TIMING_COLUMNS = ("seconds", "attempts", "worker", "worker_rss_mb")
"""Columns that say how a row ran, not what it found: they differ between two runs of the
same batch; every other column is the same for the same manifest and seeds."""

REEVAL_SEED0 = 10_000
"""Fresh-noise seeds of the re-sweeps (``reeval``): 10000, 10001, ... (bench/bench_optimize)."""
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")


# -- the manifest -----------------------------------------------------------------------------

@dataclass
class Task:
    """One manifest row, checked: what ``run_task`` needs (plain values, picklable)."""

    id: str
    row: int
    """1-based row number in the manifest (the header is row 0)."""
    job: str
    options: dict[str, Any] = field(default_factory=dict)
    """scan-*: ``ScanOptions`` fields; study-optimize: seed, scene, phantom, reeval; noop:
    sleep_s."""
    overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Step (or stage) name -> nested settings to merge into its config."""
    stages: list[str] = field(default_factory=list)
    """steps: the stage names, in order."""
    checksum: str = ""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def read_manifest(path: str | os.PathLike) -> list[Task]:
    """The checked tasks of a manifest file (``.csv`` or ``.parquet``).

    Raises ``InputError`` naming the file, the row (1-based, header excluded) and the column
    for the first problem found: an unknown column or job, a value of the wrong type, a
    setting the stage's config does not have (``config_from_dict``), a missing scene folder,
    a duplicate id."""
    import pandas as pd

    p = Path(path)
    if not p.is_file():
        raise InputError(f"manifest {p} not found")
    try:
        if p.suffix.lower() == ".csv":
            df = pd.read_csv(p, dtype=str, keep_default_na=False, skipinitialspace=True)
        elif p.suffix.lower() in (".parquet", ".pq"):
            df = pd.read_parquet(p)
        else:
            raise InputError(f"manifest {p}: unknown format {p.suffix!r}",
                             hint="a .csv or .parquet table, one row per task")
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001 - pandas/pyarrow raise many kinds
        raise InputError(f"manifest {p}: not a readable table ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    df.columns = [str(c).strip() for c in df.columns]
    if "job" not in df.columns:
        raise InputError(f"manifest {p}: no 'job' column", hint="jobs: " + ", ".join(JOBS))
    if len(df) == 0:
        raise InputError(f"manifest {p}: no rows")
    rows = [{c: _cell(v) for c, v in zip(df.columns, values)}
            for values in df.itertuples(index=False, name=None)]
    for c in df.columns:
        if c not in _KNOWN and "." not in c:
            first = next((i + 1 for i, r in enumerate(rows) if r[c] is not None), None)
            raise InputError(f"manifest {p}" + (f" row {first}" if first else "") +
                             f": unknown column {c!r}",
                             hint="columns: id, job, " + ", ".join(sorted(_KNOWN - {"id", "job"}))
                                  + ", and <step>.<setting>")
    tasks: list[Task] = []
    seen: dict[str, int] = {}
    digests: dict[str, str] = {}
    for i, cells in enumerate(rows, start=1):
        try:
            t = _task(i, {c: v for c, v in cells.items() if v is not None}, digests)
        except InputError as exc:
            exc.message = f"manifest {p} row {i}: {exc.message}"
            raise
        if t.id in seen:
            raise InputError(f"manifest {p} row {i}: id {t.id!r} repeats row {seen[t.id]}")
        seen[t.id] = i
        tasks.append(t)
    return tasks


_KNOWN = set(COMMON_COLUMNS) | set(SCAN_COLUMNS) | set(STUDY_COLUMNS) | set(ALIASES) | {
    "steps", "sleep_s"}


def _cell(v: Any) -> Any:
    """A manifest cell as a plain value; empty (or NaN/None in Parquet) means unset."""
    if v is None:
        return None
    if isinstance(v, str):
        return v.strip() or None
    try:
        import math

        if isinstance(v, float) and math.isnan(v):
            return None
    except TypeError:
        pass
    return v.item() if hasattr(v, "item") else v


def _task(row: int, cells: dict[str, Any], digests: dict[str, str]) -> Task:
    job = cells.pop("job", None)
    if job not in JOBS:
        raise InputError(f"unknown job {job!r}", hint="jobs: " + ", ".join(JOBS))
    tid = str(cells.pop("id", row))
    if not _ID.match(tid) or tid in (BATCH_FILE, RESULTS_CSV, RESULTS_PARQUET, SUMMARY_HTML):
        raise InputError(f"invalid id {tid!r}",
                         hint="letters, digits, '.', '_' or '-', at most 64 characters")
    cells = {ALIASES.get(k, k): v for k, v in cells.items()}
    plain = {k: v for k, v in cells.items() if "." not in k}
    dotted = {k: v for k, v in cells.items() if "." in k}
    task = Task(id=tid, row=row, job=job)
    if job in ("scan-rus", "scan-wound"):
        _not_for(job, plain, SCAN_COLUMNS)
        task.options = _scan_options(job, plain)
        steps = _scan_steps(task.options)
    elif job == "study-optimize":
        _not_for(job, plain, STUDY_COLUMNS)
        task.options = _study_options(plain)
        steps = _study_steps(task.options)
    elif job == "steps":
        _not_for(job, plain, ("steps",))
        task.stages = _stage_list(plain.get("steps"))
        steps = None
    else:
        _not_for(job, plain, ("sleep_s",))
        task.options = {"sleep_s": _parse(float, plain.get("sleep_s", 0.0), "sleep_s")}
        if dotted:
            raise InputError(f"column {next(iter(dotted))!r} does not apply to job noop")
        steps = []
    task.overrides = _overrides(task, dotted, steps)
    built = _final_steps(task, Path("/batch-check"))  # every config, as its stage builds it
    task.checksum = _checksum(task, built, digests)
    return task


def _not_for(job: str, plain: dict[str, Any], allowed: Iterable[str]) -> None:
    extra = sorted(set(plain) - set(allowed))
    if extra:
        raise InputError(f"column {extra[0]!r} does not apply to job {job}",
                         hint=f"{job} takes " + (", ".join(allowed) or "no columns"))


def _scan_options(job: str, plain: dict[str, Any]) -> dict[str, Any]:
    """``ScanOptions`` as a dict, checked as ``surfcli scan`` checks them, except that the
    scene is only required to exist: whether it is a usable scene is the row's own
    outcome (the worker loads it)."""
    from surfcli.jobs.plans import DEFAULT_PHANTOM, ScanOptions

    hints = typing.get_type_hints(ScanOptions)
    kw = {k: _parse(hints[k], v, k) for k, v in plain.items()}
    kw.setdefault("report", BATCH_REPORT_DEFAULT)
    j = job.removeprefix("scan-")
    if kw.get("scene") and kw.get("phantom"):
        raise InputError("give scene or phantom, not both")
    if kw.get("scene"):
        kw["scene"] = _existing_dir(kw["scene"], "scene")
    else:
        kw["phantom"] = kw.get("phantom") or DEFAULT_PHANTOM[j]
    opts = ScanOptions(job=j, **kw)
    if opts.side not in ("left", "right"):
        raise InputError(f"side must be left or right, got {opts.side!r}")
    if not opts.scene:
        from surfcli.jobs.scan import check_inputs

        check_inputs(opts)  # the phantom's name, and whether it fits the job
    elif not opts.step_m > 0 or (opts.max_views is not None and opts.max_views < 1):
        raise InputError("step_m must be > 0 and max_views >= 1")
    return opts.to_dict()


def _study_options(plain: dict[str, Any]) -> dict[str, Any]:
    from surfcli.rig.sim.phantoms import PHANTOMS

    o = {"seed": _parse(int, plain.get("seed", 0), "seed"),
         "reeval": _parse(int, plain.get("reeval", 0), "reeval"),
         "scene": None, "phantom": None}
    if plain.get("scene") and plain.get("phantom"):
        raise InputError("give scene or phantom, not both")
    if plain.get("scene"):
        o["scene"] = _existing_dir(str(plain["scene"]), "scene")
    else:
        o["phantom"] = str(plain.get("phantom", "leg"))
        if o["phantom"] not in PHANTOMS:
            raise InputError(f"unknown phantom {o['phantom']!r}",
                             hint="valid: " + ", ".join(PHANTOMS))
    if o["reeval"] < 0:
        raise InputError(f"reeval must be >= 0, got {o['reeval']}")
    return o


def _existing_dir(path: str, what: str) -> str:
    p = Path(path).expanduser()
    if not p.is_dir():
        raise InputError(f"{what} folder {path} not found")
    return str(p.resolve())


def _stage_list(value: Any) -> list[str]:
    from surfcli.stages import STAGES

    if not value:
        raise InputError("job steps needs a 'steps' column (stage names, e.g. "
                         "capture;localize;score)")
    names = [s.strip() for s in str(value).split(";") if s.strip()]
    for n in names:
        if n not in STAGES:
            raise InputError(f"unknown stage {n!r} in steps", hint="stages: " + ", ".join(STAGES))
    if len(set(names)) != len(names):
        raise InputError("a stage appears twice in steps (each stage once; a scan job runs "
                         "capture twice)")
    return names


# -- steps and their settings ---------------------------------------------------------------

def _scan_steps(options: dict[str, Any]):
    from surfcli.jobs.plans import ScanOptions, build_steps

    return build_steps(ScanOptions.from_dict(options))


def _study_steps(o: dict[str, Any]):
    """The optimisation study: phantom (or the given scene) -> top frame -> localize ->
    optimize (RUS §III-C..G), the steps of ``scan --job rus`` up to its optimisation."""
    from surfcli.jobs.engine import RUN, Step
    from surfcli.jobs.plans import TOP_POSE
    from surfcli.runs import layout

    scene = o["scene"] or f"{RUN}/{layout.SCENE}"
    steps = []
    if not o["scene"]:
        steps.append(Step("phantom", "phantom", {"kind": o["phantom"], "seed": o["seed"],
                                                  "out": scene},
                          title=f"phantom {o['phantom']}", outputs_glob=f"{layout.SCENE}/**/*"))
    steps += [
        Step("top", "capture", {"scene": scene, "pose": TOP_POSE, "name": "top",
                                "overwrite": True, "capture": {"seed": o["seed"]}},
             title="top frame"),
        Step("localize", "localize", {"capture": "top", "localize": {"seed": o["seed"]}},
             title="localize"),
        Step("optimize", "optimize", {"rig": "sim", "scene": scene,
                                      "optimize": {"seed": o["seed"]}}, title="optimize"),
    ]
    return steps


def _overrides(task: Task, dotted: dict[str, Any], steps) -> dict[str, dict[str, Any]]:
    """``<step>.<setting>`` columns as nested dicts per step, values parsed to the type of
    the stage config's field."""
    from surfcli.stages import stage_module

    if task.job == "steps":
        stage_of = {n: n for n in task.stages}
    else:
        stage_of = {s.name: s.stage for s in steps}
    out: dict[str, dict[str, Any]] = {}
    for col, raw in sorted(dotted.items()):
        name, *path = col.split(".")
        if name not in stage_of:
            raise InputError(f"column {col!r}: job {task.job} has no step {name!r}",
                             hint="steps: " + ", ".join(stage_of))
        stage = stage_of[name]
        Config = stage_module(stage).Config
        path = _resolve(Config, stage, path, col)
        value = _parse_path(Config, path, raw, col)
        if path[-1] == "workers" and value != 1:
            raise InputError(f"column {col!r}: batch runs a row's agents in its own process "
                             "(workers = 1); its parallelism is the batch's --workers")
        d = out.setdefault(name, {})
        for k in path[:-1]:
            d = d.setdefault(k, {})
        d[path[-1]] = value
    return out


def _resolve(Config: type, stage: str, path: list[str], col: str) -> list[str]:
    """``optimize.optimizer`` -> ``optimize.optimize.optimizer``: a setting of the stage's
    algorithm config (the field named after the stage) without the group's name."""
    names = {f.name for f in dataclasses.fields(Config)}
    if not path:
        raise InputError(f"column {col!r} names a step but no setting")
    if path[0] not in names and stage in names:
        return [stage, *path]
    return path


def _parse_path(cls: type, path: list[str], raw: Any, col: str) -> Any:
    hints = typing.get_type_hints(cls)
    name = path[0]
    if name not in hints:
        raise InputError(f"column {col!r}: {cls.__name__} has no setting {name!r}",
                         hint="settings: " + ", ".join(f.name for f in dataclasses.fields(cls)))
    hint = hints[name]
    if len(path) == 1:
        return _parse(hint, raw, col)
    for h in _options(hint):
        if dataclasses.is_dataclass(h):
            return _parse_path(h, path[1:], raw, col)
        if h is dict or typing.get_origin(h) is dict:  # free-form (phantom params)
            return _parse(Any, raw, col)
    raise InputError(f"column {col!r}: {name} is a single setting, not a group")


def _options(hint: Any) -> tuple:
    import types

    if typing.get_origin(hint) in (typing.Union, getattr(types, "UnionType", None)):
        return typing.get_args(hint)
    return (hint,)


def _parse(hint: Any, raw: Any, col: str) -> Any:
    """A cell as a value of type ``hint``: numbers, booleans (true/false/1/0/yes/no),
    ``none``, tuples written ``0,0,0.5`` (and pairs of points ``-0.15,0 0.15,0``)."""
    opts = _options(hint)
    if isinstance(raw, str) and raw.lower() in ("none", "null") and type(None) in opts:
        return None
    errors = []
    for h in opts:
        if h is type(None):
            continue
        try:
            return _parse_one(h, raw)
        except (TypeError, ValueError) as exc:
            errors.append(str(exc))
    name = getattr(hint, "__name__", None) or str(hint).replace("typing.", "")
    raise InputError(f"column {col!r}: {raw!r} is not a valid {name}")


def _parse_one(h: Any, raw: Any) -> Any:
    if h is Any:
        if not isinstance(raw, str):
            return raw
        for conv in (int, float):
            try:
                return conv(raw)
            except ValueError:
                pass
        return {"true": True, "false": False}.get(raw.lower(), raw)
    if h is bool:
        if isinstance(raw, bool):
            return raw
        v = {"true": True, "1": True, "yes": True, "false": False, "0": False,
             "no": False}.get(str(raw).lower())
        if v is None:
            raise ValueError(raw)
        return v
    if h is int:
        if isinstance(raw, float) and raw.is_integer():
            return int(raw)
        if isinstance(raw, bool) or isinstance(raw, float):
            raise ValueError(raw)
        return int(raw)
    if h is float:
        if isinstance(raw, bool):
            raise ValueError(raw)
        return float(raw)
    if h is str:
        return str(raw)
    if h is tuple or typing.get_origin(h) is tuple:
        args = typing.get_args(h)
        if isinstance(raw, (list, tuple)):
            return tuple(raw)
        text = str(raw).strip()
        if args and typing.get_origin(args[0]) is tuple:  # ((x, y), (x, y))
            return tuple(tuple(float(x) for x in g.split(",")) for g in text.split())
        inner = args[0] if args else float
        conv = str if inner is str else float
        return tuple(conv(x) for x in text.split(","))
    raise TypeError(f"cannot read a {h} from a manifest cell")


def _final_steps(task: Task, root: Path) -> list:
    """The steps a task runs with its overrides merged, each config built (and so checked)
    as its stage will build it for run directory ``root``."""
    from surfcli.jobs.engine import Step

    if task.job in ("scan-rus", "scan-wound"):
        steps = _scan_steps(task.options)
    elif task.job == "study-optimize":
        steps = _study_steps(task.options)
    elif task.job == "steps":
        steps = [Step(n, n, {}, title=n) for n in task.stages]
    else:
        return []
    for s in steps:
        cfg = _merge(s.config, task.overrides.get(s.name, {}))
        if s.stage == "optimize":  # one process per row: the batch's workers are the pool
            cfg.setdefault("optimize", {})["workers"] = 1
        s.config = json.loads(json.dumps(cfg))
        try:
            s.build(root)
        except TypeError as exc:  # a required setting missing (the dataclass's own message)
            raise InputError(f"step {s.name} ({s.stage}): {exc}".replace("__init__() ", "")) \
                from None
        except InputError as exc:
            exc.message = f"step {s.name} ({s.stage}): {exc.message}"
            raise
    return steps


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in extra.items():
        out[k] = _merge(out.get(k) or {}, v) if isinstance(v, dict) else v
    return out


def _checksum(task: Task, steps, digests: dict[str, str]) -> str:
    """sha256 of what decides the row's results: the job, its options and every step's
    config, the surfcli version, and the content of the scene folders it reads."""
    from surfcli import __version__

    scenes = sorted({v for s in steps for v in _strings(s.config)
                     if v.startswith("/") and Path(v).is_dir()}
                    | ({task.options["scene"]} if task.options.get("scene") else set()))
    for d in scenes:
        if d not in digests:
            digests[d] = _dir_digest(Path(d))
    doc = {"job": task.job, "options": task.options, "overrides": task.overrides,
           "stages": task.stages, "steps": [s.to_dict() for s in steps],
           "surfcli": __version__, "inputs": {d: digests[d] for d in scenes}}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def _strings(value: Any) -> Iterable[str]:
    if isinstance(value, str):
        yield value
    elif isinstance(value, dict):
        for v in value.values():
            yield from _strings(v)
    elif isinstance(value, (list, tuple)):
        for v in value:
            yield from _strings(v)


def _dir_digest(d: Path) -> str:
    from surfcli.runs.rundir import sha256_file

    h = hashlib.sha256()
    for p in sorted(d.rglob("*")):
        if p.is_file() and not p.name.startswith("."):
            h.update(f"{p.relative_to(d)}\0{sha256_file(p)}\n".encode())
    return h.hexdigest()


# -- one task, on a worker -----------------------------------------------------------------------

def run_task(task: dict[str, Any], out: str, attempt: int = 1) -> dict[str, Any]:
    """Run one row into ``out/<id>/`` and return its results row (never raises for the
    row's own failure: the status, exit code and message say it). Writes ``batch.json``
    there at the start (status running, with this process's id) and at the end."""
    from surfcli.runs.jsonio import write_json
    from surfcli.runs.rundir import RunDir

    t = Task(**task)
    root = Path(out) / t.id
    t0 = time.perf_counter()
    worker = _worker_name()
    row: dict[str, Any] = {"id": t.id, "job": t.job, "status": "running", "exit_code": None,
                           "message": "", "seconds": None, "attempts": attempt,
                           "worker": worker}
    numbers: dict[str, Any] = {}
    try:
        run = _prepare(t, RunDir(root))
        write_json(root / TASK_FILE, TASK_KIND, VERSION,
                   {"task": t.to_dict(), "checksum": t.checksum, "pid": os.getpid(),
                    "result": row})
        numbers = RUNNERS[t.job](run, t)
        row.update(status="ok", exit_code=0)
    except SurfcliError as exc:
        row.update(status="failed", exit_code=exc.exit_code, message=str(exc))
    except Exception as exc:  # noqa: BLE001 - a bug in a stage: the row says so, others go on
        row.update(status="failed", exit_code=1,
                   message=f"internal error: {type(exc).__name__}: {exc}")
    row["seconds"] = round(time.perf_counter() - t0, 3)
    row["worker_rss_mb"] = _peak_rss_mb()
    row.update({k: numbers.get(k) for k in KEY_COLUMNS})
    try:
        write_json(root / TASK_FILE, TASK_KIND, VERSION,
                   {"task": t.to_dict(), "checksum": t.checksum, "pid": os.getpid(),
                    "result": row})
    except OSError as exc:
        row.update(status="failed", exit_code=2, message=f"cannot write {root}: {exc}")
    return row


def _peak_rss_mb() -> float | None:
    """The peak resident memory of this (worker) process so far, MB."""
    try:
        import resource

        return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)  # KiB on Linux
    except (ImportError, OSError):
        return None


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return f"{socket.gethostname()}:{os.getpid()}"


def _prepare(t: Task, run):
    """The row's run directory, ready for its job: a scan interrupted before (by a lost
    worker or a killed batch) with the same steps continues; anything else that is there
    from an earlier attempt is cleared, so every attempt starts from the same state."""
    from surfcli.jobs.engine import Job

    if run.root.is_dir():
        state = Job.read_state(run) if run.exists() else None
        if not (state and t.job != "noop" and _same_steps(state, t, run)):
            _clear(run.root)
    run.ensure()
    return run


def _same_steps(state: dict[str, Any], t: Task, run) -> bool:
    saved = [(s.get("name"), s.get("config")) for s in state.get("steps", [])]
    return saved == [(s.name, s.config) for s in _task_steps(t, run)]


def _task_steps(t: Task, run) -> list:
    """Every step of the row's job (``_final_steps``, and a study's re-sweep)."""
    from surfcli.jobs.engine import Step

    steps = _final_steps(t, run.root)
    n = t.options.get("reeval", 0) if t.job == "study-optimize" else 0
    if n:
        steps.append(Step("reeval", "reeval", {"n": n}, title=f"re-sweep on {n} noise seeds",
                          outputs_glob=REEVAL_FILE, run=lambda: _reeval(run, n)))
    return steps


def _clear(root: Path) -> None:
    for p in root.iterdir():
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


def _run_scan(run, t: Task) -> dict[str, Any]:
    from surfcli.jobs import scan as jobs
    from surfcli.jobs.engine import Job
    from surfcli.jobs.plans import ScanOptions

    o = dict(t.options)
    job = o.pop("job")
    opts = jobs.new_options(job, o.pop("scene"), o.pop("phantom"), **o)  # loads the scene
    state = Job.read_state(run)
    if state is not None and ScanOptions.from_dict(state.get("options", {})) != opts:
        state = None
    if state is None:
        jobs.check_new_run(run, opts.job)
    steps = _final_steps(t, run.root)
    _, summary = jobs.run_scan(run, opts, state, steps=steps)
    return _key_numbers(summary["summary"])


def _run_steps(run, t: Task) -> dict[str, Any]:
    from surfcli.jobs.summary import key_results

    steps = _final_steps(t, run.root)
    _run_job(run, t, steps)
    numbers = {**key_results(run, "wound"), **key_results(run, "rus")}
    for s in steps:  # score and eval files are named after the capture, not always "final"
        name = s.config.get("name") or s.config.get("capture")
        d = _read(run.root / s.stage / f"{name}.json") if s.stage in ("score", "eval") else None
        if d and s.stage == "score":
            numbers["score"] = d.get("score")
        elif d:
            numbers["fscore"] = d.get("fscore")
            if d.get("accuracy_mean_m") is not None:
                numbers["accuracy_mean_mm"] = 1e3 * d["accuracy_mean_m"]
    return _key_numbers(numbers)


def _read(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _run_study(run, t: Task) -> dict[str, Any]:
    from surfcli.jobs.summary import key_results

    n = t.options.get("reeval", 0)
    _run_job(run, t, _task_steps(t, run))
    numbers = key_results(run, "rus")
    if n:
        numbers["reeval_score"] = json.loads(run.path(REEVAL_FILE).read_text())["mean_score"]
    return _key_numbers(numbers)




def _reeval(run, n: int) -> None:
    """Sweep the optimiser's chosen trajectory again on ``n`` fresh sensor-noise seeds and
    write their scores: the best of many noisy scores is biased upwards (the winner's curse,
    docs/optimize.md), so optimisers are compared on these."""
    import numpy as np

    from surfcli.runs import layout
    from surfcli.runs.atomic import write_text
    from surfcli.rus.optimize import SweepTask, evaluate_agent

    body = json.loads(run.path(layout.OPTIMIZE_JSON).read_text())
    body = body.get("body", body)
    hints = typing.get_type_hints(SweepTask)
    kw = {k: (_tuples(v) if v is not None and "tuple" in str(hints.get(k)) else v)
          for k, v in body["config"]["task"].items() if k in hints}
    task = SweepTask(**kw)
    best = json.loads(run.path(layout.OPTIMIZE_BEST).read_text())
    coeffs = np.asarray(best.get("body", best)["coeffs"], float)
    scores = [evaluate_agent(task, coeffs, REEVAL_SEED0 + j).get("score") for j in range(n)]
    vals = np.array([np.nan if s is None else s for s in scores], float)
    write_text(run.path(REEVAL_FILE), json.dumps({
        "seeds": [REEVAL_SEED0 + j for j in range(n)], "scores": scores,
        "mean_score": None if np.all(np.isnan(vals)) else float(np.nanmean(vals))}, indent=1))


def _tuples(v: Any) -> Any:
    return tuple(_tuples(x) for x in v) if isinstance(v, list) else v


def _run_job(run, t: Task, steps) -> None:
    from surfcli import console
    from surfcli.jobs.engine import Job

    run.set_job(t.job)
    job = Job(run, t.job, t.options, steps)
    state = Job.read_state(run)
    if state is not None:
        job.adopt(state)
        job.verify()
    with console.nested():
        job.run_all()


def _run_noop(run, t: Task) -> dict[str, Any]:
    if t.options.get("sleep_s"):
        time.sleep(float(t.options["sleep_s"]))
    return {}


RUNNERS: dict[str, Callable[[Any, Task], dict[str, Any]]] = {
    "scan-rus": _run_scan, "scan-wound": _run_scan, "steps": _run_steps,
    "study-optimize": _run_study, "noop": _run_noop}


def _key_numbers(summary: dict[str, Any]) -> dict[str, Any]:
    out = {k: summary.get(k) for k in KEY_COLUMNS}
    h = summary.get("optimize_height_m")
    if isinstance(h, (list, tuple)) and len(h) == 2:
        out["optimize_height_min_m"], out["optimize_height_max_m"] = h
    return out


# -- the worker's threads -------------------------------------------------------------------

# -- the client ---------------------------------------------------------------------------------

@dataclass
class BatchOptions:
    """How ``surfcli batch`` runs its manifest. Each field's docstring is the option's help."""

    workers: int = 2
    """Worker processes of a local Dask cluster (0: every row in this process, one after
    another, without Dask)."""
    scheduler: str | None = None
    """Address of a running Dask scheduler (tcp://host:8786) to use instead of a local
    cluster; its workers must have surfcli installed and see the same files."""
    threads_per_worker: int = 1
    """Compute threads (BLAS, OpenMP, numba) of each worker; a worker runs one row at a
    time."""
    retries: int = 2
    """Times a row is submitted again after its worker died (not after the row failed by
    itself)."""
    resume: bool = False
    """Continue a batch in OUT: skip rows that succeeded with the same inputs and
    parameters, run the rest."""


def check_out(out: Path, resume: bool) -> None:
    """A new batch goes into a new or empty folder; ``--resume`` into one of its own."""
    if not out.exists():
        return
    if not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    if resume:
        if any(out.iterdir()) and not (out / BATCH_FILE).is_file():
            raise InputError(f"{out}: not a batch folder (no {BATCH_FILE})")
        return
    if any(out.iterdir()):
        raise InputError(f"{out}: not empty", hint="continue that batch with --resume, or "
                                                     "choose a new folder")


def done_rows(tasks: list[Task], out: Path) -> dict[str, dict[str, Any]]:
    """Rows whose ``batch.json`` records success with the task's checksum: id -> row."""
    done = {}
    for t in tasks:
        p = out / t.id / TASK_FILE
        try:
            d = json.loads(p.read_text())
            body = d.get("body", d)
        except (OSError, ValueError):
            continue
        r = body.get("result") or {}
        if body.get("checksum") == t.checksum and r.get("status") == "ok":
            done[t.id] = r
    return done


def run_batch(manifest: str | os.PathLike, out: str | os.PathLike,
              opts: BatchOptions) -> dict[str, Any]:
    """Run every row of ``manifest`` into ``out`` and write the results; returns the
    summary (counts and the result files). Bad manifest or ``out``: ``InputError`` with
    nothing written."""
    from surfcli import console
    from surfcli.runs.jsonio import write_json

    if opts.workers < 0 or opts.threads_per_worker < 1 or opts.retries < 0:
        raise InputError("--workers must be >= 0, --threads-per-worker >= 1, --retries >= 0")
    tasks = read_manifest(manifest)
    out = Path(out)
    check_out(out, opts.resume)
    done = done_rows(tasks, out) if opts.resume else {}
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / BATCH_FILE, BATCH_KIND, VERSION,
               {"manifest": str(Path(manifest).resolve()),
                "tasks": [{"id": t.id, "row": t.row, "job": t.job, "checksum": t.checksum}
                          for t in tasks]})
    todo = [t for t in tasks if t.id not in done]
    if done:
        console.info(f"resuming {out}: {len(done)} of {len(tasks)} rows done, "
                     f"{len(todo)} to run")
    results: dict[str, dict[str, Any]] = dict(done)
    t0 = time.perf_counter()
    if todo:
        runner = _run_serial if opts.workers == 0 and not opts.scheduler else _run_dask
        runner(todo, out, opts, results, lambda: write_results(tasks, results, out,
                                                               final=False))
    write_results(tasks, results, out)
    ok = sum(r["status"] == "ok" for r in results.values())
    return {"out": str(out), "tasks": len(tasks), "ok": ok, "failed": len(tasks) - ok,
            "skipped": len(done), "seconds": round(time.perf_counter() - t0, 2),
            "results": str(out / RESULTS_CSV), "parquet": str(out / RESULTS_PARQUET),
            "summary": str(out / SUMMARY_HTML)}


def _run_serial(todo, out, opts, results, checkpoint) -> None:
    from surfcli import console

    env = thread_env(opts.threads_per_worker, own_loops=False)
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        from threadpoolctl import threadpool_limits

        with threadpool_limits(opts.threads_per_worker), \
                console.progress("batch", len(todo)) as bar:
            failed = 0
            for i, t in enumerate(todo):
                r = run_task(t.to_dict(), str(out))
                results[t.id] = r
                failed += r["status"] != "ok"
                bar.advance()
                bar.update(description=_counts(i + 1, failed, 1 if i + 1 < len(todo) else 0))
                checkpoint()
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _counts(done: int, failed: int, running: int) -> str:
    return f"batch: {done} done ({failed} failed), {running} running"


CHECKPOINT_S = 5.0
"""results.csv is rewritten at most this often while the batch runs (and at the end)."""


def open_client(opts: BatchOptions):
    """A Dask client: to ``opts.scheduler``, or to a new ``LocalCluster`` of
    ``opts.workers`` processes (one thread each, ``thread_env`` in their environment).
    Returns ``(client, cluster or None)``."""
    import logging

    import dask
    from distributed import Client, LocalCluster

    if opts.scheduler:
        try:
            client = Client(opts.scheduler, timeout="15s")
        except (OSError, TimeoutError) as exc:
            raise InputError(f"cannot reach the Dask scheduler at {opts.scheduler} ({exc})",
                             hint="start one with 'dask scheduler' (docs/batch.md)") from None
        return client, None
    env = thread_env(opts.threads_per_worker)
    # the thread counts before the worker process starts (numpy may load BLAS while the
    # process unpickles its target); Dask sets them in this process too, which computes
    # nothing. SURFCLI_QUIET only in the worker: this process shows the batch's progress.
    # Dask's default MALLOC_TRIM_THRESHOLD_ (64 KiB) is left out: with it glibc hands every
    # freed numpy temporary back to the OS and the next one faults its pages in again; a
    # quick wound scan ran 35 % slower in a worker than in one process (5.6 s vs 4.1 s a
    # row, bench/bench_batch.py), and as fast without it.
    # surfcli.malloc's settings too: glibc reads them when the process starts (the
    # ThreadCap plugin sets them with mallopt on workers this batch did not start)
    from surfcli import malloc

    pre = {**{k: v for k, v in dask.config.get("distributed.nanny.pre-spawn-environ",
                                                 {}).items() if k != "MALLOC_TRIM_THRESHOLD_"},
           **{k: v for k, v in env.items() if k in THREAD_VARS}, **malloc.env()}
    # a worker's death is a KilledWorker at once; run_batch resubmits it up to --retries
    # times, so "retries" means the same on a local cluster as on any scheduler
    # worker-saturation 1: a worker holds only the row it runs, so a free worker never
    # waits while a busy one has a second row queued
    with dask.config.set({"distributed.scheduler.allowed-failures": 0,
                          "distributed.scheduler.worker-saturation": 1.0,
                          "distributed.nanny.pre-spawn-environ": pre}):
        import importlib.util

        dashboard = ":0" if importlib.util.find_spec("bokeh") else None
        cluster = LocalCluster(n_workers=opts.workers, threads_per_worker=1, processes=True,
                               dashboard_address=dashboard, silence_logs=logging.ERROR,
                               env=env)
        client = Client(cluster)
    return client, cluster


def _run_dask(todo, out, opts, results, checkpoint) -> None:
    from distributed import KilledWorker, wait

    from surfcli import console
    from surfcli.jobs.threadcap import ThreadCap

    client, cluster = open_client(opts)
    try:
        client.register_plugin(ThreadCap(opts.threads_per_worker), name=ThreadCap.name)
        if client.dashboard_link and cluster is not None and \
                _has_dashboard(cluster):
            console.info(f"Dask dashboard: {client.dashboard_link}")
        attempts = {t.id: 1 for t in todo}
        by_key: dict[str, Task] = {}

        def submit(t: Task):
            key = f"surfcli-{t.id}-{t.checksum[:8]}-a{attempts[t.id]}"
            by_key[key] = t
            return client.submit(run_task, t.to_dict(), str(out.resolve()), attempts[t.id],
                                 key=key, pure=False, retries=0)

        pending = {submit(t) for t in todo}
        slots = max(1, sum(client.nthreads().values()))
        failed = finished = 0
        last = time.monotonic()
        with console.progress("batch", len(todo)) as bar:
            while pending:
                try:
                    done, pending = wait(pending, timeout=1.0, return_when="FIRST_COMPLETED")
                except TimeoutError:  # none finished in the second: refresh the counts
                    done = set()
                for f in done:
                    t = by_key[f.key]
                    if f.status == "finished":
                        r = f.result()
                    else:
                        exc = f.exception()
                        if isinstance(exc, KilledWorker) and attempts[t.id] <= opts.retries:
                            attempts[t.id] += 1
                            console.warn(f"row {t.id}: its worker died; attempt "
                                         f"{attempts[t.id]} of {opts.retries + 1}")
                            pending.add(submit(t))
                            continue
                        r = {"id": t.id, "job": t.job, "status": "failed", "exit_code": 1,
                             "message": (f"lost its worker {attempts[t.id]} time(s)"
                                         if isinstance(exc, KilledWorker)
                                         else f"{type(exc).__name__}: {exc}"),
                             "seconds": None, "attempts": attempts[t.id], "worker": None}
                    results[t.id] = r
                    finished += 1
                    failed += r["status"] != "ok"
                    bar.advance()
                running = min(_running(client, {f.key for f in pending}), slots)
                bar.update(description=_counts(finished, failed, running))
                if done and time.monotonic() - last > CHECKPOINT_S:
                    checkpoint()
                    last = time.monotonic()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _has_dashboard(cluster) -> bool:
    try:
        return cluster.scheduler.http_server is not None and bool(cluster.dashboard_link)
    except AttributeError:
        return False


def _running(client, keys: set[str]) -> int:
    """How many of ``keys`` a worker is processing now (a worker runs one at a time)."""
    try:
        return sum(1 for ks in client.processing().values() for k in ks if k in keys)
    except Exception:  # noqa: BLE001 - the count is for the display only
        return 0


# -- results ----------------------------------------------------------------------------------

def results_frame(tasks: list[Task], results: dict[str, dict[str, Any]]):
    """One row per task, in manifest order; a task without a result is ``pending``."""
    import pandas as pd

    cols = list(RESULT_COLUMNS) + list(KEY_COLUMNS)
    rows = []
    for t in tasks:
        r = results.get(t.id) or {"id": t.id, "job": t.job, "status": "pending"}
        rows.append({c: r.get(c) for c in cols})
    df = pd.DataFrame(rows, columns=cols)
    df["exit_code"] = df["exit_code"].astype("Int64")
    df["attempts"] = df["attempts"].astype("Int64")
    for c in KEY_COLUMNS:
        if c != "stop_reason":
            df[c] = pd.to_numeric(df[c], errors="coerce")
    return df


def write_results(tasks: list[Task], results: dict[str, dict[str, Any]], out: Path,
                  final: bool = True) -> None:
    """``results.csv`` (and at the end ``results.parquet``, ``summary.html``), atomically."""
    from surfcli.runs.atomic import atomic_path, write_text

    df = results_frame(tasks, results)
    write_text(out / RESULTS_CSV, df.to_csv(index=False))
    if not final:
        return
    with atomic_path(out / RESULTS_PARQUET) as tmp:
        df.to_parquet(tmp, index=False)
    write_text(out / SUMMARY_HTML, summary_html(df, out))


def summary_html(df, out: Path) -> str:
    """A page with the results table and one bar chart per numeric column (by row id,
    coloured by status); plotly.js is embedded, so the page works offline."""
    import html

    from surfcli.report.html import plotly_bundle

    numeric = [c for c in ("seconds",) + KEY_COLUMNS
               if c in df and c != "stop_reason" and df[c].notna().any()]
    colours = {"ok": "#2a9d8f", "failed": "#e76f51", "pending": "#aaaaaa"}
    figs = []
    for c in numeric:
        sub = df[df[c].notna()]
        figs.append({"data": [{"type": "bar", "x": [str(i) for i in sub["id"]],
                               "y": [float(v) for v in sub[c]],
                               "marker": {"color": [colours.get(s, "#888") for s in sub["status"]]},
                               "hovertext": [f"{j} ({s})" for j, s in zip(sub["job"],
                                                                         sub["status"])]}],
                     "layout": {"title": {"text": c}, "height": 300,
                                "margin": {"l": 50, "r": 10, "t": 40, "b": 60},
                                "xaxis": {"title": {"text": "id"}, "type": "category"}}})
    ok = int((df["status"] == "ok").sum())
    head = "".join(f"<th>{html.escape(c)}</th>" for c in df.columns)
    body = "".join("<tr class='%s'>" % html.escape(str(r["status"])) + "".join(
        f"<td>{html.escape(_fmt(v))}</td>" for v in r.values) + "</tr>"
        for _, r in df.iterrows())
    divs = "".join(f"<div id='fig{i}'></div>" for i in range(len(figs)))
    js = plotly_bundle().decode("utf-8")
    return f"""<!doctype html><html><head><meta charset="utf-8">
<title>surfcli batch {html.escape(str(out))}</title>
<style>body{{font-family:sans-serif;margin:1.5em}} table{{border-collapse:collapse;font-size:13px}}
td,th{{border:1px solid #ccc;padding:2px 6px;text-align:right}} tr.failed{{background:#fde8e3}}
tr.pending{{color:#888}}</style><script>{js}</script></head><body>
<h1>surfcli batch</h1><p>{html.escape(str(out))}: {len(df)} rows, {ok} ok,
{len(df) - ok} not ok.</p><table><tr>{head}</tr>{body}</table>{divs}
<script>var figs = {json.dumps(figs)};
figs.forEach(function (f, i) {{ Plotly.newPlot("fig" + i, f.data, f.layout,
  {{displaylogo: false, responsive: true}}); }});</script></body></html>
"""


def _fmt(v: Any) -> str:
    try:
        import pandas as pd

        if v is None or (not isinstance(v, str) and pd.isna(v)):
            return ""
    except (TypeError, ValueError):
        pass
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)
