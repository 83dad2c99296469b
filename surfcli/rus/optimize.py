"""Closed-loop optimisation of the RGB-D sweep (RUS §III-G, §IV-B).

Each agent is one sweep: plan the Eq. 6 poses between ``localize``'s start and end points
(``sweep_trajectory.plan_sweep``) → check every pose on the robot model
(``robot.reachability.check_poses``) → capture (simulated rig, or replay of a recorded height
lattice; both rigs from ``rig.registry``) → composite (``registration.composite.compose_frames``:
2 mm voxel fusion of the frames) → subject cluster (``localize_cloud`` on the composite with
the run's localize settings, RUS §III-E) → Eq. 5
(``evaluation_score.score_cloud``). The optimiser (CEM, the paper's; BO; or a constant-height
grid) proposes the coefficients a0..a4.

Agents are independent; in simulation they run in a process pool. Each agent's rig is seeded
by ``SeedSequence([seed, round, agent])`` and the optimisers draw from ``(seed, round)``, so the
history does not depend on scheduling or on the number of workers. On the hardware rig
(``HardwareSweeps``) there is one arm: the agents run one after another in the
calling process, each sweep checked against the rig file's safety envelope, recorded into
``captures/optimize_r{round}_a{agent}/`` and processed by the same ``score_frames``.

Robot time of a sweep: path length / ``speed_m_s`` plus
``frames × (settle_s + capture_s)``. The paper reports 2.5 min per epoch of 10 sweeps.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from surfcli.errors import InputError, NoAnswerError, SafetyError, UnreachableError
from surfcli.geometry.hull import in_hull_xy
from surfcli.rus.cem import CEM, CEMConfig
from surfcli.rus.gain import GainConfig, Sweep
from surfcli.rus.localize import LocalizeConfig
from surfcli.rus.optimizer_bo import BayesOpt, BOConfig, ConstantGrid
from surfcli.rus.sweep_segments import plan_task_sweep
from surfcli.rus.optimizer_replay import ReplayConfig, ReplayOpt, lattice_init
from surfcli.rus.twin import TwinConfig, TwinOpt
from surfcli.rus.sweep_trajectory import PAPER_HEIGHT_RANGE_M, SweepPlan, plan_sweep

OPTIMIZERS = ("cem", "bo", "constant", "replay", "twin")
NOT_RUN = ("unreachable", "refused")
"""Statuses of agents that were never swept: unreachable on the robot model, refused by the
hardware rig's safety envelope."""
PAPER_SPAN_M = PAPER_HEIGHT_RANGE_M[1] - PAPER_HEIGHT_RANGE_M[0]


