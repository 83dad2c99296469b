"""Every file of the run directory, named once (``docs/run-directory.md`` is the contract).

Paths are relative to the run directory's root and use ``/``; ``RunDir.path(rel)`` makes
them absolute. Stages write and read their files through these names only, so renaming a
file is a change in one place, and ``docs/run-directory.md`` can be checked against them.
"""

from __future__ import annotations

MANIFEST = "run.json"
"""The manifest (schema surfcli/run@1)."""
CONFIG_DIR = "config"
"""``config/<stage>.json``: the resolved configuration of each stage that ran."""
RIG = "rig/rig.json"
"""The rig of the latest capture: backend, sensor, intrinsics, robot, hand-eye (surfcli/rig@1)."""
CAPTURES = "captures"
"""``captures/<name>/``: frames and their trajectory."""
TRAJECTORY = "trajectory.json"
"""In a capture folder: planned, reported and true pose of every frame (surfcli/trajectory@1)."""
CAPTURE_RIG = "rig.json"
"""In a capture folder: the rig that recorded it (surfcli/rig@1); ``rig/rig.json`` describes
the rig of the run's latest capture."""
SCENE = "scene"
"""The phantom a ``scan --phantom`` generated (a scene folder)."""
REPORT = "report.html"
"""The report (docs/report.md)."""

# localize
LOCALIZE_JSON = "localize/localize.json"
LOCALIZE_CLUSTERS = "localize/clusters.ply"
LOCALIZE_SUBJECT = "localize/subject.ply"
LOCALIZE_FIGURE = "localize/localize.png"
LOCALIZE_TRAJECTORY = "localize/sweep.json"
"""A straight sweep between localize's start and end points (surfcli/trajectory@1), for
``capture --trajectory``."""

# optimize
OPTIMIZE_JSON = "optimize/optimize.json"
OPTIMIZE_BEST = "optimize/best.json"
OPTIMIZE_HISTORY = "optimize/history.csv"
OPTIMIZE_FIGURE = "optimize/optimize.png"
OPTIMIZE_RECONSTRUCTIONS = "optimize/reconstructions.png"

# register (one folder per capture or input set: register/<name>/)
REGISTER_DIR = "register"
COMPOSITE = "composite.ply"
COMPOSITE_SUBJECT = "subject.ply"
COMPOSITE_JSON = "composite.json"
COLORMAP_MESH = "colormap_mesh.ply"
TRANSFORMS = "transforms.json"
ALIGNED = "aligned.ply"

# score and eval (one file per result name: score/<name>.json, eval/<name>.json)
SCORE_DIR = "score"
EVAL_DIR = "eval"

# usplan
USPLAN_DIR = "usplan"
USPLAN_ROI = "usplan/roi.ply"
USPLAN_EVALUATION = "usplan/evaluation.json"
USPLAN_FIGURE = "usplan/usplan.png"
USPLAN_TRAJECTORY = "usplan/trajectory.json"
"""The probe trajectory (surfcli/usplan@1)."""
USPLAN_PROGRAM = "usplan/program.script"
USPLAN_HARDWARE_PROGRAM = "usplan/hardware_program.script"

# nbv
NBV_DIR = "nbv"
NBV_SUMMARY = "nbv/summary.json"
NBV_FINAL = "nbv/final.ply"
NBV_SURVEY = "nbv/survey.npz"
NBV_TRANSFORMS = "nbv/transforms.json"
NBV_RIG_FILE = "rig/rig_wound.json"
"""The wound rig's rig file that ``nbv`` writes when the user gives none."""
NBV_CYCLE_RECORDING = "recording.npz"
"""In ``nbv/cycle_<i>/``: the view's frame; beside it classes.npz, dplanes.json,
hypotheses.json and cycle.png."""
NBV_CYCLE_CLASSES = "classes.npz"
NBV_CYCLE_DPLANES = "dplanes.json"
NBV_CYCLE_HYPOTHESES = "hypotheses.json"
NBV_CYCLE_FIGURE = "cycle.png"


def nbv_cycle(index: int, file: str | None = None) -> str:
    """``nbv/cycle_<index>/`` or a file in it."""
    return f"{NBV_DIR}/cycle_{index}" + (f"/{file}" if file else "")

# measure (wound measurements; schema in docs/measure.md)
MEASURE_DIR = "measure"
MEASURE_JSON = "measure/measure.json"
MEASURE_RIM = "measure/rim.json"
"""The wound's rim as a closed 3D polyline (base frame, metres)."""
MEASURE_FIGURE = "measure/measure.png"
MEASURE_COMPARE_JSON = "measure/compare.json"
MEASURE_DIFFERENCE = "measure/difference.ply"
"""``--compare``: the second visit's bed coloured by its signed distance to the first's."""

# scan
SCAN_STATE = "scan/state.json"

# batch (OUT/ of ``surfcli batch``, one run directory per row below it)
BATCH_FILE = "batch.json"
"""``OUT/batch.json``: the manifest this batch runs (its path and the rows' checksums)."""
BATCH_TASK = "batch.json"
"""Each row's record in ``OUT/<id>/``: its spec, checksum, status and key numbers."""
BATCH_RESULTS_CSV = "results.csv"
BATCH_RESULTS_PARQUET = "results.parquet"
BATCH_SUMMARY_HTML = "summary.html"
BATCH_REEVAL = "optimize/reeval.json"
"""A ``study-optimize`` row: the chosen trajectory swept again on fresh noise seeds."""


def config(stage: str) -> str:
    """``config/<stage>.json``."""
    return f"{CONFIG_DIR}/{stage}.json"


def capture(name: str, file: str | None = None) -> str:
    """``captures/<name>/`` or a file in it."""
    return f"{CAPTURES}/{name}" + (f"/{file}" if file else "")


def result(stage_dir: str, name: str, ext: str = "json") -> str:
    """A named result of a stage that keeps one file per name: ``score/<name>.json``."""
    return f"{stage_dir}/{name}.{ext}"

# -- optimize: the recommendation after the gain check (rus/gain.py) --
OPTIMIZE_RECOMMENDED = "optimize/recommended.json"
"""The trajectory ``optimize`` recommends: best.json's, or the constant sweep that is as good
within the noise (``surfcli/trajectory@1``, replayable by ``capture --trajectory``)."""
