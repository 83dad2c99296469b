"""``surfcli import``: a recorded dataset from outside surfcli becomes a capture.

Steps: open the recording with the reader of its format (``surfcli.io``), read its frames in
time order (``--start``/``--end``/``--every``), write each into a capture folder in the
run-directory frame format (``rig.capture.CaptureFolder``: hidden temporary folder renamed
into place when complete, so a failure leaves nothing partial), and record the command in the
manifest with the source's sha256. Every later stage then reads the capture like one surfcli
recorded (docs/import.md).
"""

from __future__ import annotations

import hashlib
import os
import threading
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from surfcli.errors import InputError
from surfcli.runs.rundir import RunDir, check_name
from surfcli.stages.result import StageResult

POSE_SOURCES = ("auto", "tf", "joints", "file", "none")
UNITS = ("m", "mm")


@dataclass
class Config:
    """Configuration of ``surfcli import`` (written to ``config/import.json``)."""

    source: str = ""
    """The recording: a bag/MCAP/RealSense file, a ROS 2 bag folder, or a dataset folder."""
    name: str | None = None
    """Capture name (folder under ``captures/``); default: the source's file or folder name."""
    format: str = "auto"
    """Reader: ``auto`` (by layout), ``realsense``, ``rosbag``, ``tum``, ``open3d``, ``folder``
    (PLY/PCD clouds)."""
    depth_topic: str | None = None
    """Bag topic of the depth images; default: the only image topic named ``*depth*``."""
    color_topic: str | None = None
    """Bag topic of the colour images; default: the only other image topic
    (``*color*``, ``*rgb*``, ``*image*``); none found: the capture has grey colour."""
    info_topic: str | None = None
    """Bag topic of the depth camera's CameraInfo; default: the one beside the depth topic."""
    pose_source: str = "auto"
    """Where poses come from: ``tf`` (a TF chain), ``joints`` (UR JointState and forward
    kinematics), ``file`` (a folder's pose file), ``none`` (identity poses); ``auto`` takes
    the one the recording and the options allow."""
    base_frame: str | None = None
    """``tf``: the TF frame that becomes surfcli's base frame."""
    camera_frame: str | None = None
    """``tf``: the camera's optical TF frame (z forward, x right, y down)."""
    joints_topic: str | None = None
    """``joints``: the JointState topic; default: every JointState topic."""
    robot: str | None = None
    """``joints``: the UR model (``ur3e``, ``ur5e``, ``ur10e``); default: the tool_T_cam file's."""
    tool_T_cam_file: str | None = None
    """``joints``: JSON with the hand-eye ``tool_T_cam`` (flange to camera optical frame): a
    4x4 list, a surfcli rig file or a trajectory.json."""
    every: int = 1
    """Keep every N-th frame."""
    start_s: float | None = None
    """Skip frames earlier than this, seconds after the first depth frame."""
    end_s: float | None = None
    """Skip frames later than this, seconds after the first depth frame."""
    sync_tolerance_s: float = 0.02
    """Largest time difference between a depth image and its colour image or an
    extrapolated pose, seconds (TUM's associate.py uses 0.02 s)."""
    units: str = "m"
    """Length unit of clouds the source holds (``m`` or ``mm``)."""
    depth_codec: str = "zstd"
    """Depth compression in the frame files: ``zstd`` (schema ``frame@2``, half the CPU time
    of deflate) or ``deflate`` (``frame@1``, readable by plain ``numpy.load``); see
    ``surfcli.runs.frames``."""
    overwrite: bool = False
    """Replace an existing capture of that name (only by a complete new one)."""


@dataclass
class ImportResult:
    """What an import wrote: the capture and a summary of what was read and dropped."""

    capture: str
    path: Path
    format: str
    source: str
    source_sha256: str
    sensor: str
    frames: int
    duration_s: float
    resolution: tuple[int, int]
    pose_source: str
    poses_found: int
    dropped: dict[str, int]
    notes: list[str]
    files: list[Path] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {"capture": self.capture, "path": str(self.path), "format": self.format,
                "source": self.source, "source_sha256": self.source_sha256,
                "sensor": self.sensor, "frames": self.frames,
                "duration_s": round(self.duration_s, 6),
                "resolution": list(self.resolution), "pose_source": self.pose_source,
                "poses_found": self.poses_found, "dropped": dict(self.dropped),
                "notes": list(self.notes)}

    def table(self) -> tuple[str, list[tuple[str, Any]]]:
        dropped = ", ".join(f"{n} {k}" for k, n in self.dropped.items()) or "none"
        return (f"import {self.capture}",
                [("format", self.format), ("frames", self.frames),
                 ("duration", f"{self.duration_s:.2f} s"),
                 ("resolution", f"{self.resolution[0]}x{self.resolution[1]}"),
                 ("poses", f"{self.poses_found} ({self.pose_source})"),
                 ("dropped", dropped), *(("note", n) for n in self.notes),
                 ("folder", self.path)])


