"""RealSense recordings: ``.bag`` (librealsense's ROS 1 layout) and ``.db3`` (the ROS 2 layout
librealsense 2.56+ writes), played back by librealsense itself (``pyrealsense2``, the optional
extra ``surfcli[realsense]``).

Why librealsense rather than reading the messages with rosbags: its playback reads both
layouts the way it wrote them (the ``.db3`` layout carries librealsense's own topic tree,
option messages and PNG-compressed images), applies the recorded depth units, and its
``align`` block registers depth to the colour camera with the recorded intrinsics and
depth-to-colour extrinsics, which surfcli would otherwise have to re-implement. Without
pyrealsense2 a RealSense recording can still be imported message by message with
``--format rosbag`` and its ``/device_0/...`` topics (no alignment: depth and colour must
have the same size; docs/import.md).

Read: the first z16 depth stream and the first colour stream (depth aligned to colour, ``K``
the colour camera's; not aligned when the colour camera is the depth camera), the depth
units (the depth sensor's recorded ``Depth Units``), frame time stamps (ms of the recorded
clock). Not read: infrared, IMU, pose streams, distortion coefficients (``K`` only), and a
RealSense recording has no robot pose (poses are ``none``).
"""

from __future__ import annotations

import queue
import sqlite3
import threading
from pathlib import Path
from typing import Iterator

import numpy as np

from surfcli.errors import InputError
from surfcli.io.recording import ReaderOptions, RecordedFrame, Recording

TOPIC_PREFIX = "/device_0/"


def detect(path: Path) -> bool:
    """A ``.bag`` or ``.db3`` whose topics are librealsense's ``/device_0/...`` tree."""
    try:
        if path.is_file() and path.suffix.lower() == ".db3":
            with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as con:
                names = [r[0] for r in con.execute("SELECT name FROM topics")]
        elif path.is_file() and path.suffix.lower() == ".bag":
            from rosbags.rosbag1 import Reader

            with Reader(path) as r:
                names = [c.topic for c in r.connections]
        else:
            return False
    except Exception:  # noqa: BLE001 - not readable: the rosbag reader says why
        return False
    return any(n.startswith(TOPIC_PREFIX) for n in names)


def _rs():
    try:
        import pyrealsense2 as rs
    except ImportError:
        raise InputError("reading a RealSense recording needs pyrealsense2",
                         hint="pip install pyrealsense2 (surfcli's realsense extra), or read "
                              "its messages with --format rosbag and its /device_0/... "
                              "topics") from None
    return rs


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


def _color_formats(rs) -> tuple:
    return (rs.format.rgb8, rs.format.bgr8, rs.format.rgba8, rs.format.bgra8)


def _same_camera(a, b) -> bool:
    """Two video stream profiles of one camera: the same intrinsics (size, K, distortion)
    and identity extrinsics between them."""
    ia = a.as_video_stream_profile().get_intrinsics()
    ib = b.as_video_stream_profile().get_intrinsics()
    same = (ia.width, ia.height, ia.model) == (ib.width, ib.height, ib.model) and np.allclose(
        [ia.fx, ia.fy, ia.ppx, ia.ppy, *ia.coeffs], [ib.fx, ib.fy, ib.ppx, ib.ppy, *ib.coeffs],
        rtol=0, atol=1e-6)
    if not same:
        return False
    try:
        e = a.get_extrinsics_to(b)
    except RuntimeError:  # no extrinsics recorded between them: not known to be one camera
        return False
    return np.allclose(e.rotation, np.eye(3).ravel(), atol=1e-9) and \
        np.allclose(e.translation, 0, atol=1e-9)


def _depth_messages(path: Path) -> int:
    """Depth images in the file (the progress bar's total; 0 when it cannot be counted)."""
    try:
        if path.suffix.lower() == ".db3":
            with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as con:
                return int(con.execute(
                    "SELECT COUNT(*) FROM messages JOIN topics ON topics.id = "
                    "messages.topic_id WHERE topics.name LIKE '/device_0/sensor_%/Depth_%/"
                    "image/data%'").fetchone()[0])
        from rosbags.rosbag1 import Reader

        with Reader(path) as r:
            return sum(c.msgcount for c in r.connections
                       if "/Depth_" in c.topic and c.topic.endswith("/image/data"))
    except Exception:  # noqa: BLE001 - unreadable: librealsense's playback says why
        return 0


