"""``surfcli plan-placement``: where to put the robot so the RUS sweep reaches the region."""

from __future__ import annotations

import click

from surfcli.cli.options import field_option, json_option, print_result
from surfcli.robot.models import ROBOTS
from surfcli.rus.sweep_extent import RegionConfig
from surfcli.stages.placement import Config


@click.command("plan-placement")
@click.argument("run_dir", type=click.Path(file_okay=False))
@field_option(Config, "robot", "--robot", type=click.Choice(list(ROBOTS), case_sensitive=False))
@field_option(Config, "scene", "--scene", type=click.Path(file_okay=False))
@field_option(Config, "rig_file", "--rig-file", type=click.Path(dir_okay=False))
@field_option(Config, "extent", "--extent", type=click.Choice(["region", "subject"]))
@field_option(RegionConfig, "side", "--side", type=click.Choice(["left", "right"]))
@field_option(Config, "min_span_m", "--min-span", type=float)
@field_option(Config, "step_m", "--step", type=float)
@field_option(Config, "grid_m", "--grid", type=float)
@json_option
def plan_placement(run_dir, robot, scene, rig_file, extent, side, min_span_m, step_m, grid_m,
                   as_json) -> None:
    """Propose robot base positions from which the sweep over the clinical region (inguinal
    fold to mid-thigh) is reachable over the optimisation's heights, checked by IK and
    collision; write RUN_DIR/placement/rig.json (adopt it with --rig-file) and
    placement/placement.json (every candidate). Exit 1 when no placement reaches, naming
    the nearest one.

    Reads RUN_DIR/localize/ (run 'surfcli localize' first).

    \b
    Examples:
      surfcli plan-placement runs/a --scene scenes/adult
      surfcli plan-placement runs/a --robot ur5e --json | jq .instruction
    """
    from surfcli.runs.rundir import RunDir
    from surfcli.stages import placement as stage

    result = stage.run(RunDir(run_dir), Config(robot=robot, scene=scene, rig_file=rig_file,
                                               extent=extent, region=RegionConfig(side=side),
                                               min_span_m=min_span_m, step_m=step_m,
                                               grid_m=grid_m))
    print_result(result, as_json)
