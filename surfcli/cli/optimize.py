"""``surfcli optimize``: closed-loop optimisation of the RGB-D sweep (RUS §III-G, Eq. 6, CEM)."""

from __future__ import annotations

import click

from surfcli.cli.options import json_option


@click.command("optimize")
@click.argument("run_dir", type=click.Path(file_okay=False))
@click.option("--rig", "rig_name", type=click.Choice(["sim", "replay", "hardware"]),
              default="sim", show_default=True,
              help="sim: ray-cast the sensor over --scene; replay: serve each pose from the "
                   "nearest frame of --from; hardware: move the UR arm and record with the "
                   "camera of --rig-file (a dry run without --execute; docs/hardware.md).")
@click.option("--scene", "scene_dir", type=click.Path(file_okay=False), default=None,
              help="Scene folder (required with --rig sim; also used for the arm's collision check).")
@click.option("--from", "replay_from", type=click.Path(file_okay=False), default=None,
              help="replay: a capture folder recorded on a height lattice along the path.")
@click.option("--optimizer", type=click.Choice(["cem", "bo", "constant"]), default="cem",
              show_default=True, help="cem: the paper's (70 sweeps); bo: Bayesian "
                                      "optimisation (20); constant: constant heights on a grid.")
@click.option("--robot", default="ur3e", show_default=True,
              help="Robot model for the reachability check (ur3e, ur5e, ur10e) or free.")
@click.option("--rig-file", type=click.Path(dir_okay=False), default=None,
              help="Rig file (robot placement, hand-eye) for the reachability check; with "
                   "--rig hardware it must have 'hardware' and 'envelope' blocks.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--epochs", type=int, default=7, show_default=True, help="CEM N_epochs (§III-G).")
@click.option("--agents", type=int, default=10, show_default=True, help="CEM N_agents.")
@click.option("--best", "n_best", type=int, default=3, show_default=True, help="CEM N_best.")
@click.option("--budget", type=int, default=20, show_default=True, help="bo: sweeps in total.")
@click.option("--height-range", default=None, metavar="LO,HI",
              help="Camera height above the subject's top, m (default: sensor min range to "
                   "+0.18 m, within the arm's reach; the paper: 0.17,0.35).")
@click.option("--heights", default=None, metavar="H1,H2,...",
              help="constant: the heights to sweep (default every 1 cm over the range).")
@click.option("--step", "step_m", type=float, default=0.02, show_default=True,
              help="Spacing of the sweep's poses along the path, m.")
@click.option("--workers", type=int, default=2, show_default=True,
              help="Parallel processes for the agents (1 on the hardware rig: one arm).")
@click.option("--execute", is_flag=True,
              help="hardware: move the arm and record every sweep. Without it a hardware "
                   "optimize is a dry run: it plans and checks the first round's sweeps "
                   "against the safety envelope, prints them and sends nothing.")
