"""The ``nbv`` stage: automatic wound recording by next-best-view (Filko et al. §4-§6).

Detect the wound, record, align, classify, hypothesise, plan, repeat (``surfcli.nbv.loop``),
writing each cycle as it ends. On the hardware rig every view is checked against the rig
file's safety envelope; without ``execute`` the survey view's plan is the result (a dry
run: nothing is sent, nothing is written).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from surfcli.nbv.loop import NbvConfig
from surfcli.stages.result import StageResult

RIGS = ("sim", "hardware")


@dataclass
class Config:
    """Where ``nbv`` records (the rig) and how it plans (``nbv``)."""

    rig: str = "sim"
    """sim: ray-cast the sensor over ``scene``; hardware: the UR arm and camera of
    ``rig_file`` behind its safety envelope (a dry run without ``execute``;
    docs/hardware.md)."""
    scene: str | None = None
    """Simulated scene folder (e.g. from 'surfcli sim phantom wound-pressure'); required
    with the sim rig."""
    rig_file: str | None = None
    """Robot placement (surfcli/rigfile@1); default the wound-job placement
    (surfcli/nbv/rigs.py), not the RUS one. Hardware rig: the rig file with 'hardware' and
    'envelope' blocks (required)."""
    execute: bool = False
    """hardware: move the arm and record. Without it a hardware nbv is a dry run: it plans
    and checks the first (survey) view and sends nothing."""
    nbv: NbvConfig = field(default_factory=NbvConfig)
    """The loop's settings; its ``seed`` seeds every random process (k-means, RANSAC, the
    rig's noise)."""
    figure: bool = True
    """Draw each cycle's cycle.png (point classes, DPlanes, hypotheses)."""


