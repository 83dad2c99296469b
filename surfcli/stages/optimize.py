"""The ``optimize`` stage: closed-loop optimisation of the RGB-D sweep (RUS §III-G, Eq. 6).

Every agent is a sweep: plan → reachability → capture → composite → subject cluster → Eq. 5
(``surfcli.rus.optimize``). On the hardware rig the first round is planned and checked
against the rig file's safety envelope before anything moves; without ``execute`` that plan
is the result (a dry run: nothing is sent, nothing is written).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from surfcli.rus.optimize import OptimizeConfig
from surfcli.rus.sweep_extent import RegionConfig
from surfcli.stages.result import StageResult

RIGS = ("sim", "replay", "hardware")


@dataclass
class Config:
    """Where ``optimize`` sweeps (the rig) and how it optimises (``optimize``)."""

    rig: str = "sim"
    """sim: ray-cast the sensor over ``scene``; replay: serve each pose from the nearest
    frame of ``replay_from``; hardware: move the UR arm and record with the camera of
    ``rig_file`` (a dry run without ``execute``; docs/hardware.md)."""
    scene: str | None = None
    """Scene folder (required with the sim rig; also used for the arm's collision check)."""
    replay_from: str | None = None
    """replay: a capture folder recorded on a height lattice along the path."""
    rig_file: str | None = None
    """Rig file (robot placement, hand-eye) for the reachability check; with the hardware
    rig it must have 'hardware' and 'envelope' blocks."""
    execute: bool = False
    """hardware: move the arm and record every sweep. Without it a hardware optimize is a
    dry run: it plans and checks the first round's sweeps against the safety envelope and
    sends nothing."""
    optimize: OptimizeConfig = field(default_factory=OptimizeConfig)
    """The optimiser, the sweep and the robot model (RUS §III-G)."""
    extent: str = "auto"
    """What the sweep covers: subject (localize's start to end, RUS §III-D), region (the
    clinical region: inguinal fold to mid-thigh with registration margins, split into
    reachable segments if needed) or auto (the subject when reachable, else the region;
    rus/sweep_extent.py). With an explicit height range only subject or region."""
    region: RegionConfig = field(default_factory=RegionConfig)
    """The clinical region (side, fold, margins, segment overlap)."""
    figure: bool = True
    """Draw optimize/optimize.png (score per epoch) and reconstructions.png."""


def run(run, config: Config) -> StageResult:
    """Optimise the sweep's height profile; write ``optimize/`` (or, for a hardware dry run,
    return the plan of the first round and write nothing)."""
    import copy
    import csv
    import io
    import math

    import numpy as np

    from surfcli import console
    from surfcli.errors import InputError
    from surfcli.runs import layout
    from surfcli.runs.atomic import write_text
    from surfcli.runs.jsonio import read_json, write_json
    from surfcli.rus.optimize import HISTORY_FIELDS, Reacher, SweepTask, optimize_sweep

    cfg = copy.deepcopy(config.optimize)  # the resolved copy gets the derived height range
    rig_name = config.rig
    if rig_name not in RIGS:
        raise InputError(f"unknown rig {rig_name!r}", hint="valid: " + ", ".join(RIGS))
    hw_rig = None
    if rig_name == "hardware":
        from surfcli.rig.hardware import load_hardware_rig_file, planning_sensor

        # exit 2 without envelope or hardware block, before anything connects
        hw_rig = load_hardware_rig_file(config.rig_file)
        cfg.robot, cfg.sensor = hw_rig.robot, planning_sensor(hw_rig, cfg.sensor)
        if cfg.workers != 1:
            console.info(f"optimize --rig hardware: --workers {cfg.workers} -> 1 (one arm; "
                         "the agents' sweeps run one after another)")
        cfg.workers = 1
    elif config.execute:
        raise InputError("--execute goes with --rig hardware")
    run.require()
    loc_path = run.path(layout.LOCALIZE_JSON)
    if not loc_path.exists():
        raise InputError(f"{run.root}: no localize output ({loc_path} is missing)",
                         hint="run 'surfcli localize RUN_DIR' first")
    loc = read_json(loc_path, "localize", 1)
    if loc.get("frame") != "base":
        raise InputError(f"{loc_path}: frame {loc.get('frame')!r}; optimize needs a localize "
                         "run on a capture (base frame)")
    if rig_name == "sim" and not config.scene:
        raise InputError("--rig sim needs --scene DIR")
    if rig_name == "replay" and not config.replay_from:
        raise InputError("--rig replay needs --from CAPTURE_DIR (a height-lattice capture)")
    scene = None
    if config.scene:
        from surfcli.rig.sim.scene import load_scene

        scene = load_scene(config.scene)
    # localize's base frame is the frame of the capture it ran on: bring start/end to the scene
    from surfcli.rus.localize_frame import capture_base_T_scene, ends_in_scene, hull_in_scene

    base_T_scene = capture_base_T_scene(run, loc)
    start, end = ends_in_scene(loc["start"], loc["end"], base_T_scene)
    # the subject's hull (base frame of that capture) in the scene frame: the per-sweep
    # clustering is cropped to it plus OptimizeConfig.crop_margin_m
    hull = hull_in_scene(loc.get("hull"), float(np.asarray(loc["start"], float)[2]),
                         base_T_scene)
    hull_xy = None if hull is None else tuple(map(tuple, hull))
    from surfcli.stages.subject import localize_config

    hr = cfg.height_range_m
    task = SweepTask(start_xy=tuple(start[:2]), end_xy=tuple(end[:2]),
                     z_ref_m=float(max(start[2], end[2])), step_m=cfg.step_m,
                     height_range_m=hr or (0.17, 0.35), rig=rig_name, scene_dir=config.scene,
                     sensor=cfg.sensor, replay_dir=config.replay_from,
                     voxel_size_m=cfg.voxel_size_m, pixel_stride=cfg.pixel_stride,
                     keep_points=cfg.keep_points, crop_hull_xy=hull_xy,
                     crop_margin_m=cfg.crop_margin_m, localize=localize_config(run))
    reacher = Reacher(cfg.robot, scene, config.rig_file, cfg.sensor)
    task, extent = sweep_extent(run, loc, task, reacher, cfg, config, base_T_scene)
    if hr is not None:
        _check_heights(task, reacher, hr, cfg.robot)
    cfg.height_range_m = task.height_range_m
    hw = None
    if hw_rig is not None:
        hw = hardware_sweeps(run, task, cfg, reacher, base_T_scene, config.rig_file,
                             config.execute)
        if isinstance(hw, StageResult):  # the dry run: nothing sent or written
            return hw
    out = run.stage_dir("optimize")
    out.mkdir(parents=True, exist_ok=True)
    hist = run.path(layout.OPTIMIZE_HISTORY)
    lines: list[dict] = []

    def on_row(row):
        lines.append({k: row.get(k, "") for k in HISTORY_FIELDS})
        buf = io.StringIO()
        w = csv.DictWriter(buf, HISTORY_FIELDS, lineterminator="\n")
        w.writeheader()
        w.writerows(lines)
        write_text(hist, buf.getvalue())  # atomic: the file always holds complete rows
        bar.advance()

    optimizer = cfg.optimizer
    body_cfg = {**cfg.to_dict(), "rig": rig_name, "scene": config.scene,
                "from": config.replay_from, "task": asdict(task)}
    if hw is not None:
        body_cfg.update(rig_file=str(config.rig_file), execute=True)
    with run.record("optimize", body_cfg, seed=cfg.seed) as rec:
        rec.input(loc_path)
        console.info(f"optimize ({optimizer}): sweep {math.dist(task.start_xy, task.end_xy):.3f} m"
                     f" ({extent['extent']}, {extent['segments']} segment(s)), "
                     f"heights {task.height_range_m[0]:.3f}-{task.height_range_m[1]:.3f} m "
                     f"above the subject's top (z = {task.z_ref_m:.3f} m)")
        total = {"cem": cfg.cem.n_epochs * cfg.cem.n_agents, "bo": cfg.bo.budget,
                 "replay": cfg.replay.budget, "twin": cfg.twin.budget}.get(optimizer)
        top_view = (top_view_points(run, loc, base_T_scene)
                    if optimizer == "twin" and cfg.twin.source == "top" else None)
        # the twin's model scene is kept with the run (optimize/twin/, docs/scenes.md)
        twin_dir = str(out / "twin") if optimizer == "twin" else None
        with console.progress("agents", total) as bar:
            def on_round(r, k):
                bar.update(description=f"{'epoch' if optimizer == 'cem' else 'round'} {r}: "
                                       f"{k} agents")
            try:
                if hw is None:
                    result = optimize_sweep(task, cfg, reacher, on_row=on_row,
                                            on_round=on_round, top_view=top_view,
                                            twin_dir=twin_dir)
                else:  # stop program on a signal or failure, partial sweep kept, arm closed
                    from surfcli.rig.hardware.session import hardware_session

                    with hardware_session(hw.rig, run, rec, "optimize") as session:
                        session.captures = hw.captures  # each sweep's capture is an output
                        result = optimize_sweep(task, cfg, reacher, on_row=on_row,
                                                on_round=on_round, runner=hw,
                                                top_view=top_view, twin_dir=twin_dir)
            finally:
                if lines:
                    rec.output(hist)
        from surfcli.report.optimize_figure import write_reconstructions, write_score_curve

        gain, convergence = gain_check(rig_name, task, cfg, reacher, result)
        plan = result.best_plan
        best_body = {"frame": "base", "units": "m", "robot": cfg.robot,
                     "height_reference": "camera optical centre above the subject's highest "
                                         "point (localize start/end z)",
                     "z_ref_scene_m": task.z_ref_m, "base_T_scene": reacher.base_T_scene,
                     "coeffs": plan.coeffs, "score": result.best["score"],
                     "heights_m": plan.heights_m,
                     "poses": [{"index": i, "planned_base_T_cam": reacher.base_T_scene @ T,
                                "scene_T_cam": T} for i, T in enumerate(plan.scene_T_cam)]}
        summary = result.summary()
        summary.update(gain_over_constant=gain.to_dict(), convergence=convergence)
        rec_body = best_body if not gain.recommend_constant else \
            recommended_constant_body(best_body, task, reacher, gain.constant_height_m)
        files = [write_json(run.path(layout.OPTIMIZE_BEST), "trajectory", 1, best_body),
                 write_json(run.path(layout.OPTIMIZE_RECOMMENDED), "trajectory", 1,
                            {**rec_body, "recommended": gain.to_dict()["recommend"],
                             "why": gain.message()}),
                 write_json(run.path(layout.OPTIMIZE_JSON), "optimize", 1,
                            {**summary, "sweep_extent": extent, "config": body_cfg}),
                 run.write_config("optimize", body_cfg)]
        for name, draw in ((layout.OPTIMIZE_FIGURE, write_score_curve),
                           (layout.OPTIMIZE_RECONSTRUCTIONS, write_reconstructions)):
            if config.figure:
                files.insert(-1, draw(result, run.path(name)))
            else:
                run.path(name).unlink(missing_ok=True)  # not a stale one
        for f in files:
            rec.output(f)
        rec.results.update({"best_score": result.best["score"], "sweeps": result.sweeps,
                            "robot_minutes": result.robot_minutes,
                            "recommended": gain.to_dict()["recommend"]})
        if hw is not None:
            rec.results["captures"] = [c.name for c in hw.captures]
    b = summary["best"]
    rows = [("sweeps", f"{result.sweeps} ({result.robot_minutes:.1f} robot min)"),
            ("best score", f"{b['score']:.4f} (round {b['round']}, agent {b['agent']})"),
            ("metrics 1/2/3", f"{b['metric1']:.3f} / {b['metric2']:.3f} / {b['metric3']:.3f}"),
            ("best heights", f"{b['height_min_m']:.3f}-{b['height_max_m']:.3f} m above the top"),
            ("converged (§IV-B)", summary["converged_at_epoch"]),
            ("sweep extent", extent_line(extent))]
    rows += gain_rows(gain, convergence) + [("folder", out)]
    if gain.recommend_constant:
        console.warn(gain.message())
    return StageResult("optimize", run.path(layout.OPTIMIZE_BEST),
                       {**summary, "files": {run.rel(f): str(f) for f in files + [hist]}},
                       f"optimize ({optimizer})", rows, files=files + [hist])


def sweep_extent(run, loc, task, reacher, cfg, config, base_T_scene):
    """The task over the chosen extent (``rus.sweep_extent.choose_extent``; with an explicit
    height range only the ends change) and the choice's summary for optimize.json."""
    import dataclasses

    from surfcli.errors import InputError
    from surfcli.rig.sim.sensors import get_sensor
    from surfcli.rus.sweep_extent import EXTENTS, ExtentChoice, choose_extent
    from surfcli.stages.region import run_region

    if config.extent not in EXTENTS:
        raise InputError(f"unknown sweep extent {config.extent!r}",
                         hint="valid: " + ", ".join(EXTENTS))
    config.region.check()
    if cfg.height_range_m is None:
        choice = choose_extent(task, reacher, get_sensor(cfg.sensor).min_range, config.extent,
                               lambda: run_region(run, loc, base_T_scene, config.region),
                               config.region)
    elif config.extent == "region":
        region, ends = run_region(run, loc, base_T_scene, config.region)
        if ends is None:
            raise InputError("extent 'region' needs the clinical region, and the legs could "
                             "not be told apart in localize's subject")
        choice = ExtentChoice("region", dataclasses.replace(
            task, start_xy=tuple(map(float, ends[0][:2])),
            end_xy=tuple(map(float, ends[1][:2]))), "the clinical region", region)
    else:
        choice = ExtentChoice("subject", task, "the whole subject (RUS §III-D)")
    return choice.task, choice.summary()


def extent_line(extent) -> str:
    """One line on the sweep's extent, for the summary table and the report."""
    seg = f", {extent['segments']} segments" if extent["segments"] > 1 else ""
    region = extent.get("region")
    of = "" if extent["extent"] != "region" or not region else \
        f" of the subject's {region['subject_length_m']:.2f} m"
    return f"{extent['extent']}: {extent['length_m']:.3f} m{of}{seg} ({extent['reason']})"


def _check_heights(task, reacher, heights, robot: str) -> None:
    """Exit 3 (unreachable) when a constant sweep at either end of the given height range
    is out of the arm's reach."""
    from surfcli.errors import UnreachableError
    from surfcli.rus.sweep_segments import plan_task_sweep

    for h in heights:
        ok, why = reacher.check(plan_task_sweep([h, 0, 0, 0, 0], task, heights).scene_T_cam)
        if not ok:
            raise UnreachableError(f"the {robot} cannot reach a constant sweep {h:.3f} m "
                                   f"above the subject ({why})",
                                   hint="choose a reachable --height-range or --rig-file")


def hardware_sweeps(run, task, config, reacher, base_T_scene, rig_file, execute):
    """The hardware rig's sweeps (``rus.optimize.HardwareSweeps``, executing, camera open),
    or for a dry run (``execute`` false) the ``StageResult`` of the plan of the first round.
    Both plan the first round and check it against the envelope first; a round that the
    envelope refuses entirely is exit 3 before anything is sent or the camera is opened."""
    from surfcli import console
    from surfcli.errors import SafetyError
    from surfcli.rig.capture import CaptureConfig
    from surfcli.rig.registry import RIGS
    from surfcli.rus.optimize import HardwareSweeps, plan_first_round

    cap = CaptureConfig(rig="hardware", sensor=config.sensor, robot=None, seed=config.seed,
                        execute=execute)
    surface = _patient_surface(run, base_T_scene, reacher.base_T_scene)
    rig, _ = RIGS["hardware"](cap, rig_file=rig_file, execute=execute, surface_points=surface,
                              camera=False)
    try:
        cap.settle_s = rig.robot.hw.settle_s
        sweeps = HardwareSweeps(rig, run, task, 0.0, cap)
        plan = plan_first_round(task, config, reacher, sweeps)
        if surface is None:
            console.warn("no localize subject.ply: the clearance from the patient is not "
                         "checked (only the workspace box, the joint limits and the "
                         "controller's own limits); the near-patient speed limits apply to "
                         "every move")
        if plan["permitted"] == 0:
            for line in dry_run_lines(plan):  # what was refused, and why
                console.info(line)
            first = next((r["message"] for r in plan["per_sweep"] if r["status"] != "ok"), "")
            raise SafetyError(f"optimize: no sweep of round 0 is permitted ({plan['refused']} "
                              f"refused by the safety envelope, {plan['unreachable']} "
                              f"unreachable); first: {first}",
                              hint="nothing was sent; change --height-range or the rig "
                                   "file's envelope")
        if not execute:
            plan["envelope"] = rig.robot.envelope_summary()
            envelope = rig.robot.envelope_rows()
            rig.robot.close()
            keys = ("sweeps", "permitted", "refused", "unreachable", "frames",
                    "robot_minutes_round_0", "rounds_planned", "robot_minutes_estimate",
                    "robot_host", "sent")
            return StageResult("optimize", None, plan,
                               "optimize: dry run of round 0 (nothing sent; later rounds "
                               "depend on the scores; add --execute to move)",
                               [(k, plan[k]) for k in keys]
                               + [(f"envelope: {k}", v) for k, v in envelope],
                               lines=dry_run_lines(plan))
        from surfcli.rig.hardware import attach_camera

        sweeps.depth_scale = attach_camera(rig)
        console.info(f"optimize --rig hardware: round 0 plans {plan['permitted']} of "
                     f"{plan['sweeps']} sweeps ({plan['robot_minutes_round_0']:.1f} robot min);"
                     f" frames go to captures/optimize_r<round>_a<agent>/")
        return sweeps
    except BaseException:
        rig.robot.close()
        raise


def dry_run_lines(plan) -> list[str]:
    """The dry run's plan as lines: per sweep its status, and the commands it would send."""
    out = []
    for r in plan["per_sweep"]:
        extra = ""
        if r["status"] == "ok":
            extra = (f", {r['robot_s']:.1f} s, {r['near_patient_moves']} near-patient "
                     f"moves, max {r['max_speed_m_s']:g} m/s" +
                     ("" if r["min_clearance_m"] is None else
                      f", min clearance {r['min_clearance_m']:.3f} m"))
        out.append(f"agent {r['agent']}: {r['status']}, {r['frames']} frames, heights "
                   f"{r['h_min']:.3f}-{r['h_max']:.3f} m" + extra +
                   (f": {r['message']}" if r["message"] else ""))
        out += ["  " + c for c in r.get("commands", [])]
    return out


def top_view_points(run, loc, base_T_scene):
    """The twin model's input with ``source = top``: localize's subject cloud and every
    point of the top-view frame it ran on (back-projected in the sensor's working range),
    with colours, in the scene frame."""
    from surfcli.errors import InputError
    from surfcli.registration.composite import frame_points
    from surfcli.runs import layout
    from surfcli.runs.clouds import read_cloud
    from surfcli.runs.frames import read_frame
    from surfcli.rus.localize_frame import to_scene

    path = run.path(layout.LOCALIZE_SUBJECT)
    src = loc.get("source", {})
    if not path.exists() or src.get("kind") != "capture" or not src.get("capture"):
        raise InputError("optimize --optimizer twin with source 'top' needs localize's "
                         "subject cloud of a capture", hint="use the twin source 'sweep'")
    sub = read_cloud(path, min_points=10)
    frames = sorted(run.capture_dir(src["capture"]).glob("frame_*.npz"))
    if not frames:
        raise InputError(f"capture {src['capture']!r} has no frame for the twin model")
    f = read_frame(frames[0])  # depth 0: no measurement (frame_points keeps z > 0)
    pts, col = frame_points(f.depth_m, f.color, f.K, f.base_T_cam, 2)
    return (to_scene(sub.points, base_T_scene), sub.colors, to_scene(pts, base_T_scene), col)


def _patient_surface(run, loc_base_T_scene, hw_base_T_scene):
    """localize's subject cloud (the base frame of its capture) in the hardware rig's base
    frame, for the envelope's clearance check; ``None`` if localize wrote none."""
    import numpy as np

    from surfcli.runs import layout
    from surfcli.runs.clouds import read_cloud

    path = run.path(layout.LOCALIZE_SUBJECT)
    if not path.exists():
        return None
    pts = read_cloud(path, min_points=10).points
    T = np.asarray(hw_base_T_scene, float) @ np.linalg.inv(loc_base_T_scene)
    return pts @ T[:3, :3].T + T[:3, 3]



def gain_check(rig_name: str, task, cfg, reacher, result):
    """The optimised sweep's gain over the best constant height (``rus.gain.honest_gain``;
    simulated rig only: a replayed sweep reuses the recorded frames, so it has no fresh noise,
    and on the hardware rig every re-sweep is robot time) and, for CEM, the convergence check
    (last round's mean against the first's). Returns (GainReport, dict or None)."""
    from surfcli import console
    from surfcli.rus.gain import GainReport, convergence_check, honest_gain
    from surfcli.rus.optimize import simulated_sweep
    from surfcli.rus.sweep_segments import plan_task_sweep

    conv = (convergence_check(result.rows, cfg.gain.level) if cfg.optimizer == "cem"
            else None)
    if rig_name != "sim":
        why = ("a replayed sweep reuses the recorded frames (no fresh noise)" if
               rig_name == "replay" else "re-sweeps on the hardware rig are robot time")
        return GainReport("not_measured", why, level=cfg.gain.level), conv
    b = result.best
    if cfg.gain.resweeps and cfg.optimizer != "constant":
        console.info(f"optimize: sweeping the chosen trajectory and the best constant height "
                     f"again on {cfg.gain.resweeps} fresh noise seeds each")

    def reachable(c):
        return reacher.check(plan_task_sweep(c, task, task.height_range_m).scene_T_cam)[0]

    sweep, close = simulated_sweep(task, cfg)
    try:
        rep = honest_gain(result.rows, result.best_plan.coeffs, b["h_mean"],
                          task.height_range_m, cfg.seed, cfg.gain, sweep, reachable,
                          cfg.optimizer)
    finally:
        close()
    return rep, conv


def recommended_constant_body(best_body: dict, task, reacher, height_m: float) -> dict:
    """best.json's body for the constant sweep at ``height_m`` (the recommendation when the
    optimised sweep gains nothing measurable over it)."""
    from surfcli.rus.sweep_segments import plan_task_sweep
    from surfcli.rus.sweep_trajectory import constant_coeffs

    plan = plan_task_sweep(constant_coeffs(height_m), task, task.height_range_m)
    return {**best_body, "coeffs": plan.coeffs, "score": None, "heights_m": plan.heights_m,
            "poses": [{"index": i, "planned_base_T_cam": reacher.base_T_scene @ T,
                       "scene_T_cam": T} for i, T in enumerate(plan.scene_T_cam)]}


def gain_rows(gain, convergence) -> list[tuple[str, object]]:
    """The summary table's rows of the gain and convergence checks."""
    rows: list[tuple[str, object]] = []
    if gain.gain is not None and gain.verdict != "not_measured":
        g = gain.gain
        rows.append((f"gain vs constant {gain.constant_height_m:.3f} m",
                     f"{g.mean:+.4f} [{g.lo:+.4f}, {g.hi:+.4f}] ({gain.level:.0%}, {g.n} "
                     f"paired fresh sweeps, {gain.sweeps} extra sweeps)"))
        rows.append(("recommended", "the optimised sweep (best.json)" if gain.verdict ==
                     "optimised" else f"constant sweep at {gain.constant_height_m:.3f} m "
                     "(recommended.json): as good within the noise"))
    else:
        rows.append(("gain vs constant", f"not measured ({gain.reason})"))
    if convergence is not None:
        d = convergence["last_minus_first"]
        rows.append(("last - first round mean", f"{d['mean']:+.4f} [{d['lo']:+.4f}, "
                     f"{d['hi']:+.4f}]" + ("" if convergence["moved"] else
                                           " (the search did not measurably improve)")))
    return rows
