"""Recording frames from a rig into a run directory (``surfcli capture``).

Frames are written into a hidden temporary folder beside the capture and the folder is
renamed into place when the last frame and ``trajectory.json`` are complete, so a capture
killed half way leaves nothing behind, and an existing capture of the same name is replaced
only by a complete new one (and only with ``overwrite``).

On the hardware rig a failure half way (a camera that disconnects, a protective stop, a
lost connection, SIGINT/SIGTERM) keeps the frames recorded so far: the folder is completed
with a ``trajectory.json`` that says ``"complete": false`` and why it stopped, and the
exception is re-raised with the partial ``CaptureResult`` attached as ``partial_capture``.
Frame timestamps there are host seconds since the capture started, read when each frame
is taken.
"""

from __future__ import annotations

import hashlib
import math
import os
import shutil
import tempfile
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from surfcli.errors import InputError
from surfcli.rig.protocols import Rig
from surfcli.runs.atomic import fsync_file
from surfcli.runs.layout import CAPTURE_RIG as RIG_RECORD
from surfcli.runs.frames import frame_bytes, frame_filename, write_frame
from surfcli.runs.jsonio import write_json
from surfcli.runs.rundir import RunDir
from surfcli.runs.stale import clear_stale




@dataclass
class CaptureConfig:
    """Configuration of ``surfcli capture`` (written to ``config/capture.json``)."""

    rig: str = "sim"
    """Rig backend: ``sim`` (ray-cast sensor over a scene), ``replay`` (recorded frames) or
    ``hardware`` (a UR arm and a depthai camera, ``surfcli.rig.hardware``)."""
    sensor: str = "d435i"
    """Sensor model of the simulated rig (``d435i``, ``phoxi-m``)."""
    robot: str | None = None
    """``None`` for a free-flying sensor mount; a UR model (``ur3e``, ``ur5e``, ``ur10e``)
    to move the sensor with an arm."""
    seed: int = 0
    """Seed of every random process of the capture (sensor noise, pose error)."""
    pose_error_m: float = 0.0
    """Free mount: standard deviation of the reported position error per axis, metres."""
    pose_error_deg: float = 0.0
    """Free mount: standard deviation of the reported rotation error per axis, degrees."""
    speed_m_s: float = 0.05
    """Camera speed along the path, for frame timestamps (metres per second)."""
    settle_s: float = 0.0
    """Pause before each frame, seconds (added to the timestamps)."""
    sensor_overrides: dict[str, Any] = field(default_factory=dict)
    """Sensor-model parameters to override (e.g. ``{"disparity_sigma_px": 0}``)."""
    execute: bool = False
    """Hardware rig: move the arm (without it a hardware capture is a dry run)."""

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) \
                or self.seed < 0:
            raise InputError(f"seed must be an integer >= 0, got {self.seed!r}")
        # Physical ranges: a pose error beyond 10 cm or 10 degrees per axis is no longer a
        # model of an arm's or a tracker's error (the paper's rigs: about 1 mm and 0.1 deg).
        for name, value, hi, unit in (("pose error", self.pose_error_m, 0.1, "m (100 mm)"),
                                      ("pose error", self.pose_error_deg, 10.0, "deg"),
                                      ("speed", self.speed_m_s, 5.0, "m/s"),
                                      ("settle time", self.settle_s, 60.0, "s")):
            ok = isinstance(value, (int, float)) and math.isfinite(value) and 0 <= value <= hi
            if not ok or (name == "speed" and value == 0):
                raise InputError(f"{name} must be a finite number in "
                                 f"{'(0' if name == 'speed' else '[0'}, {hi:g}] {unit}, "
                                 f"got {value!r}")


