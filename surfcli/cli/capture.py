"""``surfcli capture``: record RGB-D frames from the rig into a run directory."""

from __future__ import annotations

import click

from surfcli.cli.options import POSE, XY, json_option


@click.command("capture")
@click.argument("run_dir", type=click.Path(file_okay=False))
@click.option("--scene", "scene_dir", type=click.Path(), default=None,
              help="Scene folder to capture (required with --rig sim).")
@click.option("--rig", "rig_name", default="sim", show_default=True,
              type=click.Choice(["sim", "replay", "hardware"]),
              help="Rig backend: sim ray-casts the sensor model over the scene; replay serves "
                   "the frames of an earlier capture (--from) nearest to each pose; hardware "
                   "drives the UR arm and camera of --rig-file (docs/hardware.md).")
@click.option("--from", "replay_from", type=click.Path(file_okay=False), default=None,
              help="replay: the capture folder to serve frames from (RUN/captures/NAME).")
@click.option("--trajectory", type=click.Path(dir_okay=False), default=None,
              help="Trajectory file (schema surfcli/trajectory@1) of planned camera poses.")
@click.option("--sweep", nargs=2, type=XY, default=None, metavar="X0,Y0 X1,Y1",
              help="A straight sweep between two points of the scene frame (m).")
@click.option("--height", type=float, default=None,
              help="Sweep height: camera optical centre above the table top (m).")
@click.option("--step", type=float, default=0.01, show_default=True,
              help="Sweep spacing between frames (m).")
@click.option("--pose", type=POSE, default=None, metavar="x,y,z[,roll,pitch,yaw]",
              help="One frame from this pose (scene frame, m and rad); without angles the "
                   "camera looks straight down.")
@click.option("--sensor", default="d435i", show_default=True,
              help="Simulated sensor model: d435i or phoxi-m.")
@click.option("--robot", default=None,
              help="Move the sensor with a UR arm model (ur3e, ur5e, ur10e); default: a "
                   "free-flying mount.")
@click.option("--rig-file", type=click.Path(dir_okay=False), default=None,
              help="Rig file (schema surfcli/rigfile@1): robot base placement, hand-eye, errors.")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seed of sensor noise and pose error (recorded in run.json).")
@click.option("--pose-error-mm", type=float, default=0.0, show_default=True,
              help="Free mount: σ of the reported position error per axis (mm).")
@click.option("--pose-error-deg", type=float, default=0.0, show_default=True,
              help="Free mount: σ of the reported rotation error per axis (degrees).")
@click.option("--name", default=None,
              help="Capture name (folder under captures/); default sweep, single or trajectory.")
@click.option("--overwrite", is_flag=True, help="Replace an existing capture of that name.")
@click.option("--execute", is_flag=True,
              help="hardware: move the arm and record. Without it a hardware capture is a dry "
                   "run: it plans, checks the safety envelope and prints what it would send.")
@click.option("--surface", "surface_path", type=click.Path(dir_okay=False), default=None,
              help="hardware: the patient's reconstructed surface (cloud, robot base frame) "
                   "for the envelope's clearance check.")
