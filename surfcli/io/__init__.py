"""Readers of recorded datasets from outside surfcli, one module per format.

``READERS`` maps a format name to its reader (a ``Recording`` subclass taking the source path
and ``ReaderOptions``); ``detect`` names the format of a path, ``open_recording`` opens it.
An unknown format, or a path no reader recognises, gets an error that lists the supported
formats. ``surfcli.stages.import_`` writes a recording's frames into a capture folder.
Heavy libraries (rosbags, pyrealsense2) are imported when a reader is opened.
"""

from __future__ import annotations

import importlib
from pathlib import Path

from surfcli.errors import InputError

# name -> (module, class, what it reads). Order matters for detection: a RealSense file is
# also a bag, so it is tried first.
READERS: dict[str, tuple[str, str, str]] = {
    "realsense": ("surfcli.io.realsense", "RealsenseRecording",
                  "RealSense recording (.bag ROS 1 layout, .db3 ROS 2 layout)"),
    "rosbag": ("surfcli.io.rosbag", "RosbagRecording",
               "ROS 1 .bag, ROS 2 bag (folder or .db3), MCAP .mcap"),
    "tum": ("surfcli.io.tum", "TumRecording", "TUM RGB-D folder (rgb.txt, depth.txt)"),
    "open3d": ("surfcli.io.open3d_folder", "Open3dRecording",
               "Open3D reconstruction folder (color/, depth/, intrinsic.json)"),
    "folder": ("surfcli.io.cloud_folder", "CloudFolderRecording",
               "folder of .ply/.pcd clouds (optional poses.txt or poses.json)"),
}
FORMATS = ("auto", *READERS)


def supported() -> str:
    return "; ".join(f"{k}: {v[2]}" for k, v in READERS.items())


def detect(path: Path) -> str:
    """The format of ``path`` by its layout (RealSense by its topics), or InputError."""
    from surfcli.io import cloud_folder, open3d_folder, realsense, rosbag, tum

    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    if rosbag.detect(path):
        return "realsense" if realsense.detect(path) else "rosbag"
    if tum.detect(path):
        return "tum"
    if open3d_folder.detect(path):
        return "open3d"
    if cloud_folder.detect(path):
        return "folder"
    raise InputError(f"{path}: not a recording surfcli can import",
                     hint="supported: " + supported())


def open_recording(path: str | Path, fmt: str, opts):
    """Open ``path`` with the reader of ``fmt`` (``auto``: ``detect``)."""
    path = Path(path)
    if fmt not in FORMATS:
        raise InputError(f"unknown format {fmt!r}", hint="supported: " + ", ".join(FORMATS))
    name = detect(path) if fmt == "auto" else fmt
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    module, cls, _ = READERS[name]
    return getattr(importlib.import_module(module), cls)(path, opts)
