"""``surfcli scan``: the resumable job engine, bad input, and kill-then-resume end to end."""

from __future__ import annotations

import csv
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from surfcli.jobs.engine import Job, Step
from surfcli.runs.atomic import write_text
from surfcli.runs.rundir import RunDir

SURFCLI = [sys.executable, "-m", "surfcli"]


def run_cli(*args, **kw):
    return subprocess.run([*SURFCLI, *map(str, args)], capture_output=True, text=True, **kw)


# -- the engine, with cheap steps --------------------------------------------------------------

def _steps(root: Path, calls: list[str], fail_at: str | None = None) -> list[Step]:
    def make(name):
        def run():
            calls.append(name)
            if name == fail_at:
                raise KeyboardInterrupt()
            write_text(root / "out" / f"{name}.txt", f"{name} of {len(calls)}\n")
        return Step(name, "python", {}, run=run, outputs_glob=f"out/{name}.txt")
    return [make(n) for n in ("a", "b", "c", "d")]


def test_engine_resumes_after_the_last_complete_step(tmp_path):
    run = RunDir(tmp_path / "r").ensure()
    calls: list[str] = []
    job = Job(run, "rus", {"seed": 1}, _steps(run.root, calls, fail_at="c"))
    with pytest.raises(KeyboardInterrupt):
        job.run_all()
    state = Job.read_state(run)
    assert state["status"] == "interrupted"
    assert [s["status"] for s in state["steps"]] == ["done", "done", "interrupted", "pending"]
    assert not (run.root / "out" / "c.txt").exists()
    # resume: a and b are not run again, c and d are
    calls2: list[str] = []
    job2 = Job(run, "rus", {"seed": 1}, _steps(run.root, calls2))
    job2.adopt(state)
    assert job2.verify() == []
    job2.run_all()
    assert calls2 == ["c", "d"]
    assert Job.read_state(run)["status"] == "complete"


def test_engine_reruns_a_step_whose_file_changed_and_everything_after(tmp_path):
    run = RunDir(tmp_path / "r").ensure()
    job = Job(run, "rus", {}, _steps(run.root, []))
    job.run_all()
    (run.root / "out" / "b.txt").write_text("edited by hand\n")
    calls: list[str] = []
    job2 = Job(run, "rus", {}, _steps(run.root, calls))
    job2.adopt(Job.read_state(run))
    assert job2.verify() == ["b", "c", "d"]
    job2.run_all()
    assert calls == ["b", "c", "d"]


def test_engine_does_not_adopt_steps_whose_arguments_changed(tmp_path):
    run = RunDir(tmp_path / "r").ensure()
    Job(run, "rus", {}, _steps(run.root, [])).run_all()
    steps = _steps(run.root, calls := [])
    steps[1].config = {"seed": 2}
    job = Job(run, "rus", {}, steps)
    job.adopt(Job.read_state(run))
    job.run_all()
    assert calls == ["b", "c", "d"]


def test_state_file_of_another_schema_is_refused(tmp_path):
    from surfcli.errors import SchemaError

    run = RunDir(tmp_path / "r").ensure()
    (run.root / "scan").mkdir()
    (run.root / "scan" / "state.json").write_text('{"schema": "surfcli/localize@1"}')
    with pytest.raises(SchemaError):
        Job.read_state(run)


# -- bad input: one line, exit 2, nothing written -----------------------------------------------

@pytest.mark.parametrize("args, needle", [
    (["--job", "rus", "--phantom", "nosuch"], "unknown phantom"),
    (["--job", "rus", "--phantom", "wound-venous"], "not a rus subject"),
    (["--job", "rus", "--scene", "/nonexistent/scene"], "scene"),
    (["--phantom", "leg"], "--job"),
    (["--job", "rus", "--rig", "hardware"], "--rig-file"),
])
def test_bad_input_exits_2_and_writes_nothing(tmp_path, args, needle):
    out = tmp_path / "r"
    p = run_cli("scan", out, *args)
    assert p.returncode == 2, p.stderr
    assert needle in p.stderr and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_run_of_another_job_is_refused_and_kept(tmp_path):
    run = RunDir(tmp_path / "r").ensure()
    run.set_job("wound")
    before = run.manifest_path.read_bytes()
    p = run_cli("scan", run.root, "--job", "rus")
    assert p.returncode == 2 and "belongs to the 'wound' job" in p.stderr
    assert run.manifest_path.read_bytes() == before