@dataclass
class OptimizeConfig:
    """Configuration of ``surfcli optimize`` (written to ``config/optimize.json``)."""

    optimizer: str = "cem"
    """``cem`` (the paper's, §III-G), ``bo`` (Bayesian optimisation, fewer sweeps),
    ``constant`` (constant heights on a grid: Table I and the baselines) or ``replay`` (10
    sweeps: a constant-height lattice, then candidates evaluated on its replayed frames,
    ``rus.optimizer_replay``) or ``twin`` (10 sweeps: a model of the subject from what the rig
    recorded, searched in simulation, its best candidates confirmed by the robot,
    ``rus.twin``)."""
    seed: int = 0
    """Seed of the optimiser's draws and of every agent's sensor noise."""
    cem: CEMConfig = field(default_factory=CEMConfig)
    """CEM settings (N_agents 10, N_best 3, N_epochs 7; §III-G)."""
    bo: BOConfig = field(default_factory=BOConfig)
    """Bayesian optimisation settings."""
    gain: GainConfig = field(default_factory=GainConfig)
    """The re-sweeps after the loop that measure the gain over the best constant height and
    its interval (``rus.gain``; simulated rig only)."""
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    """Replay-optimiser settings (``optimizer = replay``)."""
    twin: TwinConfig = field(default_factory=TwinConfig)
    """Twin-optimiser settings (``optimizer = twin``)."""
    constant_heights_m: tuple[float, ...] | None = None
    """``constant``: heights to sweep; default every 1 cm over the range."""
    height_range_m: tuple[float, float] | None = None
    """Lowest and highest camera height above the subject's top, m (§IV-B: 0.17-0.35 m);
    None derives it: [sensor min range, + 0.18 m], lowered to what the arm reaches."""
    step_m: float = 0.02
    """Spacing of the sweep's poses along the path, m (the paper does not give n)."""
    sensor: str = "d435i"
    """Simulated sensor (§IV: RealSense D435i)."""
    robot: str = "ur3e"
    """Robot model for the reachability check, or ``free`` (no check). The default is the
    RUS paper's arm (§IV: UR3e); ``nbv`` defaults to the UR5e of the wound-job placement."""
    speed_m_s: float = 0.05
    """Camera speed along the path, for the robot time (the paper: 2.5 min per 10 sweeps of
    ~0.6 m, i.e. 0.04 m/s with stops)."""
    settle_s: float = 0.1
    """Pause before each frame, s."""
    capture_s: float = 1 / 30
    """Exposure of one frame (30 fps), s."""
    voxel_size_m: float = 0.002
    """Voxel of each sweep's composite, m (RUS §III-E; ``registration.composite``, the
    2 mm that ``register`` uses too)."""
    pixel_stride: int = 3
    """Back-project every n-th pixel per axis into the composite (as ``register``)."""
    workers: int = 2
    """Parallel processes for simulated agents (1: in this process)."""
    keep_points: int = 30000
    """Points of each agent's subject kept for the Fig. 10 figure."""
    crop_margin_m: float | None = 0.10
    """Re-cluster (§III-E) only the composite points whose (x, y) lie within this distance of
    the subject's hull from the initial single-shot ``localize`` (its ``hull``); None or a
    negative value clusters the whole composite. Not in the paper: the 100-neighbour search of
    ``localize`` over the whole view dominated the per-sweep compute (the aim: < 2 s a sweep). The
    10 cm ring keeps the table the largest plane for localize's RANSAC support test (with
    5 cm the leg's flat top won it and another cluster was chosen, docs/optimize.md); points
    outside the crop are non-subject, and Eq. 5 is still computed on the whole composite."""

    def __post_init__(self) -> None:
        if self.optimizer not in OPTIMIZERS:
            raise InputError(f"unknown optimizer {self.optimizer!r}",
                             hint="valid: " + ", ".join(OPTIMIZERS))
        if not (self.step_m > 0 and self.speed_m_s > 0 and self.workers >= 1):
            raise InputError("step, speed and workers must be positive")
        if self.height_range_m is not None:
            lo, hi = self.height_range_m
            if not (0 < lo < hi):
                raise InputError(f"height range must be 0 < LO < HI, got {lo},{hi}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class SweepTask:
    """Everything a worker needs to run and score one agent (picklable)."""

    start_xy: tuple[float, float]
    end_xy: tuple[float, float]
    z_ref_m: float
    step_m: float
    height_range_m: tuple[float, float]
    rig: str = "sim"
    scene_dir: str | None = None
    sensor: str = "d435i"
    replay_dir: str | None = None
    voxel_size_m: float = 0.002
    pixel_stride: int = 3
    keep_points: int = 30000
    crop_hull_xy: tuple[tuple[float, float], ...] | None = None
    """Subject hull of the initial ``localize`` (x, y in the frames' base frame, counter-
    clockwise); with ``crop_margin_m`` it limits the per-sweep clustering (OptimizeConfig)."""
    crop_margin_m: float | None = None
    sensor_off: tuple[str, ...] = ()
    """Height-dependent sensor effects switched off (``rig.sim.sensors.ABLATIONS``; the
    ablation study, docs/sensors.md); empty: the sensor model as it is."""
    localize: LocalizeConfig = field(default_factory=LocalizeConfig)
    """How the composite is clustered to its subject (RUS §III-E "clustered again"): the
    run's own localize settings (``config/localize.json``), so that a ``localize --voxel``
    holds for every sweep's clustering too."""

    segments: tuple[tuple[float, float, float], ...] | None = None
    """The path cut into overlapping segments (distance from ``start_xy`` to, to, the
    segment's highest reachable height), or None for one sweep (``rus.sweep_segments``)."""

    def __post_init__(self) -> None:
        if isinstance(self.localize, dict):  # read back from optimize.json
            from surfcli.fields import config_from_dict

            self.localize = config_from_dict(LocalizeConfig, self.localize)


def robot_seconds(plan: SweepPlan, config: OptimizeConfig) -> float:
    """Estimated robot time of a sweep (module docstring)."""
    return plan.path_length_m / config.speed_m_s + len(plan.s) * (config.settle_s +
                                                                  config.capture_s)


# -- one agent (runs in a worker) ---------------------------------------------------------

_CACHE: dict[str, Any] = {}


def _rig(task: SweepTask, seed: int):
    """The agent's rig, from the rig registry: the replay rig (one per capture folder, kept
    for the process), or the simulated sensor over the scene (loaded once per process) on
    a free mount with exact poses, seeded by the agent's seed. The arm was checked before
    (``Reacher``): here it only has to put the camera at the planned poses."""
    from surfcli.rig.capture import CaptureConfig
    from surfcli.rig.registry import build_replay, build_sim

    if task.rig == "replay":
        key = ("replay", task.replay_dir)
        if key not in _CACHE:
            _CACHE[key] = build_replay(CaptureConfig(rig="replay"),
                                       replay_from=task.replay_dir)[0]
        return _CACHE[key]
    from surfcli.rig.sim.scene import load_scene

    key = ("scene", task.scene_dir)
    if key not in _CACHE:
        _CACHE[key] = load_scene(task.scene_dir)
    over = {}
    if task.sensor_off:
        from surfcli.rig.sim.sensors import ablation_overrides

        over = ablation_overrides(task.sensor_off)
    return build_sim(CaptureConfig(sensor=task.sensor, seed=seed, sensor_overrides=over),
                     scene=_CACHE[key])[0]


class SweepStream:
    """One sweep processed as its frames are delivered: ``add(frame)`` while the arm moves
    on to the next pose, ``finish()`` after the last.

    Per frame, on delivery: back-projection into the base frame (the sensor's working depth
    range, ``task.pixel_stride``) and the voxel fusion's per-sample work (``VoxelFusion``
    with ``eager``: coordinates, voxel indices, the index grid grown to cover the frame).
    After the last frame: the fusion's reduction, the crop to the initial hull, the subject
    cluster (RUS §III-E: ``subject_mask``, a global region growing over the composite) and
    Eq. 5 (``score_cloud``). The reduction runs on the same samples in the same order as
    ``registration.composite.compose_frames``, so the composite, and every score, is the
    one the batch path gives (tests/test_optimize.py checks both, number for number).

    ``keep_points``: also keep each frame's back-projected (points, colours) in
    ``frame_points`` (the replay optimiser's frame bank, ``rus.optimizer_replay``)."""

    def __init__(self, task: SweepTask, keep_points: bool = False):
        from surfcli.registration.composite import CompositeConfig, VoxelFusion, _Rays
        from surfcli.rig.sim.sensors import get_sensor

        self.task = task
        over = {}
        if task.sensor_off:  # the ablation study's switches (rig.sim.sensors.ABLATIONS)
            from surfcli.rig.sim.sensors import ablation_overrides

            over = ablation_overrides(task.sensor_off)
        # depths outside its working range are not measurements
        sensor = get_sensor(task.sensor, **over)
        self.config = CompositeConfig(voxel_size_m=task.voxel_size_m,
                                      pixel_stride=task.pixel_stride,
                                      min_depth_m=sensor.min_range,
                                      max_depth_m=sensor.max_range, cluster=False).check()
        self.fusion = VoxelFusion(task.voxel_size_m, eager=True)
        self._rays = _Rays()
        self.frames = 0
        self.frame_points: list[tuple[np.ndarray, np.ndarray]] | None = \
            [] if keep_points else None

    def add(self, frame) -> None:
        """Back-project and fuse one frame (in the pose the rig reports)."""
        from surfcli.registration.composite import frame_points
        from surfcli.runs.frame import frame_pose

        pts, col = frame_points(frame.depth_m, frame.color, frame.K,
                                frame_pose(frame, self.config.pose), self.config.pixel_stride,
                                self.config.min_depth_m, self.config.max_depth_m, self._rays)
        self.add_points(pts, col)

    def add_points(self, pts: np.ndarray, col: np.ndarray | None) -> None:
        """Fuse one frame's back-projected samples (a replayed frame of the bank)."""
        self.fusion.add(pts, col)
        self.frames += 1
        if self.frame_points is not None:
            self.frame_points.append((pts, col))

    def finish(self) -> tuple[Any, np.ndarray, dict[str, Any]]:
        """(composite Cloud, subject mask, metrics) of the frames added (``process_frames``)."""
        return process_cloud(self.fusion.result(), self.task)


def process_frames(frames, task: SweepTask) -> tuple[Any, np.ndarray, dict[str, Any]]:
    """Composite → subject cluster → Eq. 5 of already captured ``frames`` (the batch path:
    a ``SweepStream`` fed every frame, then finished).

    Returns (composite Cloud, subject mask, metrics dict). Raises NoAnswerError when no frame
    holds depth (an empty sweep) or localize finds no subject."""
    stream = SweepStream(task)
    for f in frames:
        stream.add(f)
    return stream.finish()


def process_cloud(cloud, task: SweepTask) -> tuple[Any, np.ndarray, dict[str, Any]]:
    """Subject cluster → Eq. 5 of a sweep's composite ``cloud`` (``process_frames``)."""
    from surfcli.rus.evaluation_score import score_cloud
    from surfcli.rus.subject_cluster import subject_mask

    if len(cloud) < 100:
        raise NoAnswerError(f"empty sweep: {len(cloud)} points in the composite (every frame "
                            "closer than the sensor's minimum range or out of its view)")
    margin = task.crop_margin_m
    if task.crop_hull_xy is not None and margin is not None and margin >= 0:
        from surfcli.runs.clouds import Cloud

        keep = in_hull_xy(cloud.points[:, :2], np.asarray(task.crop_hull_xy, float), margin)
        if keep.sum() < 100:
            raise NoAnswerError(f"empty sweep: {int(keep.sum())} composite points near the "
                                "subject's hull")
        mask = np.zeros(len(cloud), bool)
        mask[keep] = subject_mask(Cloud(cloud.points[keep], None if cloud.colors is None
                                           else cloud.colors[keep]), task.localize)
    else:
        mask = subject_mask(cloud, task.localize)
    r = score_cloud(cloud.points, subject_mask=mask)
    return cloud, mask, {"score": r.score, "metric1": r.metric1, "metric2": r.metric2,
                         "metric3": r.metric3, "n_points": len(cloud),
                         "n_subject": int(mask.sum())}


def score_frames(frames, task: SweepTask, seed: int, keep_frames: bool = False
                 ) -> dict[str, Any]:
    """Composite, cluster and score captured ``frames`` (poses in the scene frame, as the
    simulated rig gives them); never raises for a failed sweep (status says why). Sets
    ``process_s`` (and ``frame_points`` with ``keep_frames``, as ``evaluate_agent``)."""
    t1 = time.perf_counter()
    stream = SweepStream(task, keep_points=keep_frames)
    try:
        for f in frames:
            stream.add(f)
    except InputError as exc:  # a frame beyond the fusion's range
        return _failed(exc) | {"process_s": time.perf_counter() - t1}
    out = finish_stream(stream, task, seed)
    out["process_s"] = time.perf_counter() - t1
    if keep_frames:
        out["frame_points"] = stream.frame_points
    return out


def _failed(exc: Exception) -> dict[str, Any]:
    return {"status": "empty" if "empty sweep" in str(exc) else "no_subject",
            "message": str(exc)}


def finish_stream(stream: SweepStream, task: SweepTask, seed: int) -> dict[str, Any]:
    """The row of a sweep whose frames are all in ``stream``: its metrics and (at most
    ``task.keep_points``) subject points, or a failed status; ``finish_s``: the seconds this
    took after the last frame."""
    t0 = time.perf_counter()
    out: dict[str, Any] = {"status": "ok"}
    try:
        cloud, mask, metrics = stream.finish()
        out.update(metrics)
        sub = cloud.points[mask]
        col = cloud.colors[mask] if cloud.colors is not None else None
        if len(sub) > task.keep_points:
            keep = np.random.default_rng(seed).choice(len(sub), task.keep_points, replace=False)
            sub, col = sub[keep], (None if col is None else col[keep])
        out["subject_points"] = sub.astype(np.float32)
        out["subject_colors"] = col
    except (NoAnswerError, InputError) as exc:  # InputError: a degenerate cloud for Eq. 3
        out.update(_failed(exc))
    out["finish_s"] = time.perf_counter() - t0
    return out


def evaluate_agent(task: SweepTask, coeffs: np.ndarray, seed: int,
                   keep_frames: bool = False) -> dict[str, Any]:
    """Run and score one sweep, each frame processed as it is delivered (``SweepStream``);
    never raises for a failed sweep (status says why). ``capture_s``: the rig's time,
    ``process_s``: the processing's (per frame and after the last), ``finish_s``: after the
    last frame only. ``keep_frames``: the row's ``frame_points`` holds every frame's
    back-projected samples (the replay optimiser's bank)."""
    t0 = time.perf_counter()
    plan = plan_task_sweep(coeffs, task, task.height_range_m)
    cap_s = proc_s = 0.0
    try:
        stream = SweepStream(task, keep_points=keep_frames)
        rig = _rig(task, seed)
        for i, pose in enumerate(plan.scene_T_cam):
            t = time.perf_counter()
            rig.move_camera(pose)
            frame = rig.capture(index=i, timestamp=0.0)
            t1 = time.perf_counter()
            cap_s += t1 - t
            stream.add(frame)  # while the arm would move on to the next pose
            proc_s += time.perf_counter() - t1
    except (NoAnswerError, InputError) as exc:
        return _failed(exc) | {"capture_s": time.perf_counter() - t0 - proc_s,
                               "process_s": proc_s}
    out = finish_stream(stream, task, seed)
    out["capture_s"] = cap_s
    out["process_s"] = proc_s + out["finish_s"]
    if keep_frames:
        out["frame_points"] = stream.frame_points
    return out


def _worker_init() -> None:
    """Agents' worker processes leave Ctrl-C (sent to the whole foreground process group) to
    the command, which stops the pool and unwinds (``scan`` resumes from the last complete
    step), instead of every worker printing its own traceback. SIGTERM keeps its default, so
    a group kill still ends them, and on Linux a worker is killed when the command dies
    (``PR_SET_PDEATHSIG``), so a command killed outright leaves no orphans behind."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        import ctypes

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL))
    except (OSError, AttributeError):  # not Linux/glibc: the pool's own shutdown applies
        pass


def _evaluate_star(args):
    return evaluate_agent(*args)


def _replayed_star(args):
    return score_replayed(*args)


def score_replayed(task, frames) -> float:
    """Eq. 5 of a replayed composite (``frames``: per path position (points, colours));
    nan when it shows no subject."""
    from surfcli.errors import InputError, NoAnswerError

    stream = SweepStream(task)
    try:
        for p, c in frames:
            stream.add_points(p, c)
        return float(stream.finish()[2]["score"])
    except (NoAnswerError, InputError):
        return float("nan")


def simulated_sweep(task, config) -> tuple[Sweep, Callable[[], None]]:
    """``(sweep, close)``: the re-sweeps run as the optimiser's own agents
    (``rus.optimize.evaluate_agent`` on ``task``, in a process pool of ``config.workers``),
    each result with its ``robot_s`` and without its points."""
    from concurrent.futures import ProcessPoolExecutor

    pool = (ProcessPoolExecutor(config.workers, initializer=_worker_init)
            if config.workers > 1 else None)

    def sweep(coeffs_list, seeds):
        jobs = [(task, np.asarray(c, float), int(s)) for c, s in zip(coeffs_list, seeds)]
        res = list(pool.map(_evaluate_star, jobs) if pool else map(_evaluate_star, jobs))
        for (_, c, _), r in zip(jobs, res):
            r.pop("subject_points", None)
            r.pop("subject_colors", None)
            r.setdefault("robot_s", robot_seconds(plan_task_sweep(c, task,
                                                                  task.height_range_m), config))
        return res

    def close():
        if pool:
            pool.shutdown(cancel_futures=True)

    return sweep, close


# -- the loop -----------------------------------------------------------------------------

@dataclass
class OptimizeResult:
    """What :func:`optimize_sweep` did.

    Attributes
    ----------
    rows : list of dict
        One per agent (the history.csv rows).
    best : dict
        The best agent's row; ``best_plan`` its poses.
    rounds : int
        Epochs (CEM) or rounds (BO).
    converged_at : int or None
        CEM: first epoch passing the §IV-B test.
    clouds : dict
        round -> (points, colors) of that round's best agent (Fig. 10).
    selected_by, model_score
        How ``best`` was chosen (the highest score, or noise-aware BO's highest GP posterior
        mean) and, for the latter, that mean.
    """

    rows: list[dict[str, Any]]
    best: dict[str, Any]
    best_plan: SweepPlan
    rounds: int
    converged_at: int | None
    clouds: dict[int, tuple[np.ndarray, np.ndarray | None]]
    height_range_m: tuple[float, float]
    config: OptimizeConfig
    selected_by: str = "max_score"
    """How ``best`` was chosen: ``max_score`` (the highest observed score: CEM, constant) or
    ``gp_mean`` (noise-aware BO: the highest GP posterior mean among the scored sweeps)."""
    model_score: float | None = None
    """``gp_mean``: the GP's posterior mean score of ``best`` (less lucky than its sweep's)."""
    replayed: list[dict[str, Any]] | None = None
    """``replay``: every replayed (not swept) evaluation: search, epoch, fidelity, coeffs,
    score and the largest height error of its replayed frames."""
    twin: dict[str, Any] | None = None
    """``twin``: the model, its search (evaluations, seconds) and the candidates it sent to
    the robot with their real sweeps' mean (``TwinOpt.summary``)."""

    def repeats(self, row: dict[str, Any]) -> list[float]:
        """Scores of every scored sweep with the same coefficients as ``row``."""
        a = [row[f"a{i}"] for i in range(5)]
        return [r["score"] for r in self.rows if r["status"] == "ok" and
                [r[f"a{i}"] for i in range(5)] == a]

    @property
    def sweeps(self) -> int:
        return sum(r["status"] not in NOT_RUN for r in self.rows)

    @property
    def robot_minutes(self) -> float:
        return sum(r["robot_s"] for r in self.rows) / 60.0

    def round_stats(self) -> list[dict[str, float]]:
        out = []
        for e in range(self.rounds):
            s = np.array([r["score"] for r in self.rows if r["round"] == e], float)
            s = s[np.isfinite(s)]
            out.append({"round": e, "mean": float(s.mean()) if len(s) else float("nan"),
                        "std": float(s.std()) if len(s) else float("nan"),
                        "max": float(s.max()) if len(s) else float("nan"), "n": int(len(s))})
        return out

    def summary(self) -> dict[str, Any]:
        b = self.best
        return {"optimizer": self.config.optimizer, "seed": self.config.seed,
                "sweeps": self.sweeps, "agents": len(self.rows), "rounds": self.rounds,
                "robot_minutes": round(self.robot_minutes, 3),
                "converged_at_epoch": self.converged_at,
                "height_range_m": list(self.height_range_m),
                "best": {"round": b["round"], "agent": b["agent"], "score": b["score"],
                         "metric1": b["metric1"], "metric2": b["metric2"],
                         "metric3": b["metric3"], "coeffs": [b[f"a{i}"] for i in range(5)],
                         "height_min_m": b["h_min"], "height_mean_m": b["h_mean"],
                         "height_max_m": b["h_max"], "selected_by": self.selected_by,
                         "model_score": self.model_score, "sweeps_of_it": len(self.repeats(b)),
                         "mean_score_of_its_sweeps": float(np.mean(self.repeats(b)))},
                "per_round": self.round_stats()} | ({} if self.replayed is None else {
                    "replayed": {"evaluations": len(self.replayed),
                                 "low_fidelity": sum(v["fidelity"] == "low"
                                                     for v in self.replayed),
                                 "max_height_error_m": max((v["height_error_m"] or 0.0
                                                            for v in self.replayed),
                                                           default=None)}}) | (
                    {} if self.twin is None else {"twin": self.twin})