class _Playback:
    """One stream of a recording, played back by a playback device of its own.

    Frames are taken in file order by a callback that waits while the reader is busy (played
    back not in real time, librealsense's frames are "blocking": playback then waits too, so
    no frame is dropped). One device per stream because a playback device starts reading
    when its first sensor starts: a second sensor started after it misses the frames read
    before (the colour stream's first frame, in 7 of 15 runs), and pausing playback while
    the sensors start deadlocks: pyrealsense2's ``resume`` holds the GIL while it waits for
    playback's thread, which waits for a callback that needs the GIL."""

    QUEUE = 4  # frames between librealsense's thread and the reader
    START_S = 30.0  # a stream that has neither played nor ended by then is taken as empty

    def __init__(self, rs, source: Path, index: int):
        self.rs = rs
        self.dev = rs.context().load_device(str(source))
        self.playback = self.dev.as_playback()
        self.playback.set_real_time(False)  # every frame, as fast as it decodes
        self.sensor, self.profile = _profiles(self.dev)[index]
        self.queue: queue.Queue = queue.Queue(maxsize=self.QUEUE)
        self.closed = threading.Event()
        self.started = self.seen = False

    def _take(self, frame) -> None:
        while not self.closed.is_set():
            try:
                self.queue.put(frame, timeout=0.1)
                return
            except queue.Full:
                continue

    def start(self) -> None:
        self.sensor.open(self.profile)
        self.started = True
        self.sensor.start(self._take)

    def next(self):
        """The next frame, or None at the end of the file (playback has stopped itself
        there, after every frame was handed over)."""
        waited = 0.0
        while True:
            try:
                f = self.queue.get(timeout=0.05)
                self.seen = True
                return f
            except queue.Empty:
                status = self.playback.current_status()
                if status == self.rs.playback_status.playing:
                    self.seen = True  # stopped, before it plays, is not the end
                elif self.seen or waited > self.START_S:
                    try:
                        return self.queue.get_nowait()
                    except queue.Empty:
                        return None
                waited += 0.05

    def close(self) -> None:
        self.closed.set()  # the callback stops waiting for the reader
        while True:
            try:
                self.queue.get_nowait()
            except queue.Empty:
                break
        if self.started:
            for step in (self.sensor.stop, self.sensor.close):
                try:
                    step()
                except RuntimeError:
                    pass
            self.started = False
        self.sensor = self.profile = self.playback = self.dev = None


def _profiles(dev) -> list:
    return [(s, p) for s in dev.query_sensors() for p in s.get_stream_profiles()]