@json_option
def optimize(run_dir, rig_name, scene_dir, replay_from, optimizer, robot, rig_file, seed,
             epochs, agents, n_best, budget, height_range, heights, step_m, workers,
             execute, as_json) -> None:
    """Optimise the sweep's height profile (Eq. 6) by scan → composite → cluster → score.

    Reads RUN_DIR/localize/localize.json (run 'surfcli localize' first). Writes
    RUN_DIR/optimize/: history.csv (one row per agent), best.json (surfcli/trajectory@1:
    the best trajectory, poses in the robot base and scene frames; `surfcli capture
    --trajectory` records it), optimize.json (summary),
    optimize.png (score per epoch, Fig. 9a) and reconstructions.png (Fig. 10).

    \b
    Examples:
      surfcli optimize runs/a --scene scenes/leg
      surfcli optimize runs/a --scene scenes/leg --optimizer bo --json | jq .best.score
      surfcli optimize runs/a --scene scenes/cyl --optimizer constant --robot free
      surfcli optimize runs/b --rig hardware --rig-file rig.json     # dry run, sends nothing
      surfcli optimize runs/b --rig hardware --rig-file rig.json --execute

    On the hardware rig the agents run one after another on the one arm; every sweep is
    checked against the rig file's envelope before it starts (a refused sweep is skipped,
    status 'refused'; a round with every sweep refused is exit 3) and its frames are kept
    in RUN_DIR/captures/optimize_r<round>_a<agent>/.
    """
    import csv
    import io
    import json
    import math

    import numpy as np

    from surfcli import console
    from surfcli.errors import InputError
    from surfcli.rus.cem import CEMConfig
    from surfcli.rus.optimize import (HISTORY_FIELDS, OptimizeConfig, Reacher, SweepTask,
                                      default_height_range, optimize_sweep)
    from surfcli.rus.optimizer_bo import BOConfig
    from surfcli.runs.atomic import write_text
    from surfcli.runs.jsonio import read_json, write_json
    from surfcli.runs.rundir import RunDir

    def floats(text, what):
        try:
            return tuple(float(v) for v in text.split(","))
        except ValueError:
            raise InputError(f"{what} must be comma-separated numbers, got {text!r}") from None

    hw_rig = None
    bo_batch = max(1, workers)  # BO's batch follows --workers, also on hardware (same draws)
    if rig_name == "hardware":
        from surfcli.rig.hardware import load_hardware_rig_file

        # exit 2 without envelope or hardware block, before anything connects
        hw_rig = load_hardware_rig_file(rig_file)
        robot = hw_rig.robot
        if workers != 1:
            console.info(f"optimize --rig hardware: --workers {workers} -> 1 (one arm; the "
                         "agents' sweeps run one after another)")
        workers = 1
    elif execute:
        raise InputError("--execute goes with --rig hardware")
    run = RunDir(run_dir).require()
    loc_path = run.stage_dir("localize") / "localize.json"
    if not loc_path.exists():
        raise InputError(f"{run.root}: no localize output ({loc_path} is missing)",
                         hint="run 'surfcli localize RUN_DIR' first")
    loc = read_json(loc_path, "localize", 1)
    if loc.get("frame") != "base":
        raise InputError(f"{loc_path}: frame {loc.get('frame')!r}; optimize needs a localize "
                         "run on a capture (base frame)")
    hr = None
    if height_range:
        hr = floats(height_range, "--height-range")
        if len(hr) != 2:
            raise InputError("--height-range takes LO,HI")
    config = OptimizeConfig(optimizer=optimizer, seed=seed,
                            cem=CEMConfig(n_agents=agents, n_best=n_best, n_epochs=epochs),
                            bo=BOConfig(budget=budget, batch=bo_batch),
                            constant_heights_m=floats(heights, "--heights") if heights else None,
                            height_range_m=hr, step_m=step_m, robot=robot, workers=workers)
    if hw_rig is not None:
        from surfcli.rig.sim.sensors import sensor_data

        if hw_rig.sensor in sensor_data()["sensors"]:  # its minimum range: the height range
            config.sensor = hw_rig.sensor
    if rig_name == "sim" and not scene_dir:
        raise InputError("--rig sim needs --scene DIR")
    if rig_name == "replay" and not replay_from:
        raise InputError("--rig replay needs --from CAPTURE_DIR (a height-lattice capture)")
    scene = None
    if scene_dir:
        from surfcli.rig.sim.scene import load_scene

        scene = load_scene(scene_dir)
    # localize's base frame is the frame of the capture it ran on: bring start/end to the scene
    base_T_scene = np.eye(4)
    src = loc.get("source", {})
    if src.get("kind") == "capture" and src.get("capture"):
        tj = run.capture_dir(src["capture"]) / "trajectory.json"
        if tj.exists():
            base_T_scene = np.asarray(json.loads(tj.read_text()).get("base_T_scene", np.eye(4)),
                                      float)
    scene_T_base = np.linalg.inv(base_T_scene)
    start = scene_T_base[:3, :3] @ np.asarray(loc["start"], float) + scene_T_base[:3, 3]
    end = scene_T_base[:3, :3] @ np.asarray(loc["end"], float) + scene_T_base[:3, 3]
    # the subject's hull (base frame of that capture) in the scene frame: the per-sweep
    # clustering is cropped to it plus OptimizeConfig.crop_margin_m
    hull = np.asarray(loc.get("hull") or [], float).reshape(-1, 2)
    hull_xy = None
    if len(hull) >= 3:
        h3 = np.c_[hull, np.full(len(hull), float(np.asarray(loc["start"], float)[2]))]
        hull_xy = tuple(map(tuple, (h3 @ scene_T_base[:3, :3].T + scene_T_base[:3, 3])[:, :2]))
    task = SweepTask(start_xy=tuple(start[:2]), end_xy=tuple(end[:2]),
                     z_ref_m=float(max(start[2], end[2])), step_m=step_m,
                     height_range_m=hr or (0.17, 0.35), rig=rig_name, scene_dir=scene_dir,
                     sensor=config.sensor, replay_dir=replay_from, crop_hull_xy=hull_xy,
                     crop_margin_m=config.crop_margin_m)
    reacher = Reacher(robot, scene, rig_file, config.sensor)
    if hr is None:
        from surfcli.rig.sim.sensors import get_sensor

        task.height_range_m = default_height_range(task, reacher,
                                                   get_sensor(config.sensor).min_range)
    else:
        from surfcli.rus.sweep_trajectory import plan_sweep

        for h in hr:
            ok, why = reacher.check(plan_sweep([h, 0, 0, 0, 0], task.start_xy, task.end_xy,
                                               task.z_ref_m, step_m, hr).scene_T_cam)
            if not ok:
                from surfcli.errors import UnreachableError

                raise UnreachableError(f"the {robot} cannot reach a constant sweep {h:.3f} m "
                                       f"above the subject ({why})",
                                       hint="choose a reachable --height-range or --rig-file")
    config.height_range_m = task.height_range_m
    hw = None
    if hw_rig is not None:
        hw = _hardware_sweeps(run, task, config, reacher, loc_path, base_T_scene, rig_file,
                              execute, as_json)
        if hw is None:  # the dry run: printed, nothing sent or written
            return
    out = run.stage_dir("optimize")
    out.mkdir(parents=True, exist_ok=True)
    hist = out / "history.csv"
    lines: list[dict] = []

    def on_row(row):
        lines.append({k: row.get(k, "") for k in HISTORY_FIELDS})
        buf = io.StringIO()
        w = csv.DictWriter(buf, HISTORY_FIELDS, lineterminator="\n")
        w.writeheader()
        w.writerows(lines)
        write_text(hist, buf.getvalue())  # atomic: the file always holds complete rows
        bar.advance()

    body_cfg = {**config.to_dict(), "rig": rig_name, "scene": scene_dir, "from": replay_from,
                "task": {k: v for k, v in task.__dict__.items()}}
    if hw is not None:
        body_cfg.update(rig_file=str(rig_file), execute=True)
    with run.record("optimize", body_cfg, seed=seed) as rec:
        rec.input(loc_path)
        console.info(f"optimize ({optimizer}): sweep {math.dist(start[:2], end[:2]):.3f} m, "
                     f"heights {task.height_range_m[0]:.3f}-{task.height_range_m[1]:.3f} m "
                     f"above the subject's top (z = {task.z_ref_m:.3f} m)")
        total = {"cem": epochs * agents, "bo": budget}.get(optimizer)
        with console.progress("agents", total) as bar:
            def on_round(r, k):
                bar.update(description=f"{'epoch' if optimizer == 'cem' else 'round'} {r}: "
                                       f"{k} agents")
            try:
                if hw is None:
                    result = optimize_sweep(task, config, reacher, on_row=on_row,
                                            on_round=on_round)
                else:  # SIGINT/SIGTERM and any failure after a move send the stop program
                    with hw.rig.robot.session():
                        result = optimize_sweep(task, config, reacher, on_row=on_row,
                                                on_round=on_round, runner=hw)
            except BaseException as exc:
                partial = getattr(exc, "partial_capture", None)
                if partial is not None:  # hardware: the frames recorded so far are kept
                    console.warn(f"optimize stopped in the sweep of {partial.name} after "
                                 f"{partial.frames} frames; kept in {partial.path} "
                                 "(trajectory.json: complete false)")
                    for f in partial.files:
                        rec.output(f)
                raise
            finally:
                if lines:
                    rec.output(hist)
                if hw is not None:
                    _close_hardware(hw, run, rec)
        from surfcli.report.optimize_figure import write_reconstructions, write_score_curve

        plan = result.best_plan
        best_body = {"frame": "base", "units": "m", "robot": robot,
                     "height_reference": "camera optical centre above the subject's highest "
                                         "point (localize start/end z)",
                     "z_ref_scene_m": task.z_ref_m, "base_T_scene": reacher.base_T_scene,
                     "coeffs": plan.coeffs, "score": result.best["score"],
                     "heights_m": plan.heights_m,
                     "poses": [{"index": i, "planned_base_T_cam": reacher.base_T_scene @ T,
                                "scene_T_cam": T} for i, T in enumerate(plan.scene_T_cam)]}
        summary = result.summary()
        files = [write_json(out / "best.json", "trajectory", 1, best_body),
                 write_json(out / "optimize.json", "optimize", 1,
                            {**summary, "config": body_cfg}),
                 write_score_curve(result, out / "optimize.png"),
                 write_reconstructions(result, out / "reconstructions.png"),
                 run.write_config("optimize", body_cfg)]
        for f in files:
            rec.output(f)
        rec.results.update({"best_score": result.best["score"], "sweeps": result.sweeps,
                            "robot_minutes": result.robot_minutes})
        if hw is not None:
            rec.results["captures"] = [c.name for c in hw.captures]
    if as_json:
        console.emit_json({**summary, "files": {run.rel(f): str(f) for f in files + [hist]}})
    else:
        console.emit(str(out / "best.json"))
    b = summary["best"]
    console.table(f"optimize ({optimizer})", [
        ("sweeps", f"{result.sweeps} ({result.robot_minutes:.1f} robot min)"),
        ("best score", f"{b['score']:.4f} (round {b['round']}, agent {b['agent']})"),
        ("metrics 1/2/3", f"{b['metric1']:.3f} / {b['metric2']:.3f} / {b['metric3']:.3f}"),
        ("best heights", f"{b['height_min_m']:.3f}-{b['height_max_m']:.3f} m above the top"),
        ("converged (§IV-B)", summary["converged_at_epoch"]), ("folder", out)])