class Reacher:
    """Reachability of planned scene-frame poses on the robot model (None: free mount)."""

    def __init__(self, robot: str, scene=None, rig_file: str | Path | None = None,
                 sensor: str = "d435i"):
        self.robot = robot
        if robot == "free":
            self.rig = None
            return
        from surfcli.robot.rigfile import default_rig, load_rig_file

        self.rig = load_rig_file(rig_file) if rig_file else default_rig(robot, sensor)
        self.model = self.rig.model()
        self.collider = self.rig.collider(scene) if scene is not None else None
        self.body = self.rig.sensor_body()

    @property
    def base_T_scene(self) -> np.ndarray:
        return np.eye(4) if self.rig is None else self.rig.base_T_scene

    def check(self, scene_T_cam: np.ndarray) -> tuple[bool, str]:
        if self.rig is None:
            return True, "ok"
        from surfcli.robot.reachability import check_poses

        r = check_poses(self.model, self.rig.base_T_scene @ scene_T_cam, self.rig.tool_T_cam,
                        self.collider, self.rig.base_T_scene, sensor=self.body)
        if r.ok.all():
            return True, "ok"
        bad = np.flatnonzero(~r.ok)
        return False, f"{len(bad)} of {len(r.ok)} poses: " + ", ".join(
            f"{k} {v}" for k, v in r.counts().items() if k != "ok")


