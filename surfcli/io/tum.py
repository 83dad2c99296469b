"""TUM RGB-D benchmark folders (Sturm et al., IROS 2012; cvg.cit.tum.de/data/datasets/rgbd-dataset).

Layout: ``rgb.txt`` and ``depth.txt`` (lines ``timestamp filename``, ``#`` comments),
``rgb/*.png`` (8-bit colour), ``depth/*.png`` (16-bit, 5000 units per metre, 0 = no
measurement, already registered to colour), optional ``groundtruth.txt`` (lines
``timestamp tx ty tz qx qy qz qw``: the colour camera's optical centre in the motion-capture
world, the optical frame z forward, x right, y down).

Each depth image is paired with the colour image nearest in time, within the sync
tolerance (TUM's ``associate.py`` uses 0.02 s); the pose is the ground truth interpolated at
the depth time stamp. Intrinsics are not in the folder: an ``intrinsic.json`` (Open3D
``PinholeCameraIntrinsic``) beside ``rgb.txt`` wins, else the calibration TUM publishes for
the folder's camera (``freiburg1/2/3`` in its name), else TUM's default 525/525/319.5/239.5.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np

from surfcli.errors import InputError
from surfcli.io.poses import PoseTrack, pose_matrices
from surfcli.io.recording import (ReaderOptions, RecordedFrame, Recording, check_sizes,
                                  intrinsic_json, need_pose, read_color, read_png_depth,
                                  refuse_pose_source)

DEPTH_FACTOR = 5000.0  # TUM: "a pixel value of 5000 in the depth image corresponds to 1 m"
# Colour-camera calibrations TUM publishes per Kinect (fx, fy, cx, cy).
CAMERAS = {"freiburg1": (517.3, 516.5, 318.6, 255.3),
           "freiburg2": (520.9, 521.0, 325.1, 249.7),
           "freiburg3": (535.4, 539.2, 320.1, 247.6)}
DEFAULT_CAMERA = (525.0, 525.0, 319.5, 239.5)


def detect(path: Path) -> bool:
    return path.is_dir() and (path / "depth.txt").is_file() and (path / "rgb.txt").is_file()


def _list(path: Path) -> list[list[str]]:
    if not path.is_file():
        raise InputError(f"{path}: missing (a TUM folder has rgb.txt and depth.txt)")
    rows = [ln.split() for ln in path.read_text().splitlines()
            if ln.strip() and not ln.lstrip().startswith("#")]
    return rows


def _stamped_files(path: Path) -> tuple[np.ndarray, list[Path]]:
    rows = _list(path)
    try:
        t = np.array([float(r[0]) for r in rows])
        files = [path.parent / r[1] for r in rows]
    except (ValueError, IndexError):
        raise InputError(f"{path}: lines must be 'timestamp filename'") from None
    missing = [f for f in files if not f.is_file()]
    if missing:
        raise InputError(f"{path}: {len(missing)} listed images are missing, first "
                         f"{missing[0]}")
    return t, files


class TumRecording(Recording):
    def __init__(self, source: Path, opts: ReaderOptions):
        super().__init__(source=source, format="tum", sensor="tum")
        if not detect(source):
            raise InputError(f"{source}: not a TUM RGB-D folder (needs rgb.txt and depth.txt)")
        self.td, self.depth_files = _stamped_files(source / "depth.txt")
        self.tc, self.color_files = _stamped_files(source / "rgb.txt")
        if not len(self.td):
            raise InputError(f"{source}/depth.txt lists no images")
        self.tol = opts.sync_tolerance_s
        self.inputs = [source / "depth.txt", source / "rgb.txt", *self.depth_files,
                       *self.color_files]
        gt = source / "groundtruth.txt"
        self.track = None
        if opts.pose_source in ("auto", "file") and gt.is_file():
            rows = _list(gt)
            try:
                a = np.array(rows, dtype=np.float64)
            except ValueError:
                raise InputError(f"{gt}: lines must be 'timestamp tx ty tz qx qy qz qw'") \
                    from None
            if a.ndim != 2 or a.shape[1] != 8:
                raise InputError(f"{gt}: lines must be 'timestamp tx ty tz qx qy qz qw'")
            self.track = PoseTrack(a[:, 0], pose_matrices(a[:, 1:4], a[:, 4:8]), self.tol)
            self.inputs.append(gt)
            self.pose_source = "file"
        else:
            refuse_pose_source(source, opts.pose_source, "a TUM folder", "groundtruth.txt")
        cam = next((k for k in CAMERAS if k in source.name.lower()), None)
        if (source / "intrinsic.json").is_file():
            self.K, _ = intrinsic_json(source / "intrinsic.json")
            self.inputs.append(source / "intrinsic.json")
        else:
            fx, fy, cx, cy = CAMERAS.get(cam, DEFAULT_CAMERA)
            self.K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
            self.notes.append(f"intrinsics: TUM's {cam or 'default'} calibration "
                              f"({fx}, {fy}, {cx}, {cy})")
        self.sensor = f"tum:{cam or 'kinect'}"
        self.count = len(self.td)

    def _frames(self) -> Iterator[RecordedFrame]:
        order = np.argsort(self.tc)
        tc = self.tc[order]
        for t, dpath in zip(self.td, self.depth_files):
            j = int(np.clip(np.searchsorted(tc, t), 1, len(tc) - 1)) if len(tc) > 1 else 0
            if len(tc) > 1 and abs(tc[j - 1] - t) < abs(tc[j] - t):
                j -= 1
            if not len(tc) or abs(tc[j] - t) > self.tol:
                self.dropped["no colour image within the sync tolerance"] += 1
                continue
            pose = None
            if self.track is not None:
                pose = self.track.at(float(t))
                if pose is None:
                    need_pose(self, "ground-truth")
                    continue
            raw = read_png_depth(dpath)
            color = read_color(self.color_files[order[j]])
            check_sizes(raw, color, str(dpath))
            yield RecordedFrame(depth_m=raw.astype(np.float32) / np.float32(DEPTH_FACTOR),
                                depth_scale=1.0 / DEPTH_FACTOR, depth_units=raw, color=color,
                                K=self.K, timestamp_s=float(t), base_T_cam=pose)
