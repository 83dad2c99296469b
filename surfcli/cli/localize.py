"""``surfcli localize``: find the subject and the sweep's start and end points (RUS §III-C, D)."""

from __future__ import annotations

import click

from surfcli.cli.options import field_option, json_option, print_result
from surfcli.rus.localize import LocalizeConfig as L
from surfcli.stages.localize import Config


@click.command("localize")
@click.argument("run_dir", type=click.Path(file_okay=False))
@field_option(Config, "capture", "--capture", metavar="NAME")
@field_option(Config, "input", "--input", type=click.Path(dir_okay=False), metavar="FILE")
@field_option(Config, "units", "--units", type=click.Choice(["m", "mm"]))
@field_option(Config, "frames", "--frames", type=click.Choice(["first", "all"]))
@field_option(Config, "input_frame", "--input-frame", type=click.Choice(["camera", "base"]))
@field_option(L, "voxel_m", "--voxel", type=float)
@field_option(L, "distance_threshold_m", "--distance-threshold", type=float)
@field_option(L, "point_color_threshold", "--point-color-threshold", type=float)
@field_option(L, "region_color_threshold", "--region-color-threshold", type=float)
@field_option(L, "min_cluster_size", "--min-cluster-size", type=int)
@field_option(L, "alpha", "--alpha", type=float)
@field_option(L, "curvature_term", "--curvature-term", type=click.Choice(["sum", "mean"]))
@field_option(L, "endpoint_veil_deg", "--endpoint-veil-deg", type=float, metavar="DEG")
@click.option("--keep-support", is_flag=True,
              help="Let Eq. 1 choose among all clusters, the supporting plane included "
                   "(the paper's rule alone).")
@click.option("--figure/--no-figure", default=False, show_default=True,
              help="Draw localize/localize.png now (matplotlib, a few seconds); without it "
                   "'surfcli report' draws the same figure from the step's outputs.")
@field_option(Config, "sweep_height_m", "--sweep-height", type=float)
@field_option(L, "seed", "--seed", type=int)
@json_option
def localize(run_dir, capture, input, units, frames, input_frame, voxel_m, distance_threshold_m,
             point_color_threshold, region_color_threshold, min_cluster_size, alpha,
             curvature_term, endpoint_veil_deg, keep_support, figure, sweep_height_m, seed, as_json) -> None:
    """Cluster the cloud, select the subject (Eq. 1) and write RUN_DIR/localize/.

    Outputs: clusters.ply (downsampled cloud with label, curvature, subject), subject.ply,
    localize.json (hull, principal axis, centroid, start and end points, cluster table;
    schema surfcli/localize@1), with --figure localize.png (top view, as the paper's Fig. 3
    and 4; 'surfcli report' draws it otherwise) and, for a capture, sweep.json (a straight
    sweep from start to end that 'surfcli capture --trajectory' records). Positions are in the base frame for a capture and --input-frame
    base, else in the support frame (z = normal of the supporting plane); localize.json
    says which.

    \b
    Examples:
      surfcli localize runs/a                      # the run's only capture, first frame
      surfcli localize runs/a --capture top --json | jq .start
      surfcli localize runs/b --input scene.pcd    # a camera cloud
    """
    from surfcli.runs.rundir import RunDir
    from surfcli.stages import localize as stage

    cfg = L(voxel_m=voxel_m, distance_threshold_m=distance_threshold_m,
            point_color_threshold=point_color_threshold,
            region_color_threshold=region_color_threshold, min_cluster_size=min_cluster_size,
            alpha=alpha, curvature_term=curvature_term, seed=seed,
            endpoint_veil_deg=endpoint_veil_deg,
            **({"exclude_support": False} if keep_support else {}))
    result = stage.run(RunDir(run_dir), Config(capture=capture, input=input, units=units,
                                               frames=frames,
                                               input_frame=input_frame,
                                               sweep_height_m=sweep_height_m, localize=cfg,
                                               figure=figure))
    print_result(result, as_json)