def default_height_range(task: SweepTask, reacher: Reacher, sensor_min_range_m: float,
                         step_m: float = 0.01) -> tuple[float, float]:
    """[sensor min range, + the paper's 0.18 m span], the top lowered to the highest constant
    sweep the arm reaches (module ``sweep_trajectory`` docstring)."""
    lo = math.ceil(sensor_min_range_m * 100) / 100  # 0.18 m for the D435i's 0.177 m
    hi = lo + PAPER_SPAN_M
    probe = SweepTask(**{**asdict(task), "height_range_m": (lo, hi)})
    ok_hi = None
    for h in np.arange(hi, lo - 1e-9, -step_m):
        plan = plan_sweep([h, 0, 0, 0, 0], probe.start_xy, probe.end_xy, probe.z_ref_m,
                          probe.step_m, (lo, hi))
        if reacher.check(plan.scene_T_cam)[0]:
            ok_hi = float(h)
            break
    if ok_hi is None or ok_hi - lo < 0.02:
        raise UnreachableError(f"the {reacher.robot} cannot reach a sweep between {lo:.2f} and "
                               f"{hi:.2f} m above the subject",
                               hint="place the robot nearer (--rig-file) or use --robot free")
    return lo, round(ok_hi, 4)


def make_optimizer(config: OptimizeConfig, lo: float, hi: float):
    w = hi - lo
    if config.optimizer == "cem":
        c = config.cem
        mean0 = np.array([(lo + hi) / 2, 0, 0, 0, 0])
        return CEM(mean0, np.full(5, c.init_std_frac * w), c, seed=config.seed,
                   std_floor=c.min_std_frac * w)
    if config.optimizer == "bo":
        n0 = config.bo.n_init
        init = [np.array([lo + (k + 0.5) / n0 * w, 0, 0, 0, 0]) for k in range(n0)]
        return BayesOpt([lo, -w / 2, -w / 2, -w / 2, -w / 2], [hi, w / 2, w / 2, w / 2, w / 2],
                        config.bo, seed=config.seed, init_x=init)
    if config.optimizer == "twin":
        return TwinOpt([lo, -w / 2, -w / 2, -w / 2, -w / 2], [hi, w / 2, w / 2, w / 2, w / 2],
                       config.twin, seed=config.seed)
    if config.optimizer == "replay":
        w = hi - lo
        return ReplayOpt([lo, -w / 2, -w / 2, -w / 2, -w / 2], [hi, w / 2, w / 2, w / 2, w / 2],
                         config.replay, seed=config.seed,
                         init_x=lattice_init(lo, hi, config.replay.n_init))
    hs = config.constant_heights_m or tuple(np.round(np.arange(lo, hi + 1e-9, 0.01), 4))
    return ConstantGrid(hs)