@json_option
def capture(run_dir, scene_dir, rig_name, replay_from, trajectory, sweep, height, step, pose,
            sensor, robot, rig_file, seed, pose_error_mm, pose_error_deg, name, overwrite,
            execute, surface_path, as_json) -> None:
    """Record frames into RUN_DIR/captures/NAME/ (NPZ frames and trajectory.json).

    Choose exactly one of --trajectory, --sweep (with --height) or --pose. Positions are in
    the scene frame (table top at z = 0, z up, metres).

    \b
    Examples:
      surfcli sim scene cylinder --out scenes/cyl
      surfcli capture runs/a --scene scenes/cyl --sweep -0.2,0 0.2,0 --height 0.3
      surfcli capture runs/a --scene scenes/cyl --pose 0,0,0.4 --sensor phoxi-m
      surfcli capture runs/b --rig hardware --rig-file rig.json --sweep -0.2,0 0.2,0 \
          --height 0.35            # dry run: checks and prints, sends nothing
      surfcli capture runs/b --rig hardware --rig-file rig.json --sweep -0.2,0 0.2,0 \
          --height 0.35 --execute
    """
    import numpy as np

    from surfcli import console
    from surfcli.errors import InputError
    from surfcli.geometry.transforms import inv
    from surfcli.rig import capture as cap
    from surfcli.rig import trajectory as traj
    from surfcli.rig.registry import RIGS
    from surfcli.runs.jsonio import write_json
    from surfcli.runs.rundir import RunDir, check_name

    modes = [m for m, v in (("--trajectory", trajectory), ("--sweep", sweep), ("--pose", pose))
             if v]
    if len(modes) != 1:
        raise InputError("give exactly one of --trajectory, --sweep or --pose" +
                         (f" (got {', '.join(modes)})" if modes else ""))
    if sweep and height is None:
        raise InputError("--sweep needs --height (camera height above the table, m)")
    if height is not None and not sweep:
        raise InputError("--height goes with --sweep")
    if pose_error_mm < 0 or pose_error_deg < 0:
        raise InputError("pose errors must be >= 0")
    if rig_name != "hardware" and (execute or surface_path):
        raise InputError("--execute and --surface go with --rig hardware")

    # Cheap checks first: the trajectory is parsed before the scene or rig is loaded.
    if trajectory:
        poses, in_base = traj.read_trajectory(trajectory)
    elif sweep:
        poses = traj.sweep_poses(sweep[0], sweep[1], height, step)
        in_base = np.zeros(len(poses), bool)
    else:
        poses, in_base = traj.single_pose(pose), np.zeros(1, bool)
    name = check_name(name or ("sweep" if sweep else "single" if pose else "trajectory"),
                      "capture name")

    config = cap.CaptureConfig(rig=rig_name, sensor=sensor, robot=robot, seed=seed,
                               pose_error_m=pose_error_mm / 1000.0,
                               pose_error_deg=pose_error_deg, execute=execute)
    run = RunDir(run_dir)
    inputs = [trajectory] if trajectory else []
    if rig_name == "sim":
        if not scene_dir:
            raise InputError("--rig sim needs --scene DIR", hint="make one with 'surfcli sim "
                             "scene' or 'surfcli sim phantom'")
        from surfcli.rig.sim.scene import load_scene

        scene = load_scene(scene_dir)
        rig, depth_scale = RIGS["sim"](scene, config, rig_file=rig_file)
        inputs.append(f"{scene_dir}/scene.json")
    elif rig_name == "replay":
        if not replay_from:
            raise InputError("--rig replay needs --from RUN/captures/NAME")
        rig, depth_scale = RIGS["replay"](replay_from, config)
        inputs.append(f"{replay_from}/trajectory.json")
    else:
        surface_pts = None
        if surface_path:
            from surfcli.runs.clouds import read_cloud

            surface_pts = read_cloud(surface_path, min_points=10).points
            inputs.append(surface_path)
        if rig_file is not None:
            inputs.append(rig_file)
        if run.exists() and run.capture_dir(name).exists() and not overwrite:
            raise InputError(f"capture '{name}' exists in {run.root}",
                             hint="choose another --name or pass --overwrite")
        # the camera is opened once the plan has passed the envelope (below)
        rig, depth_scale = RIGS["hardware"](config, rig_file=rig_file, execute=execute,
                                            surface_points=surface_pts, camera=False)
        config.settle_s = rig.robot.hw.settle_s
    planned = traj.to_base(poses, in_base, rig.base_T_scene)

    check = getattr(rig.robot, "check_path", None)
    try:
        if check is not None:  # refuse unreachable or colliding poses before anything moves
            check(planned @ inv(rig.tool_T_cam))
        if rig_name == "hardware" and not execute:
            _dry_run_report(rig, name, as_json, surface_path)
            return
        if rig_name == "hardware":
            from surfcli.rig.hardware import attach_camera

            depth_scale = attach_camera(rig)
    except BaseException:
        if rig_name == "hardware":
            rig.robot.close()
        raise

    run.ensure()
    with run.record("capture", cap.config_dict(config), seed=seed) as rec:
        for p in inputs:
            rec.input(p)
        try:
            with console.progress(f"capture {name}", len(planned)) as bar:
                if rig_name == "hardware":
                    with rig.robot.session():
                        result = cap.record(run, name, rig, planned, config, depth_scale,
                                            overwrite=overwrite, on_frame=lambda i: bar.advance())
                else:
                    result = cap.record(run, name, rig, planned, config, depth_scale,
                                        overwrite=overwrite, on_frame=lambda i: bar.advance())
        except BaseException as exc:
            partial = getattr(exc, "partial_capture", None)
            if partial is not None:  # hardware: the frames recorded so far are kept
                console.warn(f"capture {name} stopped after {partial.frames} of {len(planned)} "
                             f"frames; kept in {partial.path} (trajectory.json: complete "
                             f"false)")
                rig_path = write_json(run.rig_dir / "rig.json", "rig", 1, rig.describe())
                for f in [*partial.files, rig_path]:
                    rec.output(f)
                rec.results.update({**partial.summary(), "complete": False})
            raise
        finally:
            if rig_name == "hardware":
                rig.robot.close()
                close = getattr(rig.camera, "close", None)
                if close is not None:
                    close()
        rig_path = write_json(run.rig_dir / "rig.json", "rig", 1, rig.describe())
        cfg_path = run.write_config("capture", cap.config_dict(config))
        for f in [*result.files, rig_path, cfg_path]:
            rec.output(f)
        rec.results.update(result.summary())
    if as_json:
        console.emit_json(result.summary())
    else:
        console.emit(str(result.path))
    console.table(f"capture {name}", [("frames", result.frames), ("sensor", result.sensor),
                                      ("valid pixels", f"{100 * result.valid_fraction:.1f}%"),
                                      ("robot time", f"{result.seconds_robot:.1f} s"),
                                      ("folder", result.path)])



def _dry_run_report(rig, name: str, as_json: bool, surface_path) -> None:
    """What a hardware capture would do: the checked moves, nothing sent."""
    from surfcli import console

    arm = rig.robot
    plans = arm.last_plan
    if surface_path is None:
        console.warn("no --surface: the clearance from the patient is not checked (only the "
                     "workspace box, the joint limits and the controller's own limits); the "
                     "near-patient speed limits apply to every move")
    summary = {"dry_run": True, "capture": name, "robot": arm.name,
               "robot_host": arm.hw.robot_host, "moves": len(plans),
               "max_speed_m_s": max(p.speed_m_s for p in plans),
               "max_accel_m_s2": max(p.accel_m_s2 for p in plans),
               "near_patient_moves": sum(p.near_patient for p in plans),
               "min_clearance_m": None if surface_path is None else
               round(min(p.min_clearance_m for p in plans), 4),
               "sent": 0, "commands": [p.command() for p in plans]}
    if as_json:
        console.emit_json(summary)
    else:
        for p in plans:
            console.emit(p.command())
    console.table(f"capture {name}: dry run (nothing sent; add --execute to move)",
                  [(k, v) for k, v in summary.items() if k != "commands"])