def test_resume_needs_a_scan_and_its_own_options(tmp_path):
    p = run_cli("scan", tmp_path / "none", "--resume")
    assert p.returncode == 2 and "nothing to resume" in p.stderr
    run = RunDir(tmp_path / "r").ensure()
    p = run_cli("scan", run.root, "--resume")
    assert p.returncode == 2 and "no scan to resume" in p.stderr
    job = Job(run, "rus", {"job": "rus", "phantom": "leg", "seed": 0}, _steps(run.root, []))
    job.save()
    p = run_cli("scan", run.root, "--resume", "--phantom", "wound-venous")
    assert p.returncode == 2 and "differs" in p.stderr


def test_a_foreign_folder_is_refused(tmp_path):
    (tmp_path / "f").mkdir()
    (tmp_path / "f" / "notes.txt").write_text("mine")
    p = run_cli("scan", tmp_path / "f", "--job", "rus")
    assert p.returncode == 2 and "not a surfcli run directory" in p.stderr
    assert sorted(os.listdir(tmp_path / "f")) == ["notes.txt"]


# -- kill at a moment, resume, compare with an uninterrupted run ------------------------------

TIMING_KEYS = {"seconds", "timings_s", "wall_seconds", "capture_s", "process_s", "start",
               "end", "created", "elapsed_s", "frames_per_second"}


def _normal(obj, roots):
    """JSON content with timings dropped and run paths made relative."""
    if isinstance(obj, dict):
        return {k: _normal(v, roots) for k, v in obj.items() if k not in TIMING_KEYS}
    if isinstance(obj, list):
        return [_normal(v, roots) for v in obj]
    if isinstance(obj, str):
        for r in roots:
            obj = obj.replace(str(r), "RUN")
        return obj
    return obj


def _content(path: Path, root: Path):
    if path.suffix == ".json":
        return _normal(json.loads(path.read_text()), [root.resolve(), root])
    if path.suffix == ".csv":
        rows = list(csv.DictReader(io.StringIO(path.read_text())))
        return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in rows]
    if path.suffix == ".npz":
        with np.load(path) as z:
            return {k: z[k].tobytes() for k in z.files}
    if path.suffix == ".script":
        return path.read_text().replace(str(root), "RUN")
    return path.read_bytes()


def _results(root: Path) -> dict[str, object]:
    skip = {"run.json", "report.html"}
    files = [p for p in root.rglob("*") if p.is_file() and p.name not in skip
             and not p.name.startswith(".") and p.parts[len(root.parts)] != "scan"
             and p.suffix != ".png"]  # figures carry matplotlib's build metadata
    return {str(p.relative_to(root)): _content(p, root) for p in sorted(files)}


def _wait_for_step(root: Path, step: str, proc, timeout: float = 300) -> None:
    t0 = time.time()
    while time.time() - t0 < timeout:
        assert proc.poll() is None, proc.stderr.read()
        try:
            st = json.loads((root / "scan" / "state.json").read_text())
            if any(s["name"] == step and s["status"] == "running" for s in st["steps"]):
                return
        except (OSError, ValueError):
            pass
        time.sleep(0.05)
    raise AssertionError(f"step {step} never started")


# Three quick scans each (killed, resumed, uninterrupted): 50-110 s on two cores, so they run
# with `make test-all` (SURFCLI_TESTS=all); CI keeps the engine's resume tests above.
@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("SURFCLI_TESTS") != "all",
                    reason="three quick scans: SURFCLI_TESTS=all (make test-all)")
@pytest.mark.parametrize("sig, step, delay", [(signal.SIGTERM, "optimize", 4.0),
                                              (signal.SIGINT, "sweep", 0.3)])