HISTORY_FIELDS = ["round", "agent", "seed", "status", "a0", "a1", "a2", "a3", "a4", "h_min",
                  "h_mean", "h_max", "heights", "score", "metric1", "metric2", "metric3",
                  "n_points", "n_subject", "frames", "path_m", "robot_s", "capture_s",
                  "process_s", "message"]


def optimize_sweep(task: SweepTask, config: OptimizeConfig, reacher: Reacher,
                   on_row: Callable[[dict[str, Any]], None] | None = None,
                   on_round: Callable[[int, int], None] | None = None,
                   runner: Callable[..., dict[str, Any]] | None = None,
                   top_view: tuple | None = None, twin_dir: str | None = None
                   ) -> OptimizeResult:
    """Optimise the Eq. 6 coefficients for the sweep of ``task`` (module docstring).

    ``runner(round, agent, coeffs, seed, plan)`` replaces the simulated sweep
    (``evaluate_agent``): the hardware rig's ``HardwareSweeps``, called in this process in
    agent order (no pool: there is one arm). It returns ``evaluate_agent``'s dict, with
    ``status`` ``refused`` (and ``message``) for a sweep the safety envelope refuses, and
    may give its own ``robot_s``.

    ``top_view``: (subject points, colours, all points, colours) of the top-view capture in
    the scene frame, the twin optimiser's model with ``source = top``; ``twin_dir``: a folder
    to keep the twin's model scene in (else a temporary one, removed).

    ``on_row(row)`` is called for every agent in agent order as soon as it is known (the
    command writes history.csv there, so a failure keeps what was written); ``on_round(r, k)``
    when round r with k agents starts.

    Raises
    ------
    UnreachableError
        A whole round's sweeps are unreachable on the robot model.
    NoAnswerError
        A whole round's sweeps are empty or show no subject.
    SafetyError
        A whole round's sweeps are refused by the safety envelope (hardware), or the
        hardware stopped (protective stop, lost connection: from ``runner``).
    """
    lo, hi = task.height_range_m
    opt = make_optimizer(config, lo, hi)
    rows: list[dict[str, Any]] = []
    all_plans: list[SweepPlan] = []
    clouds: dict[int, tuple] = {}
    best_row, best_plan = None, None
    pool = (ProcessPoolExecutor(config.workers, initializer=_worker_init)
            if config.workers > 1 and runner is None else None)
    keep = bool(getattr(opt, "wants_frames", False))
    twin = isinstance(opt, TwinOpt)
    if twin:  # the model's evaluations: simulated sweeps of the model scene, in the pool
        opt.task, opt.top_view, opt.save_dir = task, top_view, twin_dir
        opt.evaluate = lambda jobs: list(pool.map(_evaluate_star, jobs) if pool
                                         else map(_evaluate_star, jobs))
        opt.forget_scene = lambda d: _CACHE.pop(("scene", d), None)
        keep_jobs = True
        if runner is not None and hasattr(runner, "keep_frames"):
            runner.keep_frames = True
    else:
        keep_jobs = keep
    if keep:  # the replay optimiser: candidates' heights, and replayed composites scored
        # the heights of the poses a sweep of x records (segments included), so the frame
        # bank's positions are the recorded frames'
        opt.plan = lambda x: plan_task_sweep(x, task, (lo, hi)).heights_m
        jobs_of = lambda frames: [(task, f) for f in frames]  # noqa: E731
        opt.evaluate = lambda frames: list(pool.map(_replayed_star, jobs_of(frames)) if pool
                                           else map(_replayed_star, jobs_of(frames)))
        if runner is not None and hasattr(runner, "keep_frames"):
            runner.keep_frames = True
    try:
        rnd = 0
        while not opt.done:
            X = np.asarray(opt.ask(), float)
            if on_round:
                on_round(rnd, len(X))
            plans = [plan_task_sweep(x, task, (lo, hi)) for x in X]
            reach = [reacher.check(p.scene_T_cam) for p in plans]
            seeds = [int(np.random.SeedSequence([config.seed, rnd, k]).generate_state(1)[0])
                     for k in range(len(X))]
            jobs = [(task, X[k], seeds[k]) + ((True,) if keep_jobs else ())
                    for k in range(len(X)) if reach[k][0]]
            if runner is not None:  # one at a time, as each row is reached (one arm)
                results = (runner(rnd, k, X[k], seeds[k], plans[k]) for k in range(len(X))
                           if reach[k][0])
            else:
                results = iter(pool.map(_evaluate_star, jobs) if pool
                               else map(_evaluate_star, jobs))
            scores = np.full(len(X), np.nan)
            round_best = None
            for k, x in enumerate(X):
                plan = plans[k]
                row = {"round": rnd, "agent": k, "seed": seeds[k],
                       **{f"a{i}": float(x[i]) for i in range(5)},
                       "h_min": float(plan.heights_m.min()), "h_mean": float(plan.heights_m.mean()),
                       "h_max": float(plan.heights_m.max()),
                       "heights": ";".join(f"{h:.4f}" for h in plan.heights_m),
                       "frames": len(plan.s), "path_m": plan.path_length_m,
                       "score": float("nan"), "metric1": float("nan"), "metric2": float("nan"),
                       "metric3": float("nan"), "n_points": 0, "n_subject": 0,
                       "robot_s": 0.0, "capture_s": 0.0, "process_s": 0.0, "message": ""}
                if not reach[k][0]:
                    row.update(status="unreachable", message=reach[k][1])
                else:
                    res = next(results)
                    pts, cols = res.pop("subject_points", None), res.pop("subject_colors", None)
                    if keep:
                        opt.add_frames(x, res.pop("frame_points", None))
                    elif twin:
                        opt.add_sweep(x, pts, cols, res.pop("frame_points", None))
                    robot_s = res.pop("robot_s", None)
                    row.update(res)
                    row["robot_s"] = robot_seconds(plan, config) if robot_s is None else robot_s
                    if row["status"] == "ok":
                        scores[k] = row["score"]
                        if round_best is None or row["score"] > round_best[0]:
                            round_best = (row["score"], pts, cols)
                        if best_row is None or row["score"] > best_row["score"]:
                            best_row, best_plan = row, plan
                rows.append(row)
                all_plans.append(plan)
                if on_row:
                    on_row(row)
            if round_best is not None:
                clouds[rnd] = (round_best[1], round_best[2])
            if not np.isfinite(scores).any():
                status = {r["status"] for r in rows if r["round"] == rnd}
                msgs = [r["message"] for r in rows if r["round"] == rnd and r["message"]]
                if "refused" in status and status <= set(NOT_RUN):
                    first = next(r["message"] for r in rows
                                 if r["round"] == rnd and r["status"] == "refused")
                    raise SafetyError(f"round {rnd}: the safety envelope refuses every sweep "
                                      f"({first})", hint="nothing was sent for them; change "
                                      "--height-range or the rig file's envelope")
                if status == {"unreachable"}:
                    raise UnreachableError(f"round {rnd}: every sweep is unreachable on the "
                                           f"{reacher.robot} ({msgs[0]})",
                                           hint="lower --height-range or move the robot "
                                                "(--rig-file)")
                raise NoAnswerError(f"round {rnd}: no sweep could be scored ({msgs[0]})",
                                    hint="raise --height-range above the sensor's minimum range")
            opt.tell(X, scores)
            rnd += 1
    finally:
        if pool:
            pool.shutdown(cancel_futures=True)
    selected_by, model_score = "max_score", None
    if hasattr(opt, "recommend") and (getattr(opt.config, "noise_aware", False)
                                      or isinstance(opt, (ReplayOpt, TwinOpt))):
        # BO: the trajectory with the highest GP posterior mean, not the luckiest sweep
        k = opt.recommend()
        if k >= 0:
            best_row, best_plan = rows[k], all_plans[k]
            selected_by, model_score = "gp_mean", float(opt.posterior_mean()[k])
    return OptimizeResult(rows=rows, best=best_row, best_plan=best_plan, rounds=rnd,
                          converged_at=getattr(opt, "converged_at", None), clouds=clouds,
                          height_range_m=(lo, hi), config=config, selected_by=selected_by,
                          model_score=model_score, replayed=getattr(opt, "virtual", None),
                          twin=opt.summary() if twin else None)


