"""``surfcli measure``: wound measurements (docs/measure.md), and their change between visits."""

from __future__ import annotations

import click

from surfcli.cli.options import FloatTuple, field_option, json_option, print_result
from surfcli.measure.wound import MeasureConfig
from surfcli.stages.measure import RIM_SOURCES, Config

AXIS = FloatTuple((3,), "X,Y,Z")


@click.command("measure")
@click.argument("runs", nargs=-1, required=True, type=click.Path(file_okay=False))
@click.option("--compare", "compare", is_flag=True,
              help="Compare two visits: RUN_A RUN_B (each measured before); the second is "
                   "registered to the first on the periwound skin; writes "
                   "RUN_B/measure/compare.json and difference.ply.")
@field_option(Config, "input", "--input", type=click.Path(dir_okay=False), metavar="CLOUD|MESH")
@field_option(Config, "units", "--units", type=click.Choice(["m", "mm"]))
@field_option(Config, "rim", "--rim", type=click.Choice(list(RIM_SOURCES)))
@field_option(Config, "rim_file", "--rim-file", type=click.Path(dir_okay=False), metavar="FILE")
@field_option(Config, "mask_attribute", "--mask-attribute", metavar="NAME")
@field_option(Config, "body_axis", "--body-axis", type=AXIS, metavar="X,Y,Z")
@field_option(Config, "scene", "--scene", type=click.Path(file_okay=False), metavar="DIR")
@field_option(MeasureConfig, "ring_inner_mm", "--ring-inner-mm", type=float)
@field_option(MeasureConfig, "ring_outer_mm", "--ring-outer-mm", type=float)
@field_option(MeasureConfig, "pixel_mm", "--pixel-mm", type=float)
@click.option("--no-figure", is_flag=True, help="Do not draw measure/measure.png.")
@click.option("--no-colour-registration", is_flag=True,
              help="Keep the NBV recording's fused colours (default: re-colour it from its "
                   "views with the colour camera's registration offset estimated from the "
                   "views' agreement).")
@json_option
def measure(runs, compare, input, units, rim, rim_file, mask_attribute, body_axis, scene,
            ring_inner_mm, ring_outer_mm, pixel_mm, no_figure, no_colour_registration,
            as_json) -> None:
    """Measure the recorded wound of RUN: rim, perimeter, opening and bed area, length and
    width, maximum and mean depth below the interpolated skin, volume, undermining, tissue
    colour shares, each with its uncertainty and the share of it that was seen.

    Writes RUN/measure/measure.json (schema surfcli/measure@1), rim.json and measure.png.
    Exit 1 when no trustworthy rim is found (says why).

    \b
    Examples:
      surfcli measure runs/wound
      surfcli measure runs/wound --json | jq .measures.volume
      surfcli measure runs/wound --input scan.ply --units mm --rim-file rim.txt
      surfcli measure --compare runs/visit1 runs/visit2
    """
    from surfcli.errors import InputError
    from surfcli.runs.rundir import RunDir
    from surfcli.stages import measure as stage

    if compare != (len(runs) == 2) or len(runs) > 2:
        raise InputError("give one RUN, or --compare RUN_A RUN_B")
    cfg = Config(input=input, units=units, rim=rim, rim_file=rim_file,
                 mask_attribute=mask_attribute, body_axis=body_axis, scene=scene,
                 figure=not no_figure, colour_registration=not no_colour_registration,
                 compare=tuple(runs) if compare else None,
                 measure=MeasureConfig(ring_inner_mm=ring_inner_mm,
                                       ring_outer_mm=ring_outer_mm, pixel_mm=pixel_mm))
    result = stage.run(RunDir(runs[-1]), cfg)
    print_result(result, as_json)