def check_planned_poses(rig: Rig, planned_base_T_cam: np.ndarray) -> None:
    """Refuse camera poses that are no place for a camera, before anything moves: on or below
    the table top (scene z <= 0) or beyond the physical range (``check_scene_poses``), and on
    the simulated rig inside a closed mesh of the scene (the subject, the table)."""
    from surfcli.rig.trajectory import check_scene_poses

    P = np.asarray(planned_base_T_cam, np.float64).reshape(-1, 4, 4)
    base_T_scene = np.asarray(getattr(rig, "base_T_scene", None) if
                              getattr(rig, "base_T_scene", None) is not None else np.eye(4))
    check_scene_poses(np.linalg.solve(base_T_scene, P), "camera pose")
    raycaster = getattr(rig.camera, "raycaster", None)
    scene = getattr(raycaster, "scene", None)
    if scene is None:
        return
    inside = _inside_closed_meshes(scene, P[:, :3, 3])
    if inside.any():
        i = int(np.flatnonzero(inside)[0])
        raise InputError(f"camera pose {i + 1} of {len(P)} is inside the scene's "
                         f"{inside_name(scene, P[i, :3, 3])} (a camera cannot be there)",
                         hint="raise the pose or move it off the subject")


def _closed(triangles: np.ndarray) -> bool:
    """Every edge of the mesh is shared by exactly two triangles."""
    t = np.asarray(triangles, np.int64)
    if len(t) < 4:
        return False
    a = np.concatenate([t[:, 0], t[:, 1], t[:, 2]])
    b = np.concatenate([t[:, 1], t[:, 2], t[:, 0]])
    # each undirected edge as one integer (np.unique over rows sorts a void view: 36x
    # slower on a 159k-triangle sphere)
    key = np.sort(np.minimum(a, b) * (int(t.max()) + 1) + np.maximum(a, b))
    # every key exactly twice: equal in pairs, and each pair unlike the next
    return bool(np.array_equal(key[0::2], key[1::2]) and np.all(key[2::2] != key[1:-1:2]))


def _occupancy(mesh, points: np.ndarray) -> np.ndarray:
    import open3d as o3d

    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, np.float32)),
                     o3d.core.Tensor(np.ascontiguousarray(mesh.triangles, np.uint32)))
    occ = rc.compute_occupancy(o3d.core.Tensor(np.ascontiguousarray(points, np.float32)))
    return occ.numpy() > 0.5


def _inside_closed_meshes(scene, points: np.ndarray) -> np.ndarray:
    """(n,) bool: points (n, 3) inside some closed mesh of ``scene`` (ray parity)."""
    inside = np.zeros(len(points), bool)
    for m in scene.meshes:
        if _closed(m.triangles):
            lo, hi = m.vertices.min(axis=0), m.vertices.max(axis=0)
            box = np.all((points >= lo) & (points <= hi), axis=1)
            if box.any():
                inside[box] |= _occupancy(m, points[box])
    return inside


def inside_name(scene, point: np.ndarray) -> str:
    for m in scene.meshes:
        if _closed(m.triangles) and _occupancy(m, point[None])[0]:
            return f"{m.role} '{m.name}'"
    return "mesh"


@dataclass
class CaptureResult:
    name: str
    path: Path
    frames: int
    valid_fraction: float
    sensor: str
    seconds_robot: float
    files: list[Path]

    def summary(self) -> dict[str, Any]:
        return {"capture": self.name, "path": str(self.path), "frames": self.frames,
                "valid_pixel_fraction": round(self.valid_fraction, 4), "sensor": self.sensor,
                "robot_seconds": round(self.seconds_robot, 3)}


def _pose_entry(i: int, planned: np.ndarray, frame, fname: str) -> dict[str, Any]:
    e = {"index": i, "file": fname, "planned_base_T_cam": planned,
         "base_T_cam": frame.base_T_cam, "timestamp": frame.timestamp}
    if frame.base_T_cam_true is not None:
        e["base_T_cam_true"] = frame.base_T_cam_true
    if frame.joints is not None:
        e["joints"] = frame.joints
    if frame.extra:
        e["extra"] = frame.extra
    return e