# -- the hardware rig ------------------------------------------------------------------

def move_seconds(moves, start_xyz: np.ndarray, settle_s: float, capture_s: float) -> float:
    """Robot time of checked hardware moves (``URArm`` ``MovePlan``s) from ``start_xyz``:
    per move its distance / speed + speed / acceleration (ramp up and down), plus the settle
    and exposure of one frame."""
    t, prev = 0.0, np.asarray(start_xyz, float)
    for m in moves:
        p = m.tcp_target[:3, 3]
        t += float(np.linalg.norm(p - prev)) / m.speed_m_s + m.speed_m_s / m.accel_m_s2
        t += settle_s + capture_s
        prev = p
    return t


class HardwareSweeps:
    """Each agent's sweep moved and recorded on one hardware rig (``optimize_sweep``'s
    ``runner``), then processed exactly as in simulation.

    Before a sweep is started its whole path, from wherever the arm is, is checked against
    the rig file's envelope (``URArm.plan_moves``); a refused sweep is not started (status
    ``refused``, the violation as message) and the arm stays where it is. A permitted sweep
    is recorded by ``rig.capture.record`` into ``captures/optimize_r{round}_a{agent}/`` (a
    normal capture folder: replayable, scorable offline; a failure half way keeps the
    frames so far, ``"complete": false``), read back and composited in the scene frame.

    Parameters
    ----------
    rig : Rig
        The hardware rig (``surfcli.rig.hardware.build_hardware``, executing, camera open).
    run : RunDir
    task : SweepTask
    depth_scale : float
        The camera's depth unit, for the frame files.
    capture_config : CaptureConfig
        ``rig="hardware"``, the rig file's ``settle_s``.
    """

    NAME = "optimize_r{round}_a{agent}"

    def __init__(self, rig, run, task: SweepTask, depth_scale: float, capture_config,
                 on_frame: Callable[[int], None] | None = None):
        self.rig, self.run, self.task = rig, run, task
        self.depth_scale, self.capture_config = depth_scale, capture_config
        self.on_frame = on_frame
        self.keep_frames = False  # the replay optimiser's bank (``optimize_sweep`` sets it)
        self.captures: list[Any] = []  # CaptureResult of every recorded sweep

    def base_poses(self, plan: SweepPlan) -> np.ndarray:
        """(n, 4, 4) planned camera poses of ``plan`` in the robot base frame."""
        return self.rig.base_T_scene @ plan.scene_T_cam

    def check(self, plan: SweepPlan, label: str, via: np.ndarray | None = None):
        """``(ok, why, moves)``: the envelope check of ``plan`` from the arm's current pose
        (through the flange pose ``via`` first, when given: the previous sweep's end)."""
        from surfcli.geometry.transforms import inv
        from surfcli.rig.hardware.ur import EnvelopeViolation

        flanges = self.base_poses(plan) @ inv(self.rig.tool_T_cam)
        if via is not None:
            flanges = np.concatenate([via[None], flanges])
        try:  # a protective stop or a lost connection is not a refusal: it propagates
            moves = self.rig.robot.plan_moves(flanges, what=label)
        except EnvelopeViolation as exc:
            return False, str(exc), []
        return True, "ok", moves[1:] if via is not None else moves

    def __call__(self, rnd: int, agent: int, coeffs: np.ndarray, seed: int,
                 plan: SweepPlan) -> dict[str, Any]:
        from surfcli.geometry.transforms import inv
        from surfcli.rig.capture import record
        from surfcli.runs.frames import read_frame

        ok, why, _moves = self.check(plan, f"round {rnd} agent {agent} pose")
        if not ok:
            return {"status": "refused", "message": why, "robot_s": 0.0}
        name = self.NAME.format(round=rnd, agent=agent)
        t0 = time.perf_counter()
        # replaces a capture of the same name from an earlier optimize in this run directory
        res = record(self.run, name, self.rig, self.base_poses(plan), self.capture_config,
                     self.depth_scale, overwrite=True, on_frame=self.on_frame)
        self.captures.append(res)
        t1 = time.perf_counter()
        frames = [read_frame(f) for f in res.files if f.suffix == ".npz"]
        scene_T_base = inv(self.rig.base_T_scene)
        for f in frames:  # process in the scene frame, as the simulated sweeps are
            f.base_T_cam = scene_T_base @ f.base_T_cam
        out = score_frames(frames, self.task, seed, keep_frames=self.keep_frames)
        out.update(capture_s=t1 - t0, robot_s=res.seconds_robot, capture=name)
        return out


