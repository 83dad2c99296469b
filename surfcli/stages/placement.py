"""The ``plan-placement`` stage: where to put the robot so the RUS sweep reaches the region.

Candidate bases are the current placement (the rig file's, or the robot's default) moved on
a grid along the table (scene x) and across it (scene y), same height and yaw. From each,
constant sweeps over the region (localize's line, cut to the clinical region by
``rus.sweep_extent``) are checked on the robot model, IK + joint limits + self-collision +
collision with the scene and the patient (``robot.reachability.check_poses``), from the
lowest height of the optimisation's range upward: a placement reaches when the sweep at the
lowest height and at ``lowest + min_span_m`` are reachable, and its reachable range is the
highest constant height it reaches. A base inside the subject's footprint (plus
``keep_out_m``) is not a candidate.

The proposal is the current placement when it reaches, else the reaching candidate nearest
to it (the smallest move), and is written as a rig file (``placement/rig.json``) the user
adopts with ``--rig-file``. When none reaches, exit 1 naming the candidate that came
nearest (the largest share of the region's poses reached at the lowest height): the plan
is never reported as complete when it is not.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from surfcli.rus.sweep_extent import RegionConfig
from surfcli.stages.result import StageResult

PLACEMENT_JSON = "placement/placement.json"
PLACEMENT_RIG = "placement/rig.json"


@dataclass
class Config:
    """What ``plan-placement`` checks and where it looks."""

    robot: str = "ur3e"
    """Robot model (the RUS paper's UR3e); the rig file's robot when one is given."""
    sensor: str = "d435i"
    """Sensor (its minimum range is the optimisation's lowest height; its housing is
    collision-checked)."""
    scene: str | None = None
    """Scene folder for the collision check (sim); without it IK, limits and self-collision
    only."""
    rig_file: str | None = None
    """Rig file whose placement is the current one (hand-eye, limits and clearance are kept
    in the proposal); default: the robot's default rig."""
    extent: str = "region"
    """What must be reachable: region (the clinical region) or subject (localize's whole
    sweep)."""
    region: RegionConfig = field(default_factory=RegionConfig)
    """The clinical region (side, fold, margins)."""
    height_range_m: tuple[float, float] | None = None
    """Lowest and highest camera height above the subject's top, m; default the
    optimisation's: [sensor min range, + 0.18 m] (rus/sweep_trajectory.py)."""
    min_span_m: float = 0.08
    """A placement reaches when constant sweeps at the lowest height and this much higher
    are reachable (room for the optimisation's profile)."""
    step_m: float = 0.04
    """Spacing of the checked poses along the sweep (the scan's sweep step)."""
    grid_m: float = 0.05
    """Spacing of the candidate bases."""
    along_m: float = 0.45
    """Candidates up to this far along the table from the current base (both ways)."""
    across_m: float = 0.20
    """Candidates up to this far across the table from the current base (both ways)."""
    keep_out_m: float = 0.10
    """No base within this distance of the subject's footprint (localize's hull)."""


def run(run, config: Config) -> StageResult:
    """Propose a base placement; write ``placement/`` (table + rig file) or exit 1."""
    import math

    import numpy as np

    from surfcli import console
    from surfcli.errors import InputError, NoAnswerError
    from surfcli.robot.rigfile import FREE, default_rig, load_rig_file
    from surfcli.runs import layout
    from surfcli.rus.localize_frame import capture_base_T_scene, ends_in_scene, hull_in_scene
    from surfcli.stages.region import localize_output, run_region

    if config.extent not in ("region", "subject"):
        raise InputError(f"extent must be region or subject, got {config.extent!r}")
    for k in ("min_span_m", "step_m", "grid_m"):
        if not getattr(config, k) > 0:
            raise InputError(f"{k} must be > 0")
    if config.along_m < 0 or config.across_m < 0 or config.keep_out_m < 0:
        raise InputError("along_m, across_m and keep_out_m must be >= 0")
    config.region.check()
    rig = load_rig_file(config.rig_file) if config.rig_file else default_rig(config.robot,
                                                                            config.sensor)
    if rig.robot == FREE:
        raise InputError("a free mount reaches everywhere: there is no placement to plan",
                         hint="give --robot ur3e, ur5e or ur10e")
    loc = localize_output(run)
    base_T_scene_loc = capture_base_T_scene(run, loc)
    if config.extent == "region":
        region, ends = run_region(run, loc, base_T_scene_loc, config.region)
        if ends is None:
            raise NoAnswerError("no clinical region: the legs cannot be told apart in "
                                "localize's subject", hint="use --extent subject")
        what = f"the clinical region ({region.length_m:.2f} m of {region.subject_length_m:.2f})"
    else:
        ends = ends_in_scene(loc["start"], loc["end"], base_T_scene_loc)
        what = f"the whole subject ({loc['sweep_length_m']:.2f} m)"
    hull = hull_in_scene(loc.get("hull"), float(loc["start"][2]), base_T_scene_loc)
    scene = None
    if config.scene:
        from surfcli.rig.sim.scene import load_scene

        scene = load_scene(config.scene)
    lo, hi = _height_range(config)
    z_ref = float(max(ends[0][2], ends[1][2]))
    cands = candidate_bases(rig.base_T_scene, config.grid_m, config.along_m, config.across_m)
    if hull is not None:
        from surfcli.geometry.hull import in_hull_xy

        cands = [T for T in cands
                 if not in_hull_xy(np.linalg.inv(T)[None, :2, 3], hull, config.keep_out_m)[0]]
    current = np.linalg.inv(rig.base_T_scene)[:3, 3]
    from dataclasses import asdict

    # the record times the checks too (they are the step's work; before, its run.json
    # seconds covered only the writing: 0.01 s of a 1.4 s step)
    with run.record("plan-placement", asdict(config)) as rec:
        rec.input(run.path(layout.LOCALIZE_JSON))
        collider = rig.collider(scene) if scene is not None else None
        rows = []
        with console.progress("placements", len(cands)) as bar:
            for T in cands:
                rows.append(check_placement(rig, T, collider, ends, z_ref, lo, hi, config))
                bar.advance()
        for r in rows:
            r["move_m"] = round(math.dist(r["base_xy"], current[:2]), 4)
        ok = [r for r in rows if r["reaches"]]
        cur = next((r for r in rows if r["move_m"] < 1e-9), None)
        body = {"robot": rig.robot, "extent": config.extent, "what": what,
                "start": list(map(float, ends[0])), "end": list(map(float, ends[1])),
                "height_range_m": [lo, hi], "min_span_m": config.min_span_m,
                "current_base_xy": current[:2].tolist(), "candidates": rows}
        out = _write(run, rig, rows, ok, cur, body, what, lo, config, rec)
    return out


def _write(run, rig, rows, ok, cur, body, what, lo, config, rec) -> StageResult:
    """Choose, write placement/ and return the result (or raise NoAnswerError)."""
    import numpy as np

    from surfcli import console
    from surfcli.errors import NoAnswerError
    from surfcli.robot.rigfile import save_rig_file
    from surfcli.runs.jsonio import write_json

    hi = body["height_range_m"][1]
    table = run.path(PLACEMENT_JSON)
    if not ok:
        best = max(rows, key=lambda r: (r["reached_at_lowest"], r["height_max_m"] or 0.0,
                                        -r["move_m"]))
        body.update(status="unreachable", nearest=best)
        rec.output(write_json(table, "placement", 1, body))
        stale = run.path(PLACEMENT_RIG)
        if stale.exists():  # an earlier proposal must not pass for this run's answer
            stale.unlink()
        got = (f"reaches constant sweeps {lo:.2f}-{best['height_max_m']:.2f} m"
               if best["height_max_m"] is not None else
               f"reaches {100 * best['reached_at_lowest']:.0f} % of the sweep's poses at "
               f"{lo:.2f} m")
        raise NoAnswerError(
            f"no placement of the {rig.robot} reaches {what} at {lo:.2f}-"
            f"{lo + config.min_span_m:.2f} m above the subject; nearest: base at x = "
            f"{best['base_xy'][0]:+.2f}, y = {best['base_xy'][1]:+.2f} m (scene frame) {got}",
            hint="a larger arm (--robot ur5e), a narrower region, or move the table")
    if cur is not None and cur["reaches"]:
        pick, status = cur, "current placement reaches"
    else:
        pick = min(ok, key=lambda r: (r["move_m"], -r["height_max_m"]))
        status = "move the robot"
    rig.base_T_scene = np.asarray(pick["base_T_scene"], float)
    rig_path = save_rig_file(rig, run.path(PLACEMENT_RIG))
    body.update(status=status, proposal=pick, rig_file=str(rig_path))
    write_json(table, "placement", 1, body)
    for f in (rig_path, table):
        rec.output(f)
    rec.results.update({"status": status, "base_xy": pick["base_xy"],
                        "move_m": pick["move_m"]})
    b = pick["base_xy"]
    line = (f"put the {rig.robot} base at x = {b[0]:+.3f} m, y = {b[1]:+.3f} m (scene frame: "
            f"table top, x toward the feet), {pick['move_m']:.3f} m from the current placement")
    console.info(line)
    rows_out = [("status", status), ("region", what),
                ("heights", f"{lo:.2f}-{hi:.2f} m above the subject's top"),
                ("candidates", f"{len(rows)} checked, {len(ok)} reach"),
                ("proposal", line),
                ("reaches", f"constant sweeps {lo:.2f}-{pick['height_max_m']:.2f} m"),
                ("rig file", str(rig_path))]
    return StageResult("plan-placement", rig_path,
                       {k: v for k, v in body.items() if k != "candidates"} |
                       {"candidates_checked": len(rows), "candidates_reaching": len(ok),
                        "instruction": line},
                       "plan-placement", rows_out, files=[rig_path, table])


def _height_range(config: Config) -> tuple[float, float]:
    import math

    from surfcli.errors import InputError
    from surfcli.rig.sim.sensors import get_sensor
    from surfcli.rus.optimize import PAPER_SPAN_M

    if config.height_range_m is not None:
        lo, hi = (float(v) for v in config.height_range_m)
        if not 0 < lo < hi:
            raise InputError(f"height range must be 0 < LO < HI, got {lo},{hi}")
        return lo, hi
    lo = math.ceil(get_sensor(config.sensor).min_range * 100) / 100
    return lo, round(lo + PAPER_SPAN_M, 4)


def candidate_bases(base_T_scene, grid_m: float, along_m: float, across_m: float) -> list:
    """``base_T_scene`` (4, 4) of each candidate: the current base moved by (dx, dy) on the
    grid in the scene frame (same height and yaw), nearest first."""
    import numpy as np

    scene_T_base = np.linalg.inv(np.asarray(base_T_scene, float))
    nx, ny = int(round(along_m / grid_m)), int(round(across_m / grid_m))
    offs = [(i * grid_m, j * grid_m) for i in range(-nx, nx + 1) for j in range(-ny, ny + 1)]
    offs.sort(key=lambda d: (d[0] ** 2 + d[1] ** 2, d))
    out = []
    for dx, dy in offs:
        T = scene_T_base.copy()
        T[0, 3] += dx
        T[1, 3] += dy
        out.append(np.linalg.inv(T))
    return out


def check_placement(rig, base_T_scene, collider, ends, z_ref: float, lo: float, hi: float,
                    config: Config) -> dict:
    """Reachability of constant sweeps over ``ends`` from the base ``base_T_scene``: the
    share of poses reached at ``lo``, whether ``lo + min_span_m`` is reached and the
    highest constant height reached (0.01 m steps)."""
    import numpy as np

    from surfcli.robot.reachability import check_poses
    from surfcli.rus.sweep_trajectory import plan_sweep

    model, body = rig.model(), rig.sensor_body()

    def reach(h):
        plan = plan_sweep([h, 0, 0, 0, 0], ends[0][:2], ends[1][:2], z_ref, config.step_m,
                          (lo, max(hi, h)))
        r = check_poses(model, base_T_scene @ plan.scene_T_cam, rig.tool_T_cam, collider,
                        base_T_scene, sensor=body)
        return float(r.ok.mean())

    at_lo = reach(lo)
    h_max = None
    if at_lo == 1.0:
        h_need = lo + config.min_span_m
        if reach(h_need) == 1.0:      # then search above it, else below it
            h_max = h_need
            heights = np.arange(hi, h_need, -0.01)
        else:
            h_max = lo
            heights = np.arange(h_need - 0.01, lo, -0.01)
        for h in heights:
            if reach(float(h)) == 1.0:
                h_max = float(h)
                break
    reaches = h_max is not None and h_max >= lo + config.min_span_m - 1e-9
    scene_T_base = np.linalg.inv(base_T_scene)
    return {"base_xy": [round(float(v), 4) for v in scene_T_base[:2, 3]],
            "base_T_scene": np.asarray(base_T_scene, float).tolist(),
            "reached_at_lowest": round(at_lo, 4), "reaches": reaches,
            "height_max_m": None if h_max is None else round(h_max, 4)}
