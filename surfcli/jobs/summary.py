"""What a finished (or stopped) scan tells its user: the steps, and the key numbers."""

from __future__ import annotations

import json
from typing import Any

from surfcli.runs.rundir import RunDir


def _read(path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def key_results(run: RunDir, job: str) -> dict[str, Any]:
    """The numbers a clinician-tech looks for, read back from the steps' files."""
    r: dict[str, Any] = {}
    root = run.root
    if job == "rus":
        if (d := _read(root / "localize" / "localize.json")):
            r["sweep_length_m"] = d.get("sweep_length_m")
        if (d := _read(root / "placement" / "placement.json")):
            # where the arm's base stands (or must be put) for the region to be reachable
            r["placement"] = d.get("status")
            if d.get("proposal"):
                r["robot_base_xy_m"] = d["proposal"].get("base_xy")
        if (d := _read(root / "optimize" / "optimize.json")):
            if d.get("sweep_extent"):
                e = d["sweep_extent"]
                r["sweep_extent"] = f"{e.get('extent')}, {e.get('length_m')} m, " \
                                    f"{e.get('segments')} segment(s)"
            best = d.get("best") or {}
            r["optimize_best_score"] = best.get("score")
            r["optimize_sweeps"] = d.get("sweeps")
            r["optimize_height_m"] = [best.get("height_min_m"), best.get("height_max_m")]
        if (d := _read(root / "score" / "final.json")):
            r["score"] = d.get("score")
        if (d := _read(root / "eval" / "final.json")):
            r["accuracy_mean_mm"] = None if d.get("accuracy_mean_m") is None else \
                1e3 * d["accuracy_mean_m"]
            r["fscore"] = d.get("fscore")
        if (d := _read(root / "usplan" / "trajectory.json")):
            s = d.get("summary") or {}
            r["probe_poses"] = s.get("poses")
            r["probe_reachable"] = s.get("reachable")
            r["probe_path_m"] = s.get("path_length_m")
            r["vessel_coverage"] = (d.get("evaluation") or {}).get("vessel_coverage")
    else:
        if (d := _read(root / "nbv" / "summary.json")):
            r["views"] = d.get("views")
            r["stop_reason"] = d.get("stop_reason")
            r["recording_path_m"] = d.get("path_length_m")
        if (d := _read(root / "eval" / "wound.json")):
            r["accuracy_mean_mm"] = None if d.get("accuracy_mean_m") is None else \
                1e3 * d["accuracy_mean_m"]
            r["fscore"] = d.get("fscore")
    return r


def job_summary(run: RunDir, opts, job) -> dict[str, Any]:
    steps = [{"name": s.name, "title": s.title, "stage": s.stage,
              "status": job.states[s.name].status, "seconds": job.states[s.name].seconds}
             for s in job.steps]
    report = run.root / "report.html"
    return {"run": str(run.root), "job": opts.job, "status": job.status, "seed": opts.seed,
            "quick": opts.quick, "steps": steps, "summary": key_results(run, opts.job),
            "report": str(report) if report.exists() else None,
            "seconds": round(sum(s["seconds"] or 0.0 for s in steps), 1)}


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list):
        return " - ".join(_fmt(x) for x in v)
    return "-" if v is None else str(v)


def print_summary(summary: dict[str, Any]) -> None:
    """The final table on stderr: one row per step, then the key numbers."""
    from rich.table import Table

    from surfcli import console

    if console._quiet():
        return
    t = Table(title=f"scan {summary['job']} -> {summary['run']}  ({summary['status']})",
              title_justify="left")
    for col in ("step", "what", "status", "seconds"):
        t.add_column(col)
    for s in summary["steps"]:
        t.add_row(s["name"], s["title"], s["status"], _fmt(s["seconds"]))
    console.err.print(t)
    rows = [(k, _fmt(v)) for k, v in summary["summary"].items()]
    if summary.get("report"):
        rows.append(("report", summary["report"]))
    console.table("results", rows)