def _hardware_sweeps(run, task, config, reacher, loc_path, base_T_scene, rig_file, execute,
                     as_json):
    """The hardware rig's sweeps (``rus.optimize.HardwareSweeps``), or ``None`` after a dry
    run. Both plan the first round and check it against the envelope first; a round that the
    envelope refuses entirely is exit 3 before anything is sent or the camera is opened."""
    from surfcli import console
    from surfcli.errors import SafetyError
    from surfcli.rig.capture import CaptureConfig
    from surfcli.rig.registry import RIGS
    from surfcli.rus.optimize import HardwareSweeps, plan_first_round

    cap = CaptureConfig(rig="hardware", sensor=config.sensor, robot=None, seed=config.seed,
                        execute=execute)
    surface = _patient_surface(run, loc_path, base_T_scene, reacher.base_T_scene)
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
        if not execute:
            _print_dry_run(plan, as_json)
        if plan["permitted"] == 0:
            first = next((r["message"] for r in plan["per_sweep"] if r["status"] != "ok"), "")
            raise SafetyError(f"optimize: no sweep of round 0 is permitted ({plan['refused']} "
                              f"refused by the safety envelope, {plan['unreachable']} "
                              f"unreachable); first: {first}",
                              hint="nothing was sent; change --height-range or the rig "
                                   "file's envelope")
        if not execute:
            rig.robot.close()
            return None
        from surfcli.rig.hardware import attach_camera

        sweeps.depth_scale = attach_camera(rig)
        console.info(f"optimize --rig hardware: round 0 plans {plan['permitted']} of "
                     f"{plan['sweeps']} sweeps ({plan['robot_minutes_round_0']:.1f} robot min);"
                     f" frames go to captures/optimize_r<round>_a<agent>/")
        return sweeps
    except BaseException:
        rig.robot.close()
        raise


