"""Open3D reconstruction-system folders (``examples/python/reconstruction_system``).

Layout: ``color/`` (or ``image/``, ``rgb/``) and ``depth/`` with one image per frame, paired by
sorted file name; ``intrinsic.json`` (``PinholeCameraIntrinsic``: width, height and the
column-major ``intrinsic_matrix``), also accepted as ``camera_intrinsic.json``; an optional
``config.json`` whose ``depth_scale`` is units per metre (Open3D's default 1000: depth PNGs in
millimetres); optional poses as a trajectory ``.log`` (``trajectory.log`` beside the images or
``scene/trajectory.log``, camera-to-world, one per frame; Open3D's
``write_pinhole_camera_trajectory`` writes them).

The folder has no time stamps: frame i is given ``i / 30`` s (the 30 frames/s of the
RealSense and Kinect recordings the reconstruction system is used with).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Iterator

import numpy as np

from surfcli.errors import InputError
from surfcli.io.poses import read_log_trajectory
from surfcli.io.recording import (ReaderOptions, RecordedFrame, Recording, check_sizes,
                                  intrinsic_json, read_color, read_png_depth,
                                  refuse_pose_source)

COLOR_DIRS = ("color", "image", "rgb")
INTRINSICS = ("intrinsic.json", "camera_intrinsic.json")
LOGS = ("trajectory.log", "scene/trajectory.log")
IMAGE_EXT = {".png", ".jpg", ".jpeg"}
FPS = 30.0


def detect(path: Path) -> bool:
    return path.is_dir() and (path / "depth").is_dir() and \
        any((path / d).is_dir() for d in COLOR_DIRS)


def _images(d: Path) -> list[Path]:
    return sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_EXT)


class Open3dRecording(Recording):
    def __init__(self, source: Path, opts: ReaderOptions):
        super().__init__(source=source, format="open3d", sensor="open3d")
        if not detect(source):
            raise InputError(f"{source}: not an Open3D folder (needs depth/ and color/)")
        cdir = next(source / d for d in COLOR_DIRS if (source / d).is_dir())
        self.depth_files, self.color_files = _images(source / "depth"), _images(cdir)
        if not self.depth_files:
            raise InputError(f"{source}/depth: no depth images")
        if len(self.depth_files) != len(self.color_files):
            raise InputError(f"{source}: {len(self.depth_files)} depth images but "
                             f"{len(self.color_files)} colour images in {cdir.name}/",
                             hint="every frame needs both")
        intr = next((source / n for n in INTRINSICS if (source / n).is_file()), None)
        if intr is None:
            raise InputError(f"{source}: missing intrinsic.json (Open3D "
                             "PinholeCameraIntrinsic)")
        self.K, self.size = intrinsic_json(intr)
        self.inputs = [intr, *self.depth_files, *self.color_files]
        self.units_per_m = 1000.0
        if (source / "config.json").is_file():
            try:
                self.units_per_m = float(json.loads((source / "config.json").read_text())
                                         .get("depth_scale", 1000.0))
            except (ValueError, TypeError, AttributeError) as exc:
                raise InputError(f"{source}/config.json: unreadable depth_scale ({exc})") \
                    from None
            self.inputs.append(source / "config.json")
        if not self.units_per_m > 0:
            raise InputError(f"{source}/config.json: depth_scale must be > 0")
        self.poses = None
        log = next((source / n for n in LOGS if (source / n).is_file()), None)
        if opts.pose_source in ("auto", "file") and log is not None:
            self.poses = read_log_trajectory(log)
            if len(self.poses) != len(self.depth_files):
                raise InputError(f"{log}: {len(self.poses)} poses for "
                                 f"{len(self.depth_files)} frames")
            self.inputs.append(log)
            self.pose_source = "file"
        else:
            refuse_pose_source(source, opts.pose_source, "an Open3D folder", "trajectory.log")
        self.count = len(self.depth_files)
        self.notes.append(f"time stamps: frame index / {FPS:.0f} s (the folder has none)")

    def _frames(self) -> Iterator[RecordedFrame]:
        for i, (dpath, cpath) in enumerate(zip(self.depth_files, self.color_files)):
            raw = read_png_depth(dpath)
            if raw.shape != (self.size[1], self.size[0]):
                raise InputError(f"{dpath}: {raw.shape[1]}x{raw.shape[0]} but intrinsic.json "
                                 f"says {self.size[0]}x{self.size[1]}")
            color = read_color(cpath)
            check_sizes(raw, color, str(dpath))
            yield RecordedFrame(depth_m=raw.astype(np.float32) / np.float32(self.units_per_m),
                                depth_scale=1.0 / self.units_per_m, depth_units=raw, color=color,
                                K=self.K, timestamp_s=i / FPS,
                                base_T_cam=None if self.poses is None else self.poses[i])
