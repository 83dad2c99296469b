"""What every reader of an outside recording delivers: a stream of RGB-D frames.

A reader opens a recording (a ROS bag, a RealSense file, a TUM or Open3D folder) and yields
``RecordedFrame``s in time order; ``surfcli.stages.import_`` writes them into a capture
folder. Readers raise ``InputError`` for anything wrong with the recording, name what is
missing, and count the frames they drop (``Recording.dropped``: reason -> count) so the
import summary can say why a frame is not in the capture.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from surfcli.errors import InputError

POSE_SOURCES = ("auto", "tf", "joints", "file", "none")


@dataclass
class ReaderOptions:
    """What a reader needs from the import stage's ``Config`` (see there for each field)."""

    depth_topic: str | None = None
    color_topic: str | None = None
    info_topic: str | None = None
    pose_source: str = "auto"
    base_frame: str | None = None
    camera_frame: str | None = None
    joints_topic: str | None = None
    robot: str | None = None
    tool_T_cam: np.ndarray | None = None
    sync_tolerance_s: float = 0.02
    units: str = "m"


@dataclass
class RecordedFrame:
    """One frame of a recording.

    Attributes
    ----------
    depth_m : (h, w) float32
        Depth along the optical axis, metres; 0 = no measurement.
    depth_scale : float
        Metres per unit of the recording's own depth quantisation (1e-3 for 16-bit
        millimetres, 2e-4 for TUM's factor 5000); the capture stores depth in these units so
        nothing is re-quantised. Float depth gets 1e-4 (0.1 mm, surfcli's d435i step).
    color : (h, w, 3) uint8 or None
        Colour registered to depth; None when the recording has none.
    K : (3, 3) float64
        Depth intrinsics.
    timestamp_s : float
        Time stamp on the recording's own clock, seconds.
    base_T_cam : (4, 4) float64 or None
        Camera pose in the recording's base/world frame, None when unknown.
    joints : (6,) float64 or None
        Arm joint angles the pose came from, radians.
    depth_units : (h, w) uint16 or None
        The recording's own depth image that ``depth_m`` was made from (``depth_m`` =
        ``depth_units`` x ``depth_scale``), when it is 16-bit: the capture stores it as it is
        rather than quantising ``depth_m`` again (the same numbers, without the work).
    """

    depth_m: np.ndarray
    depth_scale: float
    color: np.ndarray | None
    K: np.ndarray
    timestamp_s: float
    base_T_cam: np.ndarray | None = None
    joints: np.ndarray | None = None
    depth_units: np.ndarray | None = None


@dataclass
class Recording:
    """An opened recording: its frames are read by ``frames``.

    Subclasses set ``count`` (depth frames in the recording, before selection), ``sensor``,
    ``pose_source`` (what the poses come from, ``none`` if there are none) and ``inputs``
    (the files read, for the manifest), and implement ``_frames``.
    """

    source: Path
    format: str = ""
    sensor: str = "unknown"
    count: int = 0
    pose_source: str = "none"
    inputs: list[Path] = field(default_factory=list)
    dropped: Counter = field(default_factory=Counter)
    notes: list[str] = field(default_factory=list)
    """What the reader assumed (default intrinsics, made-up timestamps), for the summary."""

    def frames(self, start_s: float | None = None, end_s: float | None = None,
               every: int = 1) -> Iterator[RecordedFrame]:
        """The frames whose time since the recording's first depth frame lies in
        [start_s, end_s], every ``every``-th of them."""
        kept = 0
        t0 = None
        for f in self._frames():
            t0 = f.timestamp_s if t0 is None else t0
            t = f.timestamp_s - t0
            if (start_s is not None and t < start_s - 1e-9) or \
                    (end_s is not None and t > end_s + 1e-9):
                self.dropped["outside --start/--end"] += 1
                continue
            kept += 1
            if (kept - 1) % every:
                self.dropped["--every"] += 1
                continue
            yield f

    def _frames(self) -> Iterator[RecordedFrame]:
        raise NotImplementedError

    def close(self) -> None:
        pass


def refuse_pose_source(source: Path, pose_source: str, kind: str, pose_file: str) -> None:
    """A dataset folder whose poses come only from ``pose_file``: refuse ``--pose-source
    file`` without that file, and ``tf`` or ``joints``, which such a folder cannot give."""
    if pose_source == "file":
        raise InputError(f"{source}: --pose-source file but there is no {pose_file}")
    if pose_source in ("tf", "joints"):
        raise InputError(f"{source}: {kind} has no {pose_source} poses",
                         hint=f"use --pose-source file ({pose_file}) or none")


def need_pose(rec: Recording, what: str) -> None:
    """Count a frame dropped for want of a pose."""
    rec.dropped[f"no {what} pose within the sync tolerance"] += 1


def check_sizes(depth: np.ndarray, color: np.ndarray | None, what: str) -> None:
    """Colour must be registered to depth: the same image size."""
    if color is not None and color.shape[:2] != depth.shape[:2]:
        raise InputError(f"{what}: colour is {color.shape[1]}x{color.shape[0]} but depth is "
                         f"{depth.shape[1]}x{depth.shape[0]}; surfcli needs colour registered "
                         "to depth", hint="record the aligned depth topic (e.g. "
                         "aligned_depth_to_color) or pass --color-topic of the same size")


def intrinsic_json(path: Path) -> tuple[np.ndarray, tuple[int, int]]:
    """K and (width, height) of an Open3D ``PinholeCameraIntrinsic`` JSON file (its
    ``intrinsic_matrix`` is the 3x3 matrix in column-major order)."""
    import json

    try:
        doc = json.loads(path.read_text())
        K = np.asarray(doc["intrinsic_matrix"], dtype=np.float64).reshape(3, 3).T
        size = (int(doc["width"]), int(doc["height"]))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{path}: not an Open3D PinholeCameraIntrinsic JSON ({exc})") from None
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"{path}: intrinsic_matrix needs positive focal lengths")
    return K, size


def read_png_depth(path: Path) -> np.ndarray:
    """A 16-bit depth PNG as (h, w) uint16."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            arr = np.asarray(im)
    except (OSError, UnidentifiedImageError) as exc:
        raise InputError(f"{path}: cannot read depth image ({exc})") from None
    if arr.ndim != 2 or arr.dtype not in (np.uint16, np.int32, np.uint32):
        raise InputError(f"{path}: depth must be a single-channel 16-bit PNG, got "
                         f"{arr.dtype} {arr.shape}")
    return arr.astype(np.uint16, copy=False)


def read_color(path: Path) -> np.ndarray:
    """A colour image (PNG, JPEG) as (h, w, 3) uint8 RGB."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"))
    except (OSError, UnidentifiedImageError) as exc:
        raise InputError(f"{path}: cannot read colour image ({exc})") from None
