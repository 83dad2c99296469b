"""``surfcli eval``: accuracy and coverage of a reconstruction against the scene's ground truth."""

from __future__ import annotations

import click

from surfcli.cli.options import field_option, json_option, print_result
from surfcli.evaluation.accuracy import EvalConfig as E
from surfcli.stages.eval import INPUT_FRAMES, TARGETS, Config


@click.command("eval")
@click.argument("run_dir", type=click.Path(file_okay=False))
@field_option(Config, "scene", "--scene", type=click.Path(), required=True)
@field_option(Config, "capture", "--capture", metavar="NAME")
@field_option(Config, "input", "--input", type=click.Path(dir_okay=False), metavar="FILE")
@field_option(Config, "units", "--units", type=click.Choice(["m", "mm"]))
@field_option(Config, "input_frame", "--input-frame", type=click.Choice(INPUT_FRAMES))
@field_option(Config, "name", "--name")
@field_option(Config, "target", "--target", type=click.Choice(TARGETS))
@click.option("--tau-mm", type=float, default=E.tau_m * 1000, show_default=True,
              help="Threshold of precision, recall, F-score and coverage (mm).")
@field_option(E, "icp", "--icp", is_flag=True)
@click.option("--icp-max-mm", type=float, default=E.icp_max_distance_m * 1000,
              show_default=True, help="ICP correspondence distance (mm).")
@click.option("--density-mm", type=float, default=E.density_radius_m * 1000, show_default=True,
              help="Coverage by density: neighbourhood radius (mm).")
@field_option(E, "density_min_points", "--density-points", type=int)
@click.option("--density-voxel-mm", type=float, default=None,
              help="The cloud is voxel-fused at this size (mm): the density requirement is "
                   "scaled to it (default: the nbv config's final voxel for nbv/final.ply, "
                   "else none).")
@click.option("--icp-reference", type=click.Choice(["scene", "target"]),
              default=E.icp_reference, show_default=True,
              help="--icp aligns to the whole scene near the cloud first (scene), or only to "
                   "the cropped target (target).")
@field_option(E, "gt_samples", "--gt-samples", type=int)
@click.option("--no-crop", is_flag=True,
              help="Evaluate every point; by default points nearer another scene mesh (the "
                   "table, occluders) than the target are left out.")
@field_option(E, "seed", "--seed", type=int)
@click.option("--no-figure", is_flag=True, help="Do not draw eval/NAME.png.")
@json_option
def eval_(run_dir, scene, capture, input, units, input_frame, name, target, tau_mm, icp,
          icp_max_mm,
          density_mm, density_min_points, density_voxel_mm, icp_reference, gt_samples, no_crop,
          seed, no_figure, as_json) -> None:
    """Compare a reconstruction with the scene's ground-truth surface: cloud-to-mesh error
    (Filko Table 1), accuracy, completeness, precision, recall and F-score at tau (Tanks and
    Temples), Chamfer distance (both conventions) and surface coverage.

    Writes RUN_DIR/eval/NAME.json (schema surfcli/eval@1) and NAME.png (error heat map).

    \b
    Examples:
      surfcli eval runs/a --scene scenes/leg
      surfcli eval runs/pu --scene scenes/pu --icp      # an nbv run: nbv/final.ply
      surfcli eval runs/a --scene scenes/wound --input cloud.ply --icp --json | jq .fscore
    """
    from surfcli.runs.rundir import RunDir
    from surfcli.stages import eval as stage

    cfg = E(tau_m=tau_mm / 1000.0, density_radius_m=density_mm / 1000.0,
            density_min_points=density_min_points, gt_samples=gt_samples, crop=not no_crop,
            density_voxel_m=None if density_voxel_mm is None else density_voxel_mm / 1000.0,
            icp=icp, icp_reference=icp_reference, icp_max_distance_m=icp_max_mm / 1000.0, seed=seed)
    result = stage.run(RunDir(run_dir), Config(scene=scene, capture=capture, input=input,
                                               units=units,
                                               input_frame=input_frame, name=name,
                                               target=target, figure=not no_figure, eval=cfg))
    print_result(result, as_json)
