"""The ``eval`` stage: accuracy and coverage of a reconstruction against the scene's ground
truth (Filko Table 1, Tanks and Temples)."""

from __future__ import annotations

from dataclasses import dataclass, field

from surfcli.evaluation.accuracy import EvalConfig
from surfcli.stages.result import StageResult

TARGETS = ("auto", "subject", "wound")
INPUT_FRAMES = ("base", "scene")


@dataclass
class Config:
    """What ``eval`` compares with which ground truth (the metrics' settings are ``eval``)."""

    scene: str
    """Scene folder with the ground truth (the one the run captured)."""
    capture: str | None = None
    """Evaluate the composite of this capture (default: the run's only capture; for a run
    of ``nbv``, whose only recordings are its own, its fused model ``nbv/final.ply``)."""
    input: str | None = None
    """Evaluate this cloud file (PLY, PCD, NPZ) instead."""
    units: str = "m"
    """Length unit of the file given as input: m, or mm (converted to metres). A cloud whose
    extent or point spacing is implausible for its unit is refused, naming --units."""
    input_frame: str = "base"
    """Frame of ``input``: base (like every stage's output) or scene."""
    name: str | None = None
    """Result name: eval/NAME.json (default: the capture or file name)."""
    target: str = "auto"
    """Ground-truth surface: the subject meshes, the wound meshes, or auto (the wound when
    the scene has one)."""
    figure: bool = True
    """Draw eval/NAME.png."""
    eval: EvalConfig = field(default_factory=EvalConfig)
    """The metrics' settings (tau, coverage, ICP, sampling)."""


def run(run, config: Config) -> StageResult:
    """Evaluate the reconstruction; write ``eval/NAME.json`` (surfcli/eval@1) and NAME.png."""
    import json

    import numpy as np

    from surfcli import console
    from surfcli.errors import InputError
    from surfcli.evaluation.accuracy import evaluate_cloud, merge_meshes
    from surfcli.rig.sim.scene import load_scene
    from surfcli.runs import layout
    from surfcli.runs.jsonio import write_json
    from surfcli.runs.rundir import check_name
    from surfcli.stages.reconstruction import load_reconstruction

    cfg = config.eval
    if config.target not in TARGETS:
        raise InputError(f"unknown target {config.target!r}", hint="valid: " + ", ".join(TARGETS))
    if config.input_frame not in INPUT_FRAMES:
        raise InputError(f"input_frame must be base or scene, got {config.input_frame!r}")
    scene = load_scene(config.scene)  # cheap checks first: a missing ground truth fails here
    role = config.target if config.target != "auto" else \
        ("wound" if scene.by_role("wound") else "subject")
    targets = scene.by_role(role)
    if not targets:
        raise InputError(f"scene {scene.name!r} has no {role} mesh: no ground truth to "
                         "compare with", hint="roles in the scene: " +
                         ", ".join(sorted({m.role for m in scene.meshes})))
    others = [m for m in scene.meshes if m.role != role and not
              (role == "subject" and m.role == "wound")]
    if config.input is None:
        run.require()
    input_path, cfg = _nbv_default(run, config, cfg)
    rec = load_reconstruction(run, config.capture, input_path, cluster=False,
                              units=config.units)
    name = check_name(rec.name if config.name is None else config.name, "result name")
    warnings = list(rec.warnings)
    if not cfg.icp and input_path is not None and _is_nbv_model(run, input_path):
        # nbv/final.ply is in the frame of its first view, placed at the arm's reported pose
        warnings.append("nbv/final.ply is measured where the arm reported its first view, so "
                        "the errors include the arm's pose error (millimetres), not only the "
                        "reconstruction's; add --icp for the reconstruction's own accuracy "
                        "(docs/score.md)")
    for w in warnings:
        console.warn(w)

    # The truth lives in the scene frame; clouds in the base frame (docs/run-directory.md).
    pts = rec.cloud.points
    if not (input_path and config.input_frame == "scene"):
        base_T_scene = rec.base_T_scene if rec.base_T_scene is not None else np.eye(4)
        pts = (pts - base_T_scene[:3, 3]) @ base_T_scene[:3, :3]  # scene_T_base @ p
    run.ensure()
    files = []
    with run.record("eval", cfg.to_dict(), seed=cfg.seed) as r:
        for p in [*rec.inputs, f"{config.scene}/scene.json"]:
            r.input(p)
        result = evaluate_cloud(pts, merge_meshes([(m.vertices, m.triangles) for m in targets]),
                                [(m.vertices, m.triangles) for m in others], cfg)
        body = {"name": name, "input": rec.source, "scene": str(config.scene), "target": role,
                "target_meshes": [m.name for m in targets], "frame": "scene",
                **result.summary(), "warnings": warnings}
        out = write_json(run.path(layout.result(layout.EVAL_DIR, name)), "eval", 1, body)
        files.append(out)
        r.output(out)
        if config.figure:
            from surfcli.report.eval_figure import write_eval_figure

            files.append(write_eval_figure(
                result, run.path(layout.result(layout.EVAL_DIR, name, "png")),
                title=f"{name} vs {scene.name} ({role})"))
            r.output(files[-1])
        files.append(run.write_config("eval", cfg.to_dict()))
        r.output(files[-1])
        r.results.update({"fscore": result.fscore, "mean_error_m": result.accuracy_mean,
                          "coverage": result.coverage_tau})
    st = result.error_stats()
    mm = " / ".join(f"{st[k] * 1000:.3f}" for k in ("mean_m", "std_m", "rms_m", "max_m"))
    return StageResult(
        "eval", out, json.loads(out.read_text()),  # what the file says, to the byte
        f"eval {name} ({role})", [
            ("points evaluated", f"{len(result.points):,} of {result.n_input:,}"),
            ("error mean / std / RMS / max", mm + " mm"),
            ("share < 0.15 / 0.25 / 0.5 mm", " / ".join(f"{v:.1%}" for v in
                                                        st["share_under"].values())),
            (f"P / R / F at {cfg.tau_m * 1000:g} mm",
             f"{result.precision:.3f} / {result.recall:.3f} / {result.fscore:.3f}"),
            ("Chamfer (sum of means)", f"{result.chamfer_mean * 1000:.3f} mm"),
            ("coverage within tau / dense", f"{result.coverage_tau:.1%} / "
                                            f"{result.coverage_density:.1%}"),
            ("file", out)],
        files=files, warnings=warnings)


