"""The ``localize`` stage: the subject and the sweep's start and end points (RUS §III-C, D)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from surfcli.rus.localize import LocalizeConfig
from surfcli.stages.result import StageResult

SWEEP_HEIGHT_M = 0.265
"""Height of the sweep in ``localize/sweep.json`` above the subject's top: the paper's
constant 26.5 cm (RUS §IV-A, Table I)."""


@dataclass
class Config:
    """What ``localize`` reads and how it clusters (the clustering's settings are
    ``localize``)."""

    capture: str | None = None
    """Capture under RUN_DIR/captures/ to localize in (default: the only one)."""
    input: str | None = None
    """A coloured cloud (.ply, .pcd, .npz) instead of a capture."""
    units: str = "m"
    """Length unit of the file given as input: m, or mm (converted to metres). A cloud whose
    extent or point spacing is implausible for its unit is refused, naming --units."""
    frames: str = "first"
    """With a capture: ``first`` frame (the paper's single instance cloud, §III-C) or
    ``all`` frames back-projected into the base frame and merged."""
    input_frame: str = "camera"
    """With a file: it is a ``camera`` cloud (z forward; the result is then in the support
    frame of its supporting plane) or already in the ``base`` frame (z up)."""
    sweep_height_m: float = SWEEP_HEIGHT_M
    """Camera height above the subject's top of the sweep written to localize/sweep.json
    (base-frame results only), m."""
    sweep_step_m: float = 0.02
    """Spacing of the poses of localize/sweep.json along the path, m."""
    localize: LocalizeConfig = field(default_factory=LocalizeConfig)
    """Clustering and subject selection (Eq. 1)."""
    figure: bool = True
    """Draw localize/localize.png (matplotlib, several seconds). Without it ``report``
    draws the same figure from clusters.ply and localize.json."""


def run(run, config: Config) -> StageResult:
    """Cluster the cloud, select the subject (Eq. 1) and write ``localize/``."""
    import numpy as np

    from surfcli import console
    from surfcli.errors import InputError
    from surfcli.runs import layout
    from surfcli.runs.clouds import read_cloud, write_cloud
    from surfcli.runs.jsonio import write_json
    from surfcli.rus.localize import localize_cloud

    cfg = config.localize
    if config.capture and config.input:
        raise InputError("give either --capture or --input, not both")
    if config.frames not in ("first", "all"):
        raise InputError(f"frames must be first or all, got {config.frames!r}")
    if config.input_frame not in ("camera", "base"):
        raise InputError(f"input_frame must be camera or base, got {config.input_frame!r}")
    # Load the input before touching the run directory.
    inputs: list[Path] = []
    base_T_scene = None
    if config.input:
        cloud = read_cloud(config.input, units=config.units)
        base_T_cloud = np.eye(4) if config.input_frame == "base" else None
        inputs.append(Path(config.input))
        source = {"kind": "file", "path": str(Path(config.input).resolve()),
                  "input_frame": config.input_frame}
    else:
        run.require()
        cloud, base_T_cloud, files, source, base_T_scene = _load_capture(run, config.capture,
                                                                         config.frames)
        inputs += files

    from surfcli.rus.localize import check_cloud

    checked = check_cloud(cloud, cfg)  # refused before the run directory is touched
    run.ensure()
    with run.record("localize", cfg.to_dict(), seed=cfg.seed) as rec:
        for p in inputs:
            rec.input(p)
        console.info(f"localize: {len(cloud):,} points from {source.get('path') or source}")
        result = localize_cloud(checked, base_T_cloud, cfg)
        summary = result.summary()
        body = {"source": source, **summary, "config": cfg.to_dict()}
        files = [write_cloud(run.path(layout.LOCALIZE_CLUSTERS), result.cloud()),
                 write_cloud(run.path(layout.LOCALIZE_SUBJECT), result.subject),
                 write_json(run.path(layout.LOCALIZE_JSON), "localize", 1, body),
                 run.write_config("localize", cfg.to_dict())]
        if config.figure:
            from surfcli.report.localize_figure import draw_localize_figure

            files.insert(3, draw_localize_figure(result, run.path(layout.LOCALIZE_FIGURE)))
        else:
            run.path(layout.LOCALIZE_FIGURE).unlink(missing_ok=True)  # not a stale one
        if result.frame == "base":
            files.append(_write_sweep(run.path(layout.LOCALIZE_TRAJECTORY), result,
                                      base_T_scene if base_T_scene is not None else np.eye(4),
                                      config.sweep_height_m, config.sweep_step_m))
        for f in files:
            rec.output(f)
        rec.results.update({"frame": result.frame, "start": result.start.tolist(),
                            "end": result.end.tolist(), "n_clusters": result.n_clusters,
                            "subject_points": int(result.subject_mask.sum())})
    out = run.path(layout.LOCALIZE_JSON)
    fmt = lambda v: "(" + ", ".join(f"{x:.3f}" for x in v) + ")"  # noqa: E731
    rows = [("frame", result.frame),
            ("points", f"{len(cloud):,} -> {len(result.points):,} after "
                       f"{cfg.voxel_m * 1000:g} mm voxels"),
            ("clusters", result.n_clusters),
            ("subject", f"cluster {result.subject_label}, "
                        f"{int(result.subject_mask.sum()):,} points"),
            ("start", fmt(result.start)), ("end", fmt(result.end)),
            ("sweep length", f"{result.sweep_length:.3f} m"), ("folder", out.parent)]
    if result.frame == "base":
        rows.append(("sweep", f"{run.path(layout.LOCALIZE_TRAJECTORY)} "
                              f"({config.sweep_height_m:g} m above the top)"))
    warnings = []
    if cfg.endpoint_veil_deg is not None:
        if result.endpoint_veil_points is None:
            warnings.append("endpoint veil rule not applied: the cloud is in the base frame "
                            "or merged from several frames, so it has no single viewpoint")
            console.warn(f"localize: {warnings[-1]}")
        else:
            rows.append(("endpoint veil", f"{result.endpoint_veil_points:,} points left out "
                                          "of the hull"))
    return StageResult("localize", out,
                       {**summary, "source": source, "files": {f.name: str(f) for f in files}},
                       "localize", rows, files=files, warnings=warnings)


def _write_sweep(path: Path, result, base_T_scene, height_m: float, step_m: float) -> Path:
    """localize/sweep.json: a straight sweep from start to end ``height_m`` above the
    subject's top, in the scene frame of the capture (``capture --trajectory`` takes it)."""
    import numpy as np

    from surfcli.rig.trajectory import TRAJ_KIND, TRAJ_VERSION, sweep_poses
    from surfcli.runs.jsonio import write_json
    from surfcli.rus.localize_frame import ends_in_scene

    ends = np.stack(ends_in_scene(result.start, result.end, base_T_scene))
    z_top = float(ends[:, 2].max())
    poses = sweep_poses(ends[0, :2], ends[1, :2], z_top + height_m, step_m)
    body = {"frame": "scene", "units": "m", "base_T_scene": base_T_scene,
            "source": "localize: start to end, "
                      f"{height_m:g} m above the subject's top (z = {z_top:.4f} m)",
            "poses": [{"index": i, "scene_T_cam": T} for i, T in enumerate(poses)]}
    return write_json(path, TRAJ_KIND, TRAJ_VERSION, body)


def _load_capture(run, name, frames):
    """The capture's first frame as a camera cloud with its ``base_T_cam``, or every frame
    back-projected into the base frame and merged (with the identity transform); also the
    capture's ``base_T_scene``."""
    import numpy as np

    from surfcli import console
    from surfcli.rig.replay import ReplaySource
    from surfcli.runs import layout
    from surfcli.runs.clouds import Cloud
    from surfcli.runs.frames import read_frame
    from surfcli.runs.jsonio import read_base_T_scene

    name = run.choose_capture(name)
    src = ReplaySource(run.capture_dir(name))
    n = 1 if frames == "first" else len(src.entries)
    traj = src.dir / layout.TRAJECTORY
    files = [traj] + [src.dir / e["file"] for e in src.entries[:n]]
    source = {"kind": "capture", "capture": name, "frames": frames, "n_frames": n,
              "path": str(src.dir)}
    base_T_scene = read_base_T_scene(traj, "trajectory")
    if frames == "first":
        f = src.frame(0)
        pts, col = f.points_cam()
        return Cloud(pts, col), f.base_T_cam, files, source, base_T_scene
    parts_p, parts_c = [], []
    with console.progress(f"read {name}", n) as bar:
        for i in range(n):
            p, c = read_frame(src.dir / src.entries[i]["file"]).points_base()
            parts_p.append(p)
            parts_c.append(c)
            bar.advance()
    return (Cloud(np.concatenate(parts_p), np.concatenate(parts_c)), np.eye(4), files, source,
            base_T_scene)