def run(run, config: Config) -> StageResult:
    """Record the wound by next-best-view; write ``nbv/`` (or, for a hardware dry run,
    return the survey view's plan and write nothing). Exit 1 (after writing what was
    recorded) when no wound is found, nothing is reachable or the scanner returns
    nothing."""
    import copy
    import time
    from pathlib import Path

    import numpy as np

    from surfcli import console
    from surfcli.errors import InputError
    from surfcli.measure.bedcheck import bed_check
    from surfcli.nbv.loop import run_nbv
    from surfcli.nbv.rigs import WOUND_BASE_XYZ, RecordingRig, wound_rig_file
    from surfcli.rig.capture import CaptureConfig
    from surfcli.rig.registry import build_sim
    from surfcli.rig.sim.scene import load_scene
    from surfcli.runs import layout
    from surfcli.runs.atomic import atomic_path
    from surfcli.runs.clouds import write_cloud
    from surfcli.runs.frames import write_frame
    from surfcli.runs.jsonio import write_json

    cfg = copy.deepcopy(config.nbv)
    rig_name, scene_dir, rig_file = config.rig, config.scene, config.rig_file
    if rig_name not in RIGS:
        raise InputError(f"unknown rig {rig_name!r}", hint="valid: " + ", ".join(RIGS))
    if cfg.max_views < 1:
        raise InputError("--max-views must be >= 1")
    cfg.frontier.seed = cfg.dplane.seed = cfg.seed  # one seed for every random process
    hw_rf = None
    if rig_name == "hardware":
        from surfcli.rig.hardware import load_hardware_rig_file, planning_sensor

        hw_rf = load_hardware_rig_file(rig_file)  # exit 2 without envelope, before connecting
        cfg.robot, cfg.sensor = hw_rf.robot, planning_sensor(hw_rf, cfg.sensor)
    else:
        if config.execute:
            raise InputError("--execute goes with --rig hardware")
        if not scene_dir:
            raise InputError("--rig sim needs --scene DIR", hint="make one with 'surfcli sim "
                             "phantom wound-pressure'")
    if hw_rf is not None and not config.execute:
        return _dry_run(rig_file, cfg)
    sensor = cfg.sensor
    scene = load_scene(scene_dir) if hw_rf is None else None
    run.ensure()
    out = run.stage_dir("nbv")
    out.mkdir(parents=True, exist_ok=True)
    robot = cfg.robot.lower()
    if rig_file is None:
        if robot not in WOUND_BASE_XYZ:
            raise InputError(f"unknown robot {robot!r}", hint="valid: " +
                             ", ".join(WOUND_BASE_XYZ))
        rig_file = wound_rig_file(robot, sensor, run.rig_dir)
    files: list[Path] = []
    hw_rig = rec_rig = sensor_model = None
    if hw_rf is None:
        cap = CaptureConfig(sensor=sensor, robot=robot, seed=cfg.seed)
        rig, depth_scale = build_sim(cap, scene=scene, rig_file=rig_file)
    else:
        hw_rig, depth_scale, sensor_model = _open_hardware(rig_file, cfg)
        rig = rec_rig = RecordingRig(hw_rig, run, "nbv", depth_scale)

    def write_cycle(c):
        run.path(layout.nbv_cycle(c.index)).mkdir(parents=True, exist_ok=True)
        path = lambda name: run.path(layout.nbv_cycle(c.index, name))  # noqa: E731
        files.append(write_frame(path(layout.NBV_CYCLE_RECORDING), c.frame,
                                 depth_scale=depth_scale))
        pc = c.point_classes
        with atomic_path(path(layout.NBV_CYCLE_CLASSES)) as tmp:
            np.savez_compressed(tmp, points=pc["points"], classes=pc["classes"],
                                recording=pc["recording"],
                                class_names=np.array(["core", "outlier", "frontier", "edge"]))
        files.append(path(layout.NBV_CYCLE_CLASSES))
        files.append(write_json(path(layout.NBV_CYCLE_DPLANES), "nbv-dplanes", 1,
                                {"dplanes": [p.to_dict() for p in c.dplanes],
                                 "rejected_clusters": c.dplanes_rejected}))
        plan = c.plan
        files.append(write_json(path(layout.NBV_CYCLE_HYPOTHESES), "nbv-hypotheses", 1, {
            "cycle": c.index, "recorded_at": c.base_T_cam_planned, "aligned_pose": c.base_T_cam,
            "why_this_view": c.why, "classes": c.classes, "edge_pixels": c.n_edge_pixels,
            "alignment": c.alignment, "seconds": c.seconds,
            "hypotheses": [h.to_dict() for h in c.hypotheses],
            "next": None if plan is None else {
                "base_T_cam": plan.base_T_cam, "hypothesis": plan.chosen,
                "via_sphere_slice": plan.via_sphere, "why": plan.why, "tried": plan.tried,
                "sphere_candidates": plan.sphere_candidates, "counts": plan.counts,
                "stop": plan.stop}}))
        if config.figure:
            from surfcli.report.nbv_figure import draw_cycle_figure

            files.append(draw_cycle_figure(c, c.voi, path(layout.NBV_CYCLE_FIGURE)))
        else:
            path(layout.NBV_CYCLE_FIGURE).unlink(missing_ok=True)  # not a stale one
        console.info(f"nbv cycle {c.index}: {c.classes['frontier']} frontier, "
                     f"{c.classes['edge']} edge points, {len(c.dplanes)} DPlanes, "
                     f"{len(c.hypotheses)} hypotheses; next: "
                     f"{'stop' if plan is None or plan.base_T_cam is None else plan.why}")

    t0 = time.perf_counter()
    with run.record("nbv", {**cfg.to_dict(), "robot": robot, "sensor": sensor,
                            "rig_file": str(rig_file), "rig": rig_name}, seed=cfg.seed) as rec:
        if scene_dir:
            rec.input(f"{scene_dir}/scene.json")
        rec.input(rig_file)
        if hw_rig is None:
            result = run_nbv(rig, cfg, on_cycle=write_cycle, on_step=console.info,
                             depth_scale=depth_scale, bed_check=bed_check)
        else:
            from surfcli.rig.hardware.session import hardware_session

            try:  # stop program on a signal or failure, arm and camera closed (the session);
                # nbv keeps its own recording and writes its rig record at the end
                with hardware_session(hw_rig, run, rec, "nbv", write_rig=False):
                    result = run_nbv(rig, cfg, sensor=sensor_model, on_cycle=write_cycle,
                                     on_step=console.info, depth_scale=depth_scale,
                                     bed_check=bed_check)
            except BaseException as exc:
                files.append(rec_rig.finish(f"{type(exc).__name__}: {exc}"))
                console.warn(f"nbv stopped after {len(rec_rig.entries)} frames; kept in "
                             f"{rec_rig.folder} (trajectory.json: complete false)")
                for f in [*rec_rig.files, *files]:
                    rec.output(f)
                raise
            files.extend([*rec_rig.files, rec_rig.finish(None)])
        if result.survey_frame is not None:  # the detection view, kept also on failure
            files.append(write_frame(run.path(layout.NBV_SURVEY), result.survey_frame,
                                     depth_scale=depth_scale))
        if result.cycles:
            final = result.final_cloud(cfg.final_voxel_m)
            files.append(write_cloud(run.path(layout.NBV_FINAL), final))
            files.append(write_json(run.path(layout.NBV_TRANSFORMS), "nbv-transforms", 1, {
                "frame": "base", "recordings": [{"index": i, "base_T_cam": T,
                                                 "reported_base_T_cam": c.frame.base_T_cam}
                                                for i, (c, T) in enumerate(
                                                    zip(result.cycles, result.base_T_cam))]}))
        summary = {**result.summary(), "robot": robot, "sensor": sensor,
                   "wall_seconds": round(time.perf_counter() - t0, 3)}
        files.append(write_json(run.path(layout.NBV_SUMMARY), "nbv-summary", 1, summary))
        # As capture does: the rig (sensor, arm, base_T_scene) that made every recording, so
        # that eval and other readers of base-frame clouds can place them in the scene.
        files.append(write_json(run.path(layout.RIG), "rig", 1, rig.describe()))
        files.append(run.write_config("nbv", cfg.to_dict()))
        for f in files:
            rec.output(f)
        rec.results.update({"views": result.views, "stop_reason": result.stop_reason,
                            "robot": robot, "sensor": sensor, "failure": result.failure})
    # a failed loop (no wound, nothing reachable, an empty recording) has written what it
    # recorded and its summary; it is still exit 1
    result.raise_if_failed()
    return StageResult("nbv", run.path(layout.NBV_SUMMARY), summary, "nbv", [
        ("views", result.views), ("stop", result.stop_reason),
        ("completeness", result.completeness),
        ("path length", f"{result.path_length_m:.3f} m"),
        ("time", f"{result.seconds:.1f} s"), ("folder", out)], files=files)


