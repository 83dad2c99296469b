"""The step lists of ``surfcli scan``: the RUS job and the wound job.

RUS (RUS paper §III, Fig. 2): one frame from the highest pose → ``localize`` → ``optimize``
(CEM, §III-G) → the final sweep along the best trajectory → ``register`` (the composite) →
``score`` (Eq. 2–5) → ``eval`` (accuracy against the phantom's ground truth) → ``usplan``
(§III-H) → ``report``. Wound (Filko et al.): ``nbv`` → ``eval`` (the wound model against
the phantom, after ICP) → ``report``. A phantom, when asked
for, is written into ``RUN_DIR/scene`` first, so the run holds everything it used.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from surfcli.jobs.engine import Step

JOBS = ("rus", "wound")
DEFAULT_PHANTOM = {"rus": "leg", "wound": "wound-venous"}

# The top frame: the camera 0.55 m above the table centre, looking down (RUS §III-C: "the
# highest pose"; the d435i's 87 x 58 degree view then covers 1.0 x 0.6 m of the table).
TOP_POSE = "0,0,0.55"

# CEM settings: the paper's (§III-G: 10 agents, 3 best, 7 epochs) and a demonstration setting.
CEM_PAPER = {"epochs": 7, "agents": 10, "best": 3}
CEM_QUICK = {"epochs": 2, "agents": 4, "best": 2}


@dataclass
class ScanOptions:
    """Everything that decides a scan's results; saved in ``scan/state.json`` and reused by
    ``--resume``."""

    job: str
    seed: int = 0
    scene: str | None = None
    """A scene folder to scan, or None to generate ``phantom`` into RUN_DIR/scene."""
    phantom: str | None = None
    quick: bool = False
    side: str = "left"
    step_m: float = 0.04
    """Spacing of the sweep poses along the path, m (the paper does not give it)."""
    max_views: int | None = None
    rig: str = "sim"
    rig_file: str | None = None
    execute: bool = False
    report: bool = True

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ScanOptions":
        fields = cls.__dataclass_fields__
        return cls(**{k: v for k, v in d.items() if k in fields})


RUN = "{run}"
"""Stands for the run directory in a step's arguments (substituted when the step runs), so a
saved scan still resumes after its folder was moved."""


def scene_dir(opts: ScanOptions) -> str:
    return str(Path(opts.scene).resolve()) if opts.scene else f"{RUN}/scene"


def _rig_args(opts: ScanOptions) -> list[str]:
    args = ["--rig", opts.rig] if opts.rig != "sim" else []
    if opts.rig_file:
        args += ["--rig-file", opts.rig_file]
    if opts.execute:
        args += ["--execute"]
    return args


def build_steps(opts: ScanOptions) -> list[Step]:
    """The steps of ``opts.job``; ``{run}`` in their arguments stands for the run directory."""
    R, seed = RUN, str(opts.seed)
    hw = opts.rig == "hardware"
    S = scene_dir(opts)
    # on hardware there is no scene: captures come from the arm and camera of the rig file,
    # and nothing is evaluated against ground truth
    scene = [] if hw else ["--scene", S]
    steps: list[Step] = []
    if not opts.scene and not hw:
        steps.append(Step("phantom", "sim", ["phantom", opts.phantom or DEFAULT_PHANTOM[opts.job],
                                             "--seed", seed, "--out", S],
                          title=f"phantom {opts.phantom or DEFAULT_PHANTOM[opts.job]}",
                          outputs_glob="scene/**/*"))
    if opts.job == "rus":
        cem = CEM_QUICK if opts.quick else CEM_PAPER
        step = f"{opts.step_m:g}"
        steps += [
            Step("top", "capture", [R, *scene, "--pose", TOP_POSE, "--seed", seed,
                                    "--name", "top", "--overwrite", *_rig_args(opts)],
                 title="top frame"),
            Step("localize", "localize", [R, "--capture", "top", "--seed", seed],
                 title="localize the legs"),
            Step("optimize", "optimize", [R, *scene, *_rig_args(opts), "--seed", seed,
                                          "--epochs", str(cem["epochs"]),
                                          "--agents", str(cem["agents"]),
                                          "--best", str(cem["best"]), "--step", step],
                 title=f"optimise the sweep (CEM {cem['epochs']}x{cem['agents']})"),
            Step("sweep", "capture", [R, *scene, "--trajectory",
                                      f"{RUN}/optimize/best.json", "--seed", seed,
                                      "--name", "final", "--overwrite", *_rig_args(opts),
                                      # the arm keeps its clearance from the localized legs
                                      *(["--surface", f"{RUN}/localize/subject.ply"] if hw
                                        else [])],
                 title="final sweep"),
            Step("register", "register", [R, "--capture", "final", "--method", "stitch",
                                          "--seed", seed], title="composite"),
            Step("score", "score", [R, "--capture", "final", "--seed", seed],
                 title="evaluation score"),
        ]
        if not hw:
            steps.append(Step("eval", "eval", [R, "--scene", S, "--capture", "final", "--seed",
                                               seed], title="accuracy (ground truth)"))
        steps.append(Step("usplan", "usplan", [R, "--side", opts.side, *scene, *_rig_args(opts)],
                          title=f"probe plan ({opts.side} leg)"))
    else:
        views = opts.max_views or (2 if opts.quick else 8)
        steps.append(Step("nbv", "nbv", [R, *scene, *_rig_args(opts), "--seed", seed,
                                         "--max-views", str(views)],
                          title=f"next-best-view (<= {views} views)"))
        if not hw:
            steps.append(Step("eval", "eval", [R, "--scene", S, "--input",
                                               f"{RUN}/nbv/final.ply", "--icp",
                                               "--name", "wound", "--seed", seed],
                              title="accuracy (ground truth)"))
    if opts.report:
        steps.append(Step("report", "report", [R], title="report.html"))
    return steps