class RealsenseRecording(Recording):
    """Plays a recording back with librealsense, stream by stream, without its pipeline.

    librealsense's ``pipeline`` (and a ``syncer`` on playback) pairs frames by their arrival
    on per-stream threads: played back faster than real time it hands out the first depth
    frame without colour (dropped by a pipeline that waits for both streams), pairs a depth
    frame with the previous colour frame, and splits the last pair. So depth and colour are
    played back each by a playback device of its own (``_Playback``), each depth frame is
    paired with the colour frame nearest in time within the sync tolerance (as the rosbag
    reader does), the pair is made one frameset (a ``processing_block`` composite) and that
    is aligned by ``rs.align`` with the recorded depth-to-colour extrinsics.
    """

    def __init__(self, source: Path, opts: ReaderOptions):
        super().__init__(source=source, format="realsense")
        if opts.pose_source not in ("auto", "none"):
            raise InputError(f"{source}: a RealSense recording has no {opts.pose_source} "
                             "poses", hint="use --pose-source none")
        if opts.depth_topic or opts.color_topic or opts.info_topic:
            raise InputError("--depth-topic, --color-topic and --info-topic are for "
                             "--format rosbag; a RealSense recording is read by stream")
        rs = self.rs = _rs()
        self.inputs = [source]
        self.tol_ms = 1e3 * float(opts.sync_tolerance_s)
        self.count = _depth_messages(source)
        self.held: list = []
        self.blocks: list = []
        try:
            self.dev = rs.context().load_device(str(source))  # describes it; not played
            profiles = _profiles(self.dev)
        except RuntimeError as exc:
            raise InputError(f"{source}: librealsense cannot play it ({_one_line(exc)})") from None
        depth = next(((s, p) for s, p in profiles if p.stream_type() == rs.stream.depth
                      and p.format() == rs.format.z16), None)
        color = next(((s, p) for s, p in profiles if p.stream_type() == rs.stream.color
                      and p.is_video_stream_profile()), None)
        if depth is None:
            raise InputError(f"{source}: the recording has no depth stream (z16)",
                             hint="its streams: " + (", ".join(
                                 f"{str(p.stream_type()).split('.')[-1]} "
                                 f"{str(p.format()).split('.')[-1]}" for _, p in profiles)
                                 or "none"))
        if color is not None and color[1].format() not in _color_formats(rs):
            raise InputError(f"{source}: colour format {color[1].format()} is not supported",
                             hint="rgb8, bgr8, rgba8 or bgra8")
        self.depth_units = float(depth[0].as_depth_sensor().get_depth_scale())
        if not self.depth_units > 0:
            raise InputError(f"{source}: the recording's depth units are {self.depth_units}")
        self.has_color = color is not None
        # depth is aligned to colour unless the colour camera is the depth camera (a
        # recording of already aligned streams): then alignment would only resample
        self.align = rs.align(rs.stream.color) if self.has_color and not \
            _same_camera(depth[1], color[1]) else None
        dev = self.dev
        name = dev.get_info(rs.camera_info.name) if dev.supports(rs.camera_info.name) else "?"
        self.sensor = f"realsense:{name}"
        self.depth_i = next(i for i, (_, q) in enumerate(profiles) if q is depth[1])
        self.color_i = next(i for i, (_, q) in enumerate(profiles) if q is color[1]) \
            if color is not None else None
        self.streams: list[_Playback] = []

    def _open_streams(self):
        """Depth and colour playback, the colour camera's extrinsics from depth registered
        between the two devices' profiles (each device knows only its own)."""
        rs = self.rs
        try:
            d = _Playback(rs, self.source, self.depth_i)
            self.streams.append(d)
            c = None
            if self.color_i is not None:
                c = _Playback(rs, self.source, self.color_i)
                self.streams.append(c)
                if self.align is not None:
                    own = _profiles(d.dev)[self.color_i][1]
                    d.profile.register_extrinsics_to(c.profile, d.profile.get_extrinsics_to(own))
        except RuntimeError as exc:
            raise InputError(f"{self.source}: librealsense cannot play it ({_one_line(exc)})") \
                from None
        for st in self.streams:
            st.start()
        return d, c

    def _frames(self) -> Iterator[RecordedFrame]:
        rs = self.rs
        self.dev = None  # the device that described the recording
        depth, color = self._open_streams()
        composite = rs.frame_queue(2, keep_frames=True)
        partner: list = [None]
        block = rs.processing_block(
            lambda f, src: src.frame_ready(src.allocate_composite_frame([f, partner[0]])))
        block.start(composite)
        colors: list = []
        self.held = [colors, partner]  # librealsense frames, released by close()
        self.blocks = [block, composite]
        last = [None]
        color_ended = color is None
        while True:
            d = depth.next()
            if d is None:
                break
            t = d.get_timestamp()
            c = None
            if color is not None:
                # colour frames until one later than the tolerance window, or the end
                while not color_ended and (not colors or
                                           colors[-1].get_timestamp() <= t + self.tol_ms):
                    f = color.next()
                    if f is None:
                        color_ended = True
                    else:
                        colors.append(f)
                colors[:] = [f for f in colors if f.get_timestamp() >= t - self.tol_ms]
                c = min(colors, key=lambda f: abs(f.get_timestamp() - t), default=None)
                if c is None or abs(c.get_timestamp() - t) > self.tol_ms + 1e-6:
                    self.dropped["no colour frame within the sync tolerance"] += 1
                    continue
            if c is None or self.align is None:
                out = self._frame(d, c, last)
            else:
                partner[0] = c
                block.invoke(d)
                fs = composite.wait_for_frame().as_frameset()
                partner[0] = None
                fs = self.align.process(fs)
                out = self._frame(fs.get_depth_frame(), fs.get_color_frame(), last)
            if out is not None:
                yield out

    def _frame(self, d, c, last) -> RecordedFrame | None:
        rs = self.rs
        t = float(d.get_timestamp()) * 1e-3
        if last[0] is not None and t <= last[0]:
            self.dropped["time stamp not after the previous frame's"] += 1
            return None
        last[0] = t
        color = None
        if c is not None:
            color = np.asanyarray(c.get_data())
            fmt = c.profile.format()
            if fmt == rs.format.bgr8:
                color = color[..., ::-1]
            elif fmt == rs.format.bgra8:
                color = color[..., [2, 1, 0]]
            elif fmt == rs.format.rgba8:
                color = color[..., :3]
            color = np.array(color, dtype=np.uint8)  # a copy: the frame's memory is reused
        intr = d.profile.as_video_stream_profile().get_intrinsics()
        K = np.array([[intr.fx, 0, intr.ppx], [0, intr.fy, intr.ppy], [0, 0, 1.0]])
        raw = np.array(np.asanyarray(d.get_data()), dtype=np.uint16)
        return RecordedFrame(depth_m=raw.astype(np.float32) * np.float32(self.depth_units),
                             depth_scale=self.depth_units, color=color, K=K,
                             timestamp_s=t, depth_units=raw)

    def close(self) -> None:
        for st in self.streams:
            st.close()
        # librealsense objects are released here, not at interpreter exit: destroyed then,
        # after their threads, a frame or device still referenced aborts the process
        for held in self.held:
            held.clear()
        self.held, self.blocks, self.streams = [], [], []
        self.align = self.dev = None