def test_killed_scan_resumes_to_the_same_results(tmp_path_factory, sig, step, delay):
    ref = _reference_run(tmp_path_factory)
    root = tmp_path_factory.mktemp("killed") / "run"
    proc = subprocess.Popen([*SURFCLI, "scan", str(root), *SCAN_ARGS],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for_step(root, step, proc)
    time.sleep(delay)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == (143 if sig == signal.SIGTERM else 130), err
    assert "--resume" in err and "Traceback" not in err
    # consistent: the manifest reads, every recorded output of a finished command is intact
    run = RunDir(root)
    man = run.read_manifest()
    from surfcli.runs.rundir import sha256_file
    for rec in man["commands"]:
        if rec["exit_status"] == 0:
            for o in rec["outputs"]:
                p = root / o["path"]
                if (root / o["path"]).exists() and o["path"] not in ("rig/rig.json",) \
                        and not o["path"].startswith("config/"):
                    assert sha256_file(p) == o["sha256"] or _rewritten_later(man, rec, o)
    state = Job.read_state(run)
    assert state["status"] == "interrupted"
    names = [s["name"] for s in state["steps"]]
    stopped = [s["name"] for s in state["steps"] if s["status"] == "interrupted"]
    assert len(stopped) == 1 and names.index(stopped[0]) >= names.index(step)
    assert all(s["status"] == "done" for s in state["steps"][:names.index(stopped[0])])
    done_before = [s["name"] for s in state["steps"] if s["status"] == "done"]
    p = run_cli("scan", root, "--resume", "--json")
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout)
    assert summary["status"] == "complete"
    # steps that were complete were not run again: one successful record each
    ran = [r["command"] for r in RunDir(root).read_manifest()["commands"]
           if r["exit_status"] == 0]
    assert ran.count("localize") == 1
    assert "optimize" in done_before or ran.count("optimize") == 1
    assert _results(root) == ref


def _rewritten_later(man, rec, o):
    later = man["commands"][man["commands"].index(rec) + 1:]
    return any(x["path"] == o["path"] for r in later for x in r["outputs"])


_REF: dict[str, object] = {}
# the quick job with a coarser sweep (6 cm between poses) keeps the three scans of these
# tests to about two minutes
SCAN_ARGS = ["--job", "rus", "--quick", "--no-report", "--seed", "3", "--step", "0.06"]


def _reference_run(tmp_path_factory):
    if not _REF:
        root = tmp_path_factory.mktemp("reference") / "run"
        p = run_cli("scan", root, *SCAN_ARGS)
        assert p.returncode == 0, p.stderr
        _REF.update(_results(root))
        assert "usplan/trajectory.json" in _REF and "optimize/best.json" in _REF
    return _REF


def test_resume_with_its_scene_gone_exits_2_and_keeps_the_run(tmp_path):
    from surfcli.rig.sim.primitives import plane_scene
    from surfcli.rig.sim.scene import save_scene

    save_scene(plane_scene(), tmp_path / "scene")
    run = RunDir(tmp_path / "r").ensure()
    Job(run, "rus", {"job": "rus", "scene": str(tmp_path / "scene"), "seed": 0},
        _steps(run.root, [])).save()
    before = {p: p.read_bytes() for p in run.root.rglob("*") if p.is_file()}
    import shutil

    shutil.rmtree(tmp_path / "scene")
    p = run_cli("scan", run.root, "--resume")
    assert p.returncode == 2 and "scene" in p.stderr and "Traceback" not in p.stderr
    assert {p: p.read_bytes() for p in run.root.rglob("*") if p.is_file()} == before


def test_without_a_report_no_stage_draws_a_picture(tmp_path):
    """The stages' figures are for the report: a scan without one (a batch row,
    ``--no-report``) draws none, and every stage that can draw is told so."""
    import dataclasses

    from surfcli.jobs.plans import ScanOptions, build_steps
    from surfcli.stages import stage_module

    for job in ("rus", "wound"):
        for report in (True, False):
            steps = build_steps(ScanOptions(job=job, phantom=None, report=report))
            for s in steps:
                cfg = stage_module(s.stage).Config
                names = {f.name for f in dataclasses.fields(cfg)}
                key = "preview" if s.stage == "phantom" else "figure"
                if key in names:
                    assert s.config.get(key, True) is report, (job, s.name)
    p = run_cli("scan", tmp_path / "w", "--job", "wound", "--quick", "--no-report",
                "--max-views", "1", "--seed", "1")
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "w" / "eval" / "wound.json").is_file()
    assert not list((tmp_path / "w").rglob("*.png"))