class CaptureFolder:
    """A capture folder being written: frames go into a hidden temporary folder beside
    ``captures/<name>/`` that ``finish`` renames into place (see the module docstring).

    Used by ``record`` (a rig's frames) and by ``surfcli import`` (a recording's frames), so
    both write the same files the same way. ``discard`` removes the temporary folder.

    ``writers > 0`` encodes, writes and fsyncs frames on that many threads while the caller
    produces the next frame (zlib, JPEG, file writes and fsync release the GIL); ``add``
    then returns before the frame is on disk, and a write's error surfaces at a later
    ``add`` or at ``finish``. The folder is still renamed into place only once every frame
    is written and synced, so a failure leaves nothing partial. ``sha256`` maps each
    written file name to the digest of its bytes, hashed from memory as it is written.
    """

    def __init__(self, run: RunDir, name: str, depth_scale: float, overwrite: bool = False,
                 color_codec: str = "jpeg", writers: int = 0, depth_codec: str = "deflate"):
        self.name = name
        self.final = run.capture_dir(name)
        if self.final.exists() and not overwrite:
            raise InputError(f"capture '{name}' exists in {run.root}",
                             hint="choose another --name or pass --overwrite")
        self.depth_scale = depth_scale
        self.color_codec = color_codec
        self.depth_codec = depth_codec
        self.final.parent.mkdir(parents=True, exist_ok=True)
        clear_stale(self.final.parent)
        # the PID in the name tells the next command whether the folder's owner is still alive
        self.tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{name}-{os.getpid()}-",
                                         dir=self.final.parent))
        self.entries: list[dict[str, Any]] = []
        self.files: list[str] = []
        self.valid: list[float] = []
        self.sha256: dict[str, str] = {}
        self._writers = writers
        self._pool = ThreadPoolExecutor(writers, thread_name_prefix="frame-writer") \
            if writers > 0 else None
        self._pending: deque[Future] = deque()

    def add(self, frame, planned_base_T_cam: np.ndarray,
            depth_units: np.ndarray | None = None) -> None:
        """Write one frame (synced by ``finish`` or by its writer thread) and its pose entry.
        ``depth_units``: the frame's depth already in uint16 units of the capture's
        ``depth_scale`` (``runs.frames.frame_bytes``)."""
        fname = frame_filename(len(self.files))
        if self._pool is None:
            write_frame(self.tmp / fname, frame, depth_scale=self.depth_scale,
                        color_codec=self.color_codec, durable=False, depth_units=depth_units,
                        depth_codec=self.depth_codec)
        else:
            # a bounded queue: at most a few frames wait in memory for a writer
            while len(self._pending) > 2 * self._writers:
                self._pending.popleft().result()
            self._pending.append(self._pool.submit(self._write, fname, frame, depth_units))
        self.files.append(fname)
        self.valid.append(float(np.count_nonzero(frame.depth_m > 0)) / frame.depth_m.size)
        self.entries.append(_pose_entry(frame.index, planned_base_T_cam, frame, fname))

    def _write(self, fname: str, frame, depth_units: np.ndarray | None) -> None:
        data = frame_bytes(frame, self.depth_scale, self.color_codec, depth_units,
                           self.depth_codec)
        # straight into the hidden folder: it becomes visible only by the rename in finish
        fd = os.open(self.tmp / fname, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
            os.fsync(fd)
        finally:
            os.close(fd)
        self.sha256[fname] = hashlib.sha256(data).hexdigest()

    def _drain(self) -> None:
        """Wait for every queued frame write; raise the first one's error."""
        while self._pending:
            self._pending.popleft().result()
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def finish(self, body: dict[str, Any], rig_record: dict[str, Any] | None = None
               ) -> list[Path]:
        """Write ``trajectory.json`` (``body`` plus the poses) and, given one, the capture's
        own rig record, sync the frames and rename the folder into place, replacing an older
        capture of the name only now. Returns the final paths of the files."""
        threaded = self._pool is not None
        self._drain()
        write_json(self.tmp / "trajectory.json", "trajectory", 1,
                   {**body, "poses": self.entries})
        extra = []
        if rig_record is not None:
            # the run's rig/rig.json describes the rig of the last capture that wrote it; a
            # replay or another rig must not lose the one that recorded this capture
            write_json(self.tmp / RIG_RECORD, "rig", 1, rig_record)
            extra.append(RIG_RECORD)
        if not threaded:  # the writer threads synced theirs
            for fname in self.files:
                fsync_file(self.tmp / fname)
        if self.final.exists():
            old = self.final.with_name(f".old-{self.name}-{os.getpid()}")
            os.replace(self.final, old)
            os.replace(self.tmp, self.final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(self.tmp, self.final)
        return [self.final / f for f in [*self.files, "trajectory.json", *extra]]

    def discard(self) -> None:
        for fut in self._pending:
            fut.cancel()
        try:
            self._drain()
        except Exception:  # noqa: BLE001 - discarding after an error: the folder goes anyway
            pass
        shutil.rmtree(self.tmp, ignore_errors=True)


def record(run: RunDir, name: str, rig: Rig, planned_base_T_cam: np.ndarray,
           config: CaptureConfig, depth_scale: float, overwrite: bool = False,
           on_frame: Callable[[int], None] | None = None) -> CaptureResult:
    """Move through ``planned_base_T_cam`` (n, 4, 4), capture a frame at each pose, and
    write the capture folder ``captures/<name>/`` atomically (see module docstring)."""
    if config.rig != "replay":
        check_planned_poses(rig, planned_base_T_cam)
    folder = CaptureFolder(run, name, depth_scale, overwrite=overwrite)
    hardware = config.rig == "hardware"
    entries = folder.entries
    t, t0 = 0.0, time.monotonic()

    def result() -> CaptureResult:
        return CaptureResult(name=name, path=folder.final, frames=len(entries),
                             valid_fraction=float(np.mean(folder.valid)) if folder.valid
                             else 0.0,
                             sensor=entries[0].get("extra", {}).get("sensor", config.sensor)
                             if entries else config.sensor,
                             seconds_robot=t, files=[folder.final / f for f in folder.files] +
                             [folder.final / "trajectory.json", folder.final / RIG_RECORD])

    def finish(stopped: str | None = None) -> None:
        body = {"frame": "base", "units": "m",
                "sensor": config.sensor if config.rig == "sim" else rig.camera.name,
                "rig": config.rig, "base_T_scene": rig.base_T_scene,
                "tool_T_cam": rig.tool_T_cam}
        if hardware:
            body["complete"] = stopped is None
            body["planned_frames"] = len(planned_base_T_cam)
            if stopped is not None:
                body["stopped"] = stopped
        folder.finish(body, rig.describe())

    try:
        prev = None
        for i, pose in enumerate(planned_base_T_cam):
            if not hardware:
                if prev is not None:
                    t += float(np.linalg.norm(pose[:3, 3] - prev[:3, 3])) / config.speed_m_s
                t += config.settle_s
            prev = pose
            rig.move_camera(pose)
            if hardware:  # the arm has arrived and settled: host time of the frame
                t = time.monotonic() - t0
            frame = rig.capture(index=i, timestamp=t)
            if config.rig == "replay" and not np.any(np.isfinite(frame.depth_m) &
                                                     (frame.depth_m > 0)):
                raise InputError(f"replayed frame {i} (for pose {i + 1} of "
                                 f"{len(planned_base_T_cam)}) has no valid depth (all NaN or "
                                 f"zero)", hint="replay from a capture with real frames")
            folder.add(frame, pose)
            if on_frame:
                on_frame(i)
        finish()
    except BaseException as exc:
        if hardware and entries and folder.tmp.is_dir():
            try:
                finish(stopped=f"{type(exc).__name__}: {exc}")
                exc.partial_capture = result()  # type: ignore[attr-defined]
            except Exception:  # noqa: BLE001 - keep the original failure
                folder.discard()
        else:
            folder.discard()
        raise
    return result()


def config_dict(config: CaptureConfig) -> dict[str, Any]:
    return asdict(config)