def plan_first_round(task: SweepTask, config: OptimizeConfig, reacher: Reacher,
                     sweeps: HardwareSweeps) -> dict[str, Any]:
    """The hardware dry run: the first round's sweeps (the optimiser's first draws, known
    from the seed), each checked on the robot model and then, from the end of the previous
    permitted sweep (the first from the arm's current pose), against the envelope; nothing
    is sent. Later rounds depend on the scores of recorded sweeps and cannot be planned."""
    lo, hi = task.height_range_m
    opt = make_optimizer(config, lo, hi)
    X = np.asarray(opt.ask(), float)
    arm = sweeps.rig.robot
    settle = float(arm.hw.settle_s)
    start = arm.reported_pose() @ arm.flange_T_tcp
    via = None
    out = []
    for k, x in enumerate(X):
        plan = plan_task_sweep(x, task, (lo, hi))
        row: dict[str, Any] = {"agent": k, "coeffs": [float(v) for v in x],
                               "frames": len(plan.s), "path_m": round(plan.path_length_m, 4),
                               "h_min": round(float(plan.heights_m.min()), 4),
                               "h_max": round(float(plan.heights_m.max()), 4),
                               "status": "ok", "message": "", "robot_s": 0.0}
        ok, why = reacher.check(plan.scene_T_cam)
        if not ok:
            row.update(status="unreachable", message=why)
            out.append(row)
            continue
        label = (f"round 0 agent {k} pose" if via is None else
                 f"round 0 agent {k} pose (1 = the previous sweep's end)")
        ok, why, moves = sweeps.check(plan, label, via)
        if not ok:
            row.update(status="refused", message=why)
            out.append(row)
            continue
        row.update(robot_s=round(move_seconds(moves, start[:3, 3], settle, config.capture_s), 2),
                   max_speed_m_s=max(m.speed_m_s for m in moves),
                   max_accel_m_s2=max(m.accel_m_s2 for m in moves),
                   near_patient_moves=int(sum(m.near_patient for m in moves)),
                   min_clearance_m=None if moves[0].min_clearance_m is None else
                   round(min(m.min_clearance_m for m in moves), 4),
                   commands=[m.command() for m in moves])
        start = moves[-1].tcp_target
        via = moves[-1].flange_target
        out.append(row)
    n_ok = sum(r["status"] == "ok" for r in out)
    rounds = config.cem.n_epochs if config.optimizer == "cem" else (
        math.ceil(config.bo.budget / max(1, len(X))) if config.optimizer == "bo" else
        1 + math.ceil((config.replay.budget - len(X)) / config.replay.batch)
        if config.optimizer == "replay" else
        1 + math.ceil((config.twin.budget - len(X)) / config.twin.candidates)
        if config.optimizer == "twin" else 1)
    first_min = sum(r["robot_s"] for r in out) / 60.0
    return {"dry_run": True, "sent": 0, "optimizer": config.optimizer, "seed": config.seed,
            "round": 0, "sweeps": len(out), "permitted": n_ok,
            "refused": sum(r["status"] == "refused" for r in out),
            "unreachable": sum(r["status"] == "unreachable" for r in out),
            "frames": sum(r["frames"] for r in out if r["status"] == "ok"),
            "robot_minutes_round_0": round(first_min, 2),
            "rounds_planned": rounds,
            "robot_minutes_estimate": round(first_min * rounds, 2),
            "height_range_m": [lo, hi], "robot_host": arm.hw.robot_host,
            "patient_surface_points": None if arm.surface is None else
            int(len(arm.surface.points)),
            "per_sweep": out}