def check_config(config: Config) -> None:
    from surfcli.io import FORMATS

    if config.format not in FORMATS:
        raise InputError(f"unknown --format {config.format!r}", hint="valid: " +
                         ", ".join(FORMATS))
    if config.pose_source not in POSE_SOURCES:
        raise InputError(f"unknown --pose-source {config.pose_source!r}",
                         hint="valid: " + ", ".join(POSE_SOURCES))
    if config.units not in UNITS:
        raise InputError(f"unknown --units {config.units!r}", hint="valid: m, mm")
    from surfcli.runs.frames import DEPTH_CODECS

    if config.depth_codec not in DEPTH_CODECS:
        raise InputError(f"unknown --depth-codec {config.depth_codec!r}",
                         hint="valid: " + ", ".join(DEPTH_CODECS))
    if config.every < 1:
        raise InputError(f"--every must be >= 1, got {config.every}")
    if config.sync_tolerance_s < 0:
        raise InputError("--sync-tolerance-s must be >= 0")
    if config.start_s is not None and config.end_s is not None and \
            config.end_s < config.start_s:
        raise InputError(f"--end {config.end_s} is before --start {config.start_s}")


def read_tool_T_cam(path: str | Path) -> tuple[np.ndarray, str | None]:
    """The hand-eye ``tool_T_cam`` of a JSON file and the robot model it names, if any."""
    import json

    from surfcli.runs.jsonio import matrix4

    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot read --tool-T-cam JSON ({exc})") from None
    if isinstance(doc, dict):
        if "tool_T_cam" not in doc:
            raise InputError(f"{path}: no tool_T_cam in the file")
        return matrix4(doc["tool_T_cam"], f"{path}: tool_T_cam"), doc.get("robot")
    return matrix4(doc, f"{path}: tool_T_cam"), None


def source_digest(source: Path, files: list[Path], stop: threading.Event | None = None) -> str:
    """sha256 of a file source; of a folder, the sha256 of its files' relative paths and
    sha256s in sorted order (one digest that changes when any file read changes).
    ``stop``: set it to abandon the hashing (the digest returned is then meaningless)."""

    def file_sha(path: Path) -> str:
        h = hashlib.sha256()
        with open(path, "rb") as fh:
            while (block := fh.read(1 << 22)) and not (stop and stop.is_set()):
                h.update(block)
        return h.hexdigest()

    if source.is_file():
        return file_sha(source)
    h = hashlib.sha256()
    for f in sorted(set(files)):
        h.update(f"{f.relative_to(source)}\0{file_sha(f)}\n".encode())
    return h.hexdigest()


class _Digest(threading.Thread):
    """``source_digest`` on a thread of its own, while the frames are read and written
    (hashlib releases the GIL: on two cores the source's checksum costs no wall time)."""

    def __init__(self, source: Path, files: list[Path]):
        super().__init__(name="import-digest", daemon=True)
        self.source, self.files = source, files
        self.stop = threading.Event()
        self.value: str | None = None
        self.error: BaseException | None = None
        self.start()

    def run(self) -> None:
        try:
            self.value = source_digest(self.source, self.files, self.stop)
        except BaseException as exc:  # noqa: BLE001 - re-raised by result()
            self.error = exc

    def result(self) -> str:
        self.join()
        if self.error is not None:
            if isinstance(self.error, OSError):
                raise InputError(f"{self.source}: cannot read it to checksum it "
                                 f"({self.error})") from None
            raise self.error
        assert self.value is not None
        return self.value


