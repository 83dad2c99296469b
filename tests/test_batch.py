"""``surfcli batch`` on a real Dask LocalCluster of 2 worker processes: cheap rows (noop, a
capture -> localize -> score on a primitive cylinder), a bad scene that fails alone, a
worker killed mid-row, a batch killed and resumed, and bad manifests refused up front."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from surfcli.errors import InputError
from surfcli.jobs import batch as B

REPO = Path(__file__).resolve().parents[1]
SURFCLI = [sys.executable, "-m", "surfcli"]
ENV = {**os.environ, "PYTHONPATH": str(REPO)}

# one real row: a frame of a 5.5 cm cylinder, localize, the evaluation score (Eq. 2-5)
STEPS_ROW = {"job": "steps", "steps": "capture;localize;score", "capture.pose": "0,0,0.5",
             "capture.name": "top", "capture.capture.seed": "3", "localize.capture": "top",
             "score.capture": "top"}


def _write(path: Path, rows: list[dict]) -> Path:
    cols = list(dict.fromkeys(k for r in rows for k in r))
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, cols)
        w.writeheader()
        w.writerows(rows)
    return path


def _results(out: Path) -> list[dict]:
    return list(csv.DictReader((out / B.RESULTS_CSV).open()))


def _what(rows: list[dict]) -> list[dict]:
    """The results without how they ran (timings, attempts, worker address)."""
    return [{k: v for k, v in r.items() if k not in B.TIMING_COLUMNS} for r in rows]


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("scenes")
    subprocess.run([*SURFCLI, "sim", "scene", "cylinder", "--out", root / "cyl"], env=ENV,
                   check=True, capture_output=True)
    (root / "bad").mkdir()
    (root / "bad" / "scene.json").write_text("{not json")
    return root


def _cheap_rows(scenes: Path) -> list[dict]:
    return [{"id": "n1", "job": "noop"}, {"id": "n2", "job": "noop", "sleep_s": "0.2"},
            {"id": "cyl", **STEPS_ROW, "capture.scene": str(scenes / "cyl")},
            {"id": "n3", "job": "noop"},
            {"id": "badscene", "job": "scan-rus", "scene": str(scenes / "bad"), "quick": "true",
             "step": "0.08"},
            {"id": "n4", "job": "noop"}]


@pytest.fixture(scope="module")
def reference(scenes, tmp_path_factory):
    """The cheap rows run one after another in this process (``--workers 0``)."""
    root = tmp_path_factory.mktemp("ref")
    m = _write(root / "m.csv", _cheap_rows(scenes))
    summary = B.run_batch(m, root / "out", B.BatchOptions(workers=0))
    return summary, _results(root / "out")


def test_rows_on_two_workers_equal_the_serial_run_and_a_bad_scene_fails_alone(
        scenes, reference, tmp_path, cli):
    m = _write(tmp_path / "m.csv", _cheap_rows(scenes))
    r = cli("batch", m, "--out", tmp_path / "out", "--workers", "2", "--json")
    assert r.code == 1, r  # one row failed
    summary = json.loads(r.out)
    assert (summary["tasks"], summary["ok"], summary["failed"]) == (6, 5, 1)
    rows = _results(tmp_path / "out")
    assert [x["id"] for x in rows] == ["n1", "n2", "cyl", "n3", "badscene", "n4"]
    by = {x["id"]: x for x in rows}
    assert by["badscene"]["status"] == "failed" and by["badscene"]["exit_code"] == "2"
    assert "scene.json" in by["badscene"]["message"]
    assert all(by[i]["status"] == "ok" and by[i]["exit_code"] == "0" for i in by
               if i != "badscene")
    assert 0 < float(by["cyl"]["score"]) <= 1
    assert len({x["worker"] for x in rows}) == 2  # both workers took rows
    # the same numbers as the rows run one after another in one process
    assert _what(rows) == _what(reference[1])
    # parquet holds the same table; each row's batch.json says how it ended
    import pandas as pd

    pq = pd.read_parquet(tmp_path / "out" / B.RESULTS_PARQUET)
    assert list(pq["id"]) == [x["id"] for x in rows]
    assert pq.loc[pq["id"] == "cyl", "score"].item() == pytest.approx(float(by["cyl"]["score"]))
    rec = json.loads((tmp_path / "out" / "cyl" / B.TASK_FILE).read_text())
    assert rec["result"]["status"] == "ok" and rec["schema"].startswith("surfcli/batch-task")
    html = (tmp_path / "out" / B.SUMMARY_HTML).read_text()
    assert "badscene" in html and "Plotly.newPlot" in html


def _wait(pred, timeout: float, what: str):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        v = pred()
        if v:
            return v
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def _task_record(out: Path, rid: str) -> dict | None:
    try:
        return json.loads((out / rid / B.TASK_FILE).read_text())
    except (OSError, ValueError, KeyError):
        return None


def test_a_worker_killed_mid_row_loses_no_result(tmp_path):
    rows = [{"id": "long", "job": "noop", "sleep_s": "4"},
            {"id": "a", "job": "noop"}, {"id": "b", "job": "noop", "sleep_s": "0.5"}]
    m = _write(tmp_path / "m.csv", rows)
    out = tmp_path / "out"
    proc = subprocess.Popen([*SURFCLI, "batch", m, "--out", out, "--workers", "2",
                             "--retries", "1", "--json"], env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    rec = _wait(lambda: (r := _task_record(out, "long")) and r["result"]["status"] == "running"
                and r, 60, "row 'long' to start")
    os.kill(rec["pid"], signal.SIGKILL)  # the worker process running it
    stdout, stderr = proc.communicate(timeout=90)
    assert proc.returncode == 0, stderr[-2000:]
    res = {x["id"]: x for x in _results(out)}
    assert set(res) == {"long", "a", "b"} and all(x["status"] == "ok" for x in res.values())
    assert res["long"]["attempts"] == "2"
    assert "worker died" in stderr


def test_resume_after_the_batch_is_killed_gives_the_uninterrupted_results(
        scenes, reference, tmp_path):
    rows = _cheap_rows(scenes)
    rows[1]["sleep_s"] = "0.2"
    m = _write(tmp_path / "m.csv", rows)
    out = tmp_path / "out"
    proc = subprocess.Popen([*SURFCLI, "batch", m, "--out", out, "--workers", "2"], env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    _wait(lambda: any((r := _task_record(out, x["id"])) and r["result"]["status"] == "ok"
                      for x in rows), 60, "a row to finish")
    os.killpg(proc.pid, signal.SIGKILL)  # the batch, its cluster and its workers
    proc.wait(timeout=30)
    done_before = set(B.done_rows(B.read_manifest(m), out))
    assert 1 <= len(done_before) < len(rows)
    summary = B.run_batch(m, out, B.BatchOptions(workers=0, resume=True))
    assert summary["skipped"] == len(done_before)
    assert _what(_results(out)) == _what(reference[1])
    # resuming a finished batch runs nothing
    again = B.run_batch(m, out, B.BatchOptions(workers=0, resume=True))
    assert again["skipped"] == len(rows) - 1  # every row but the failed one


@pytest.mark.parametrize("rows, words", [
    ([{"job": "noop"}, {"job": "noop", "colour": "red"}], ["row 2", "unknown column 'colour'"]),
    ([{"job": "noop"}, {"job": "scan-rus", "phantom": "leg"}, {"job": "scna-rus"}],
     ["row 3", "unknown job 'scna-rus'"]),
    ([{"job": "scan-rus", "optimize.optimizer": "simplex"}], ["row 1", "simplex"]),
    ([{"job": "scan-rus", "optimize.epochs": "3"}], ["row 1", "no setting 'epochs'"]),
    ([{"job": "scan-wound", "phantom": "leg"}], ["row 1", "not a wound subject"]),
    ([{"job": "scan-rus", "seed": "one"}], ["row 1", "'seed'", "'one'"]),
    ([{"job": "noop"}, {"job": "scan-rus", "scene": "/nonexistent/scene"}],
     ["row 2", "/nonexistent/scene not found"]),
    ([{"id": "x", "job": "noop"}, {"id": "x", "job": "noop"}], ["row 2", "repeats row 1"]),
    ([{"job": "steps", "steps": "capture;warp"}], ["row 1", "unknown stage 'warp'"]),
    ([{"job": "scan-rus", "optimize.workers": "4"}], ["row 1", "workers"]),
    ([{"job": "noop", "side": "left"}], ["row 1", "'side' does not apply to job noop"]),
])
def test_bad_manifests_are_refused_naming_the_row(rows, words, tmp_path):
    m = _write(tmp_path / "m.csv", rows)
    with pytest.raises(InputError) as e:
        B.read_manifest(m)
    for w in words:
        assert w in str(e.value), str(e.value)


def test_a_bad_manifest_exits_2_and_writes_nothing(tmp_path, cli):
    m = _write(tmp_path / "m.csv", [{"job": "noop"}, {"job": "noop", "sleep_s": "soon"}])
    r = cli("batch", m, "--out", tmp_path / "out", "--workers", "0")
    assert r.code == 2 and "row 2" in r.err, r
    assert not (tmp_path / "out").exists()
    r = cli("batch", tmp_path / "missing.csv", "--out", tmp_path / "out")
    assert r.code == 2 and "not found" in r.err
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "keep.txt").write_text("x")
    m = _write(tmp_path / "ok.csv", [{"job": "noop"}])
    r = cli("batch", m, "--out", tmp_path / "out", "--workers", "0")
    assert r.code == 2 and "not empty" in r.err
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["keep.txt"]


def test_overrides_reach_the_stage_config():
    t = B.Task(id="1", row=1, job="scan-rus", options=B._scan_options("scan-rus", {}),
               overrides={"optimize": {"optimize": {"optimizer": "bo"}}})
    steps = {s.name: s for s in B._final_steps(t, Path("/r"))}
    cfg = steps["optimize"].build(Path("/r"))
    assert cfg.optimize.optimizer == "bo" and cfg.optimize.workers == 1
    assert cfg.optimize.seed == 0  # the scan's own settings stay
    # a cell of each kind becomes its field's type
    assert B._parse(tuple[float, ...] | None, "0,0,0.5", "c") == (0.0, 0.0, 0.5)
    assert B._parse(bool, "yes", "c") is True and B._parse(int | None, "none", "c") is None