def _patient_surface(run, loc_path, loc_base_T_scene, hw_base_T_scene):
    """localize's subject cloud (the base frame of its capture) in the hardware rig's base
    frame, for the envelope's clearance check; ``None`` if localize wrote none."""
    import numpy as np

    from surfcli.runs.clouds import read_cloud

    path = loc_path.parent / "subject.ply"
    if not path.exists():
        return None
    pts = read_cloud(path, min_points=10).points
    T = np.asarray(hw_base_T_scene, float) @ np.linalg.inv(loc_base_T_scene)
    return pts @ T[:3, :3].T + T[:3, 3]


def _print_dry_run(plan, as_json) -> None:
    from surfcli import console

    if as_json:
        console.emit_json(plan)
    else:
        for r in plan["per_sweep"]:
            extra = ""
            if r["status"] == "ok":
                extra = (f", {r['robot_s']:.1f} s, {r['near_patient_moves']} near-patient "
                         f"moves, max {r['max_speed_m_s']:g} m/s" +
                         ("" if r["min_clearance_m"] is None else
                          f", min clearance {r['min_clearance_m']:.3f} m"))
            console.emit(f"agent {r['agent']}: {r['status']}, {r['frames']} frames, heights "
                         f"{r['h_min']:.3f}-{r['h_max']:.3f} m" + extra +
                         (f": {r['message']}" if r["message"] else ""))
            for c in r.get("commands", []):
                console.emit("  " + c)
    keys = ("sweeps", "permitted", "refused", "unreachable", "frames", "robot_minutes_round_0",
            "rounds_planned", "robot_minutes_estimate", "robot_host", "sent")
    console.table("optimize: dry run of round 0 (nothing sent; later rounds depend on the "
                  "scores; add --execute to move)", [(k, plan[k]) for k in keys])


def _close_hardware(hw, run, rec) -> None:
    """Stop talking to the arm and the camera; record the sweeps' capture folders and the
    rig (``rig/rig.json``) as the command's outputs."""
    from surfcli.runs.jsonio import write_json

    hw.rig.robot.close()
    close = getattr(hw.rig.camera, "close", None)
    if close is not None:
        close()
    for c in hw.captures:
        for f in c.files:
            rec.output(f)
    rec.output(write_json(run.rig_dir / "rig.json", "rig", 1, hw.rig.describe()))
