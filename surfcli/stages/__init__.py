"""The stages: each step of the pipelines as ``run(run: RunDir, config) -> StageResult``.

One module per stage. A stage reads its inputs from the run directory (or the paths its
config names), writes its outputs atomically, records itself in the manifest and returns a
``StageResult``. It never parses a command line, prints results or exits: ``cli/`` turns
options into the stage's config and prints the result; ``jobs/`` (``scan``) and batch workers
call the same functions with config objects.
"""

from __future__ import annotations

import importlib
from typing import Any

STAGES: dict[str, str] = {
    "capture": "surfcli.stages.capture",
    "localize": "surfcli.stages.localize",
    "register": "surfcli.stages.register",
    "score": "surfcli.stages.score",
    "eval": "surfcli.stages.eval",
    "optimize": "surfcli.stages.optimize",
    "usplan": "surfcli.stages.usplan",
    "plan-placement": "surfcli.stages.placement",
    "nbv": "surfcli.stages.nbv",
    "measure": "surfcli.stages.measure",
    "report": "surfcli.stages.report",
    "phantom": "surfcli.stages.phantom",
    "import": "surfcli.stages.import_",
}
"""Stage name -> module; each module has ``Config`` (a dataclass) and ``run(run, config)``."""


def stage_module(name: str) -> Any:
    """The module of stage ``name``; an unknown name lists the valid ones."""
    from surfcli.errors import InputError

    if name not in STAGES:
        raise InputError(f"unknown stage {name!r}", hint="stages: " + ", ".join(STAGES))
    return importlib.import_module(STAGES[name])


def run_stage(name: str, run: Any, config: Any) -> Any:
    """Run stage ``name`` on ``run`` (a ``RunDir``) with ``config`` (its ``Config``)."""
    return stage_module(name).run(run, config)