def _writers() -> int:
    """Frame writer threads: one per core this process may use, at most two (one writer
    already overlaps its fsync with the reading on a single core)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else \
        (os.cpu_count() or 1)
    return max(1, min(2, cores))


def run(run: RunDir, config: Config) -> StageResult:
    """Import ``config.source`` into ``run``'s ``captures/<name>/`` (module docstring)."""
    from surfcli import console
    from surfcli.io import open_recording
    from surfcli.io.recording import ReaderOptions
    from surfcli.rig.capture import CaptureFolder
    from surfcli.runs.frame import Frame

    check_config(config)
    source = Path(config.source)
    name = check_name((source.stem or source.name) if config.name is None else config.name,
                      "capture name")
    if run.exists() and run.capture_dir(name).exists() and not config.overwrite:
        raise InputError(f"capture '{name}' exists in {run.root}",
                         hint="choose another --name or pass --overwrite")
    tool_T_cam, robot = (read_tool_T_cam(config.tool_T_cam_file)
                         if config.tool_T_cam_file else (None, None))
    opts = ReaderOptions(depth_topic=config.depth_topic, color_topic=config.color_topic,
                         info_topic=config.info_topic, pose_source=config.pose_source,
                         base_frame=config.base_frame, camera_frame=config.camera_frame,
                         joints_topic=config.joints_topic, robot=config.robot or robot,
                         tool_T_cam=tool_T_cam, sync_tolerance_s=config.sync_tolerance_s,
                         units=config.units)
    rec_src = open_recording(source, config.format, opts)  # bad input fails before any write
    folder = None
    try:
        with run.record("import", asdict(config)) as rec:
            hasher = _Digest(source, list(rec_src.inputs))
            t0 = t_last = None
            size = (0, 0)
            poses = 0
            try:
                with console.progress(f"import {name}", rec_src.count or None) as bar:
                    for i, f in enumerate(rec_src.frames(config.start_s, config.end_s,
                                                         config.every)):
                        if folder is None:
                            folder = CaptureFolder(run, name, f.depth_scale,
                                                   overwrite=config.overwrite,
                                                   writers=_writers(),
                                                   depth_codec=config.depth_codec)
                            size = (f.depth_m.shape[1], f.depth_m.shape[0])
                        if (f.depth_m.shape[1], f.depth_m.shape[0]) != size:
                            raise InputError(f"{source}: frame {i} is {f.depth_m.shape[1]}x"
                                             f"{f.depth_m.shape[0]}, the first was "
                                             f"{size[0]}x{size[1]}")
                        t0 = f.timestamp_s if t0 is None else t0
                        t_last = f.timestamp_s
                        poses += f.base_T_cam is not None
                        extra: dict[str, Any] = {"source_timestamp_s": f.timestamp_s}
                        if f.base_T_cam is None:
                            extra["pose"] = "unknown"
                        color = f.color if f.color is not None else \
                            np.full(f.depth_m.shape + (3,), 128, np.uint8)
                        folder.add(Frame(depth_m=f.depth_m, color=color, K=f.K,
                                         base_T_cam=np.eye(4) if f.base_T_cam is None
                                         else f.base_T_cam, sensor=rec_src.sensor,
                                         timestamp=f.timestamp_s - t0, index=i,
                                         joints=f.joints, extra=extra),
                                   np.eye(4) if f.base_T_cam is None else f.base_T_cam,
                                   depth_units=f.depth_units
                                   if f.depth_scale == folder.depth_scale else None)
                        bar.advance()
                if folder is None:
                    raise InputError(f"{source}: no frame left to import (dropped: " +
                                     (", ".join(f"{n} {k}" for k, n in rec_src.dropped.items())
                                      or "the recording has no depth frames") + ")")
                digest = hasher.result()
                rec.inputs.append({"path": str(source.resolve()), "sha256": digest})
                files = folder.finish({
                    "frame": "base", "units": "m", "sensor": rec_src.sensor, "rig": "import",
                    "base_T_scene": np.eye(4),
                    "tool_T_cam": tool_T_cam if tool_T_cam is not None else np.eye(4),
                    "poses_known": poses == len(folder.files),
                    "source": {"format": rec_src.format, "path": str(source.resolve()),
                               "sha256": digest, "pose_source": rec_src.pose_source}})
            except BaseException:
                hasher.stop.set()
                if folder is not None:
                    folder.discard()
                raise
            result = ImportResult(
                capture=name, path=folder.final, format=rec_src.format, source=str(source),
                source_sha256=digest, sensor=rec_src.sensor, frames=len(folder.files),
                duration_s=float(t_last - t0), resolution=size,
                pose_source=rec_src.pose_source, poses_found=poses,
                dropped=dict(rec_src.dropped), notes=list(rec_src.notes), files=files)
            cfg = run.write_config("import", asdict(config))
            for p in [*files, cfg]:
                rec.output(p, folder.sha256.get(p.name))
            rec.results.update(result.to_json())
    finally:
        rec_src.close()
    title, rows = result.table()
    return StageResult("import", result.path, result.to_json(), title, rows,
                       files=list(result.files))