def _is_nbv_model(run, path: str) -> bool:
    """Whether ``path`` is the run's own ``nbv/final.ply``."""
    from pathlib import Path

    from surfcli.runs import layout

    final = run.path(layout.NBV_FINAL)
    return final.is_file() and Path(path).resolve() == final.resolve()


def _nbv_default(run, config: Config, cfg: EvalConfig) -> tuple[str | None, EvalConfig]:
    """The cloud ``eval`` reads and its metrics' settings: ``nbv/final.ply`` when no capture
    or file is named and the run's only recordings are nbv's (none in simulation, the
    ``nbv`` capture on hardware); for that fused model the density requirement is scaled to
    its voxels (``EvalConfig.density_voxel_m``, the nbv config's ``final_voxel_m``)."""
    import dataclasses
    import json

    from surfcli.errors import InputError
    from surfcli.runs import layout

    final = run.path(layout.NBV_FINAL)
    path = config.input
    if path is None and config.capture is None and final.is_file() and \
            set(run.captures()) <= {"nbv"}:
        path = str(final)
    if path is None or not _is_nbv_model(run, path):
        return path, cfg
    voxel = 0.001
    cpath = run.config_path("nbv")
    if cpath.is_file():
        try:
            voxel = float(json.loads(cpath.read_text())["config"]["final_voxel_m"])
        except (ValueError, KeyError, TypeError) as exc:
            raise InputError(f"{cpath}: not an nbv config ({type(exc).__name__}: {exc})",
                             hint="re-run 'surfcli nbv', or pass --input FILE") from None
    if cfg.density_voxel_m is None:
        cfg = dataclasses.replace(cfg, density_voxel_m=voxel)
    return path, cfg
