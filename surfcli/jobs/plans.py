"""The step lists of ``surfcli scan``: the RUS job and the wound job.

RUS (RUS paper §III, Fig. 2): one frame from the highest pose → ``localize`` → ``optimize``
(CEM, §III-G) → the final sweep along the best trajectory → ``register`` (the composite) →
``score`` (Eq. 2–5) → ``eval`` (accuracy against the phantom's ground truth) → ``usplan``
(§III-H) → ``report``. Wound (Filko et al.): ``nbv`` → ``eval`` (the wound model against
the phantom, after ICP) → ``report``. Each step is a stage (``surfcli.stages``) with the
config its subcommand would build from the same options. A phantom, when asked
for, is written into ``RUN_DIR/scene`` first, so the run holds everything it used.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from surfcli.jobs.engine import RUN, Step
from surfcli.runs import layout
from surfcli.stages.placement import PLACEMENT_RIG

JOBS = ("rus", "wound")
DEFAULT_PHANTOM = {"rus": "leg", "wound": "wound-venous"}

# The top frame: the camera 0.55 m above the table centre, looking down (RUS §III-C: "the
# highest pose"; the d435i's 87 x 58 degree view then covers 1.0 x 0.6 m of the table).
TOP_POSE = (0.0, 0.0, 0.55)

# CEM settings: the paper's (§III-G: 10 agents, 3 best, 7 epochs) and a demonstration setting.
CEM_PAPER = {"epochs": 7, "agents": 10, "best": 3}
CEM_QUICK = {"epochs": 2, "agents": 4, "best": 2}
# The quick scan does not measure the gain over a constant: with 2 re-sweeps (the most a
# demonstration affords) a t interval on 1 degree of freedom is about +-0.3 wide and always
# "recommends" the constant, at +60 % of the step's sweeps. Its report says "not measured".
GAIN_QUICK = {"resweeps": 0}


@dataclass
class ScanOptions:
    """Everything that decides a scan's results; saved in ``scan/state.json`` and reused by
    ``--resume``. Each field's docstring is the ``surfcli scan`` option's help."""

    job: str
    """rus (the RUS paper's pipeline) or wound (Filko et al.'s wound recording)."""
    seed: int = 0
    """Seed of every step (phantom, sensor noise, CEM, RANSAC); in run.json."""
    scene: str | None = None
    """A scene folder to scan (surfcli sim scene / sim phantom), or none to generate the
    phantom into RUN_DIR/scene."""
    phantom: str | None = None
    """Generate this phantom into RUN_DIR/scene and scan it (default: leg for rus,
    wound-venous for wound; see surfcli sim phantom --help)."""
    quick: bool = False
    """Demonstration settings: CEM 2 epochs x 4 agents instead of the paper's 7 x 10 (rus);
    at most 2 views (wound)."""
    side: str = "left"
    """rus: the leg whose femoral vessels the probe plan covers."""
    step_m: float = 0.04
    """rus: spacing of the sweep's poses along the legs, m (the paper does not give it)."""
    max_views: int | None = None
    """wound: the most views nbv may record (default 8; 2 with --quick)."""
    rig: str = "sim"
    """sim: the simulated rig over the scene or phantom; hardware: the arm and camera of the
    rig file."""
    rig_file: str | None = None
    """Rig file (robot placement, hand-eye, envelope; required with the hardware rig)."""
    execute: bool = False
    """hardware: really move the arm (default: a dry run that plans and checks)."""
    report: bool = True
    """Write report.html at the end."""
    robot: str = "ur3e"
    """rus: the arm whose reach the sweep is planned for (ur3e, ur5e, ur10e), or free (a
    free-flying mount: no reach limit, no placement step)."""
    sweep_extent: str = "auto"
    """rus: what the sweep covers: auto (the whole subject when reachable, else the clinical
    region from the inguinal fold to mid-thigh, in segments if needed), subject or region."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ScanOptions":
        fields = cls.__dataclass_fields__
        return cls(**{k: v for k, v in d.items() if k in fields})


def scene_dir(opts: ScanOptions) -> str:
    return str(Path(opts.scene).resolve()) if opts.scene else f"{RUN}/{layout.SCENE}"


def _rig(opts: ScanOptions) -> dict[str, Any]:
    """The rig fields of the optimize, usplan and nbv stage configs (capture's own config
    holds ``execute``)."""
    return {"rig_file": opts.rig_file, "execute": opts.execute}


def build_steps(opts: ScanOptions) -> list[Step]:
    """The steps of ``opts.job``: each a stage and its config (the fields of the stage's
    ``Config`` as plain values; ``{run}`` stands for the run directory)."""
    seed = opts.seed
    hw = opts.rig == "hardware"
    S = scene_dir(opts)
    # on hardware there is no scene: captures come from the arm and camera of the rig file,
    # and nothing is evaluated against ground truth
    scene = None if hw else S
    phantom = opts.phantom or DEFAULT_PHANTOM[opts.job]
    # the stages' pictures are for the report: without one (a batch row, --no-report) none
    # is drawn (3 s of matplotlib in a 30 s quick RUS scan)
    fig = {} if opts.report else {"figure": False}
    steps: list[Step] = []
    if not opts.scene and not hw:
        steps.append(Step("phantom", "phantom", {"kind": phantom, "seed": seed, "out": S,
                                                 "preview": opts.report},
                          title=f"phantom {phantom}", outputs_glob=f"{layout.SCENE}/**/*"))
    capture = {"rig": opts.rig, "seed": seed, "execute": opts.execute}
    if opts.job == "rus":
        cem = CEM_QUICK if opts.quick else CEM_PAPER
        steps += [
            Step("top", "capture", {"scene": scene, "pose": TOP_POSE, "name": "top",
                                    "overwrite": True, "rig_file": opts.rig_file, "capture": capture},
                 title="top frame"),
            Step("localize", "localize", {"capture": "top", "localize": {"seed": seed}, **fig},
                 title="localize the legs"),
        ]
        free = opts.robot == "free"
        if not free:
            # where the base must stand for the region to be reachable (exit 1 if nowhere);
            # in simulation its rig file places the arm for optimize's and usplan's checks,
            # on hardware the rig file's base is where the arm stands: the step only says
            # whether it must be moved (rig/hardware/session.py prints it before a move)
            steps.append(Step("placement", "plan-placement", {
                "robot": opts.robot, "scene": scene, "rig_file": opts.rig_file,
                "region": {"side": opts.side}, "step_m": opts.step_m},
                title=f"robot placement ({opts.robot})"))
        placed = f"{RUN}/{PLACEMENT_RIG}" if not (hw or free) else opts.rig_file
        steps += [
            Step("optimize", "optimize", {
                "rig": opts.rig, "scene": scene, **_rig(opts), "rig_file": placed,
                "extent": opts.sweep_extent, "region": {"side": opts.side},
                "optimize": {"seed": seed, "step_m": opts.step_m, "robot": opts.robot,
                             "cem": {"n_epochs": cem["epochs"], "n_agents": cem["agents"],
                                     "n_best": cem["best"]},
                             # the gain check's re-sweeps (rus/gain.py); quick: none
                             **({"gain": GAIN_QUICK} if opts.quick else {})}, **fig},
                 title=f"optimise the sweep (CEM {cem['epochs']}x{cem['agents']})"),
            Step("sweep", "capture", {
                "scene": scene, "trajectory": f"{RUN}/{layout.OPTIMIZE_BEST}", "name": "final",
                "overwrite": True, "rig_file": opts.rig_file, "capture": capture,
                # the arm keeps its clearance from the localized legs
                "surface": f"{RUN}/{layout.LOCALIZE_SUBJECT}" if hw else None},
                 title="final sweep"),
            Step("register", "register", {"capture": "final", "method": "stitch",
                                          "align": {"pairwise": {"seed": seed}}},
                 title="composite"),
            Step("score", "score", {"capture": "final", "score": {"seed": seed}, **fig},
                 title="evaluation score"),
        ]
        if not hw:
            steps.append(Step("eval", "eval", {"scene": S, "capture": "final",
                                               "eval": {"seed": seed}, **fig},
                              title="accuracy (ground truth)"))
        steps.append(Step("usplan", "usplan", {"scene": scene, "rig": opts.rig, **_rig(opts),
                                               "placement": None if (hw or free) else
                                               f"{RUN}/{PLACEMENT_RIG}",
                                               # the probe is planned for the scan's arm
                                               # (a free mount's: the default UR3e)
                                               "usplan": {"side": opts.side,
                                                          **({} if free or hw else
                                                             {"robot": opts.robot})}, **fig},
                          title=f"probe plan ({opts.side} leg)"))
    else:
        views = opts.max_views or (2 if opts.quick else 8)
        steps.append(Step("nbv", "nbv", {"rig": opts.rig, "scene": scene, **_rig(opts),
                                         "nbv": {"seed": seed, "max_views": views}, **fig},
                          title=f"next-best-view (<= {views} views)"))
        if not hw:
            steps.append(Step("eval", "eval", {"scene": S, "input": f"{RUN}/{layout.NBV_FINAL}",
                                               "name": "wound",
                                               "eval": {"icp": True, "seed": seed}, **fig},
                              title="accuracy (ground truth)"))
    if opts.report:
        steps.append(Step("report", "report", {}, title="report.html"))
    return steps