def _dry_run(rig_file, config) -> StageResult:
    """Plan and check the first (survey) view on the hardware arm; nothing is sent, the
    camera stays shut, nothing is written. Later views depend on the recorded data."""
    import numpy as np

    from surfcli import console
    from surfcli.nbv.rigs import build_nbv_hardware, plan_survey

    rig = build_nbv_hardware(rig_file, execute=False)
    try:
        T, move = plan_survey(rig, config)
        envelope = rig.robot.arm.envelope_summary(), rig.robot.arm.envelope_rows()
    finally:
        rig.robot.close()
    scene_T_cam = np.linalg.inv(rig.base_T_scene) @ T
    summary = {"dry_run": True, "sent": 0, "robot": rig.robot.name,
               "robot_host": rig.robot.hw.robot_host, "views_planned": 1,
               "max_views": config.max_views,
               "survey_camera_xyz_scene_m": np.round(scene_T_cam[:3, 3], 4).tolist(),
               "survey_base_T_cam": T, "command": move.command(),
               "speed_m_s": move.speed_m_s, "accel_m_s2": move.accel_m_s2,
               "near_patient": move.near_patient,
               "note": "later views depend on the recorded data: each is checked against the "
                       "envelope when the loop chooses it (--execute)",
               "envelope": envelope[0]}
    warning = ("nbv --rig hardware: no patient surface before the first recording: the "
               "clearance is not checked (the workspace box, the joint limits and the "
               "controller's own limits are); the near-patient speed limits apply to every "
               "move")
    console.warn(warning)
    return StageResult("nbv", None, summary,
                       "nbv: dry run of the survey view (nothing sent; add --execute to move)",
                       [(k, v) for k, v in summary.items()
                        if k not in ("survey_base_T_cam", "command", "envelope")]
                       + [(f"envelope: {k}", v) for k, v in envelope[1]],
                       lines=[move.command()], warnings=[warning])


def _open_hardware(rig_file, config):
    """The executing hardware rig, its survey view checked before the camera is opened;
    returns (rig, depth scale, sensor model for the planner: the camera's intrinsics and
    resolution, the working range of ``config.sensor``)."""
    from types import SimpleNamespace

    from surfcli.nbv.rigs import build_nbv_hardware, plan_survey
    from surfcli.rig.hardware import attach_camera
    from surfcli.rig.sim.sensors import get_sensor

    rig = build_nbv_hardware(rig_file, execute=True)
    try:
        plan_survey(rig, config)  # refused: exit 3 before the camera opens or anything moves
        depth_scale = attach_camera(rig)
    except BaseException:
        rig.robot.close()
        raise
    cam = rig.camera
    ref = getattr(cam, "sensor", None)
    if not hasattr(ref, "min_range"):
        ref = get_sensor(config.sensor)
    model = SimpleNamespace(name=cam.name, K=cam.K, width=cam.width, height=cam.height,
                            min_range=float(getattr(cam, "min_range", ref.min_range)),
                            max_range=float(getattr(cam, "max_range", ref.max_range)))
    return rig, depth_scale, model

