"""``surfcli import``: turn a recorded dataset into a capture (``surfcli.stages.import_``)."""

from __future__ import annotations

import click

from surfcli.cli.options import field_option, json_option, print_result
from surfcli.stages.import_ import Config

ROBOTS = ("ur3e", "ur5e", "ur10e")


@click.command("import")
@click.argument("run_dir", type=click.Path(file_okay=False))
@click.argument("source", type=click.Path())
@field_option(Config, "name", "--name")
@field_option(Config, "format", "--format",
              type=click.Choice(["auto", "realsense", "rosbag", "tum", "open3d", "folder"]))
@field_option(Config, "depth_topic", "--depth-topic")
@field_option(Config, "color_topic", "--color-topic")
@field_option(Config, "info_topic", "--info-topic")
@field_option(Config, "pose_source", "--pose-source",
              type=click.Choice(["auto", "tf", "joints", "file", "none"]))
@field_option(Config, "base_frame", "--base-frame")
@field_option(Config, "camera_frame", "--camera-frame")
@field_option(Config, "joints_topic", "--joints-topic")
@field_option(Config, "robot", "--robot", type=click.Choice(ROBOTS))
@field_option(Config, "tool_T_cam_file", "--tool-T-cam", type=click.Path(dir_okay=False))
@field_option(Config, "every", "--every", type=int)
@field_option(Config, "start_s", "--start", type=float)
@field_option(Config, "end_s", "--end", type=float)
@field_option(Config, "sync_tolerance_s", "--sync-tolerance-s", type=float)
@field_option(Config, "units", "--units", type=click.Choice(["m", "mm"]))
@field_option(Config, "depth_codec", "--depth-codec", type=click.Choice(["zstd", "deflate"]))
@field_option(Config, "overwrite", "--overwrite", is_flag=True)
@json_option
def import_(run_dir, source, as_json, **options) -> None:
    """Import a recording (RealSense .bag/.db3, ROS 1/2 bag, MCAP, TUM RGB-D or Open3D folder,
    a folder of PLY/PCD clouds) as RUN_DIR/captures/NAME/ (docs/import.md).

    \b
    Examples:
      surfcli import runs/a rgbd_dataset_freiburg1_xyz
      surfcli import runs/a scan.bag --pose-source tf --base-frame base_link --camera-frame camera_optical
      surfcli import runs/a scan.mcap --pose-source joints --robot ur5e --tool-T-cam rig.json
      surfcli import runs/a phoxi_export --format folder --units mm
    """
    from surfcli.runs.rundir import RunDir
    from surfcli.stages import import_ as stage

    print_result(stage.run(RunDir(run_dir), Config(source=source, **options)), as_json)
