"""ROS 1 bags, ROS 2 bags (sqlite3 ``.db3`` or a bag folder) and MCAP files, read with
``rosbags`` (pure Python; it deserialises ROS 1 and CDR messages without a ROS install).

Read: ``sensor_msgs/Image`` or ``CompressedImage`` on the depth topic (``16UC1``/``mono16``
millimetres, ``32FC1`` metres; compressed: 16-bit PNG or ``compressedDepth`` PNG), the colour
topic (``rgb8``, ``bgr8``, ``rgba8``, ``bgra8``, ``mono8``; compressed: JPEG or PNG),
``sensor_msgs/CameraInfo`` (``K``; its size must match depth). Poses, by ``pose_source``:
``tf`` chains ``tf2_msgs/TFMessage`` on ``/tf`` and ``/tf_static`` from ``base_frame`` to
``camera_frame`` (the camera's optical frame, z forward); ``joints`` takes
``sensor_msgs/JointState`` of a UR arm (the six UR joint names, any prefix) through surfcli's
forward kinematics and ``tool_T_cam`` (flange to optical frame).

Times are the messages' ``header.stamp`` (the bag's receive time when a stamp is zero).
Each depth image is paired with the colour image nearest in time within the sync
tolerance; poses are interpolated at the depth time stamp (``surfcli.io.poses``).
"""

from __future__ import annotations

import io
from collections import deque
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from surfcli.errors import InputError
from surfcli.io.poses import PoseTrack, VectorTrack
from surfcli.io.recording import (ReaderOptions, RecordedFrame, Recording, check_sizes,
                                  need_pose)

IMAGE = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
INFO = "sensor_msgs/msg/CameraInfo"
TF = "tf2_msgs/msg/TFMessage"
JOINTS = "sensor_msgs/msg/JointState"
UR_JOINTS = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint",
             "wrist_2_joint", "wrist_3_joint")
SUFFIXES = (".bag", ".db3", ".mcap")
FLOAT_DEPTH_SCALE = 1e-4  # 32FC1 metres are stored in 0.1 mm units (surfcli's d435i step)


def detect(path: Path) -> bool:
    return (path.is_file() and path.suffix.lower() in SUFFIXES) or \
        (path.is_dir() and (path / "metadata.yaml").is_file())


def typestore(ros1: bool):
    """rosbags' message types of ROS 1 Noetic or ROS 2 Humble, with ``tf2_msgs/TFMessage``
    (not in rosbags' stores)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", TF))
    return ts


def open_bag(path: Path):
    """An opened ``rosbags`` AnyReader, or InputError for what is not a readable bag."""
    from rosbags.highlevel import AnyReader

    if path.is_dir() and not (path / "metadata.yaml").is_file():
        raise InputError(f"{path}: not a ROS 2 bag folder (no metadata.yaml)")
    # ROS 2 bags written before Iron carry no message definitions: the Humble ones decode them.
    try:
        reader = AnyReader([path], default_typestore=typestore(ros1=False))
        reader.open()
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001 - rosbags raises many kinds for a bad file
        raise InputError(f"{path}: not a readable bag (truncated or corrupt: "
                         f"{type(exc).__name__}: {exc})".replace("\n", " ")) from None
    return reader


def topic_list(reader) -> str:
    return ", ".join(sorted(f"{c.topic} ({c.msgtype.split('/')[-1]})"
                            for c in {c.topic: c for c in reader.connections}.values()))


def _stamp(msg: Any, bag_ns: int) -> float:
    st = msg.header.stamp
    s = float(st.sec) + 1e-9 * float(st.nanosec)
    return s if s > 0 else bag_ns * 1e-9


def _pick(reader, given: str | None, types: tuple[str, ...], role: str, prefer: tuple[str, ...],
          avoid: tuple[str, ...] = (), required: bool = True):
    """The connections of the topic named ``given``, or the only topic of ``types`` whose name
    contains one of ``prefer`` (and none of ``avoid``)."""
    conns = [c for c in reader.connections if c.msgtype in types]
    if given is not None:
        hit = [c for c in reader.connections if c.topic == given]
        if not hit:
            raise InputError(f"{reader.paths[0]}: no topic {given} ({role}); the bag has: "
                             f"{topic_list(reader)}")
        if hit[0].msgtype not in types:
            raise InputError(f"{reader.paths[0]}: topic {given} is {hit[0].msgtype}, the {role} "
                             f"must be {' or '.join(types)}")
        return hit
    cand = sorted({c.topic for c in conns if any(p in c.topic.lower() for p in prefer)
                   and not any(a in c.topic.lower() for a in avoid)})
    if len(cand) != 1:
        if not required and not cand:
            return []
        raise InputError(f"{reader.paths[0]}: " + (f"several {role} topics ({', '.join(cand)})"
                                                   if cand else f"no {role} topic found") +
                         f"; name it with --{role}-topic; the bag has: {topic_list(reader)}")
    return [c for c in conns if c.topic == cand[0]]


def decode_depth(msg: Any, what: str,
                 unit_m: float = 1e-3) -> tuple[np.ndarray, float, np.ndarray | None]:
    """(h, w) float32 metres, the source's metres per unit and, for 16-bit depth, the
    (h, w) uint16 image in those units; ``unit_m`` is the metres of one 16-bit unit (ROS's
    millimetre unless the recording says otherwise)."""
    if hasattr(msg, "encoding"):
        enc = msg.encoding.lower()
        h, w, step = int(msg.height), int(msg.width), int(msg.step)
        data = np.asarray(msg.data, dtype=np.uint8)
        if enc in ("16uc1", "mono16"):
            dt, scale = np.dtype(">u2" if msg.is_bigendian else "<u2"), unit_m
        elif enc == "32fc1":
            dt, scale = np.dtype(">f4" if msg.is_bigendian else "<f4"), FLOAT_DEPTH_SCALE
        else:
            raise InputError(f"{what}: depth encoding {msg.encoding!r} is not supported",
                             hint="supported: 16UC1 or mono16 (mm), 32FC1 (m)")
        if step < w * dt.itemsize or data.size < h * step:
            raise InputError(f"{what}: depth image of {w}x{h} has {data.size} bytes, step {step}")
        img = data[:h * step].reshape(h, step)[:, :w * dt.itemsize].copy().view(dt)
        if dt.kind == "u":
            units = img.astype(np.uint16, copy=False)
            return np.multiply(units, np.float32(scale), dtype=np.float32), scale, units
        return np.nan_to_num(img.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0), scale, \
            None
    fmt = msg.format.lower()
    buf = np.asarray(msg.data, dtype=np.uint8).tobytes()
    if "compresseddepth" in fmt:
        if "16uc1" not in fmt and "mono16" not in fmt:
            raise InputError(f"{what}: compressedDepth format {msg.format!r} is not supported",
                             hint="supported: 16UC1 compressedDepth png")
        buf = buf[12:]  # compressed_depth_image_transport's ConfigHeader before the PNG
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(buf)) as im:
            img = np.asarray(im)
    except (OSError, UnidentifiedImageError) as exc:
        raise InputError(f"{what}: compressed depth {msg.format!r} does not decode ({exc})") \
            from None
    if img.ndim != 2 or img.dtype.itemsize < 2:
        raise InputError(f"{what}: compressed depth must be a 16-bit single-channel image, "
                         f"got {img.dtype} {img.shape}")
    units = img.astype(np.uint16)
    return np.multiply(units, np.float32(unit_m), dtype=np.float32), unit_m, units


def decode_color(msg: Any, what: str) -> np.ndarray:
    """(h, w, 3) uint8 RGB."""
    if hasattr(msg, "encoding"):
        enc = msg.encoding.lower()
        ch = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}.get(enc)
        if ch is None:
            raise InputError(f"{what}: colour encoding {msg.encoding!r} is not supported",
                             hint="supported: rgb8, bgr8, rgba8, bgra8, mono8")
        h, w, step = int(msg.height), int(msg.width), int(msg.step)
        data = np.asarray(msg.data, dtype=np.uint8)
        if step < w * ch or data.size < h * step:
            raise InputError(f"{what}: colour image of {w}x{h} has {data.size} bytes")
        img = data[:h * step].reshape(h, step)[:, :w * ch].reshape(h, w, ch)
        if ch == 1:
            return np.repeat(img, 3, axis=2)
        return np.ascontiguousarray(img[..., 2::-1] if enc.startswith("bgr") else img[..., :3])
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(np.asarray(msg.data, dtype=np.uint8).tobytes())) as im:
            rgb = np.asarray(im.convert("RGB"))
    except (OSError, UnidentifiedImageError) as exc:
        raise InputError(f"{what}: compressed colour {msg.format!r} does not decode ({exc})") \
            from None
    return rgb


def camera_K(msg: Any) -> tuple[np.ndarray, tuple[int, int]]:
    k = getattr(msg, "k", None)
    k = getattr(msg, "K") if k is None else k
    return np.asarray(k, dtype=np.float64).reshape(3, 3), (int(msg.width), int(msg.height))


class TfTree:
    """Every TF edge of a bag (child -> parent), looked up at a time (``PoseTrack``)."""

    def __init__(self, tolerance_s: float):
        self.tol = tolerance_s
        self.samples: dict[str, tuple[str, list[float], list[np.ndarray], bool]] = {}

    def add(self, msg: Any, static: bool) -> None:
        from surfcli.io.poses import pose_matrices

        for tr in msg.transforms:
            parent, child = tr.header.frame_id.lstrip("/"), tr.child_frame_id.lstrip("/")
            t, q = tr.transform.translation, tr.transform.rotation
            T = pose_matrices([t.x, t.y, t.z], [q.x, q.y, q.z, q.w])[0]
            stamp = float(tr.header.stamp.sec) + 1e-9 * float(tr.header.stamp.nanosec)
            entry = self.samples.setdefault(child, (parent, [], [], static))
            entry[1].append(stamp)
            entry[2].append(T)

    def finish(self) -> None:
        self.tracks = {c: (p, PoseTrack(np.array(ts), np.stack(Ts), np.inf if st else self.tol),
                           st) for c, (p, ts, Ts, st) in self.samples.items()}

    def frames(self) -> list[str]:
        return sorted(set(self.tracks) | {p for p, _, _ in self.tracks.values()})

    def _to_root(self, frame: str) -> list[str]:
        chain = [frame]
        while chain[-1] in self.tracks and len(chain) < 256:
            chain.append(self.tracks[chain[-1]][0])
        return chain

    def check(self, base: str, cam: str, what: str) -> None:
        known = self.frames()
        for f in (base, cam):
            if f not in known:
                raise InputError(f"{what}: TF has no frame {f!r}; frames: {', '.join(known)}")
        if self._to_root(base)[-1] != self._to_root(cam)[-1]:
            raise InputError(f"{what}: the TF chain from {base} to {cam} does not connect "
                             f"({base} ends at {self._to_root(base)[-1]}, {cam} at "
                             f"{self._to_root(cam)[-1]})")

    def _root_T(self, frame: str, t: float) -> np.ndarray | None:
        T = np.eye(4)
        f = frame
        while f in self.tracks:
            parent, track, static = self.tracks[f]
            # A static transform holds at every time (tf2's /tf_static semantics).
            step = track.T[-1] if static else track.at(t)
            if step is None:
                return None
            T = step @ T
            f = parent
        return T

    def lookup(self, base: str, cam: str, t: float) -> np.ndarray | None:
        a, b = self._root_T(base, t), self._root_T(cam, t)
        return None if a is None or b is None else np.linalg.solve(a, b)


class RosbagRecording(Recording):
    def __init__(self, source: Path, opts: ReaderOptions):
        super().__init__(source=source, format="rosbag")
        self.opts = opts
        self.reader = r = open_bag(source)
        try:
            self._setup(r, opts)
        except BaseException:
            r.close()
            raise

    def _setup(self, r, opts: ReaderOptions) -> None:
        src = str(self.source)
        self.depth_c = _pick(r, opts.depth_topic, IMAGE, "depth", ("depth",))
        self.color_c = _pick(r, opts.color_topic, IMAGE, "color", ("color", "rgb", "image"),
                             avoid=("depth",), required=opts.color_topic is not None)
        ns = self.depth_c[0].topic.rsplit("/", 2)[0]
        infos = [c for c in r.connections if c.msgtype == INFO]
        if opts.info_topic is None:  # the depth image's own camera_info, else the only one
            same = sorted({c.topic for c in infos if c.topic.startswith(ns)})
            pool = same if len(same) == 1 else sorted({c.topic for c in infos})
            if len(pool) != 1:
                raise InputError(f"{src}: " + ("no CameraInfo topic" if not pool else
                                               f"several CameraInfo topics ({', '.join(pool)})")
                                 + f"; name it with --info-topic; the bag has: {topic_list(r)}")
            opts.info_topic = pool[0]
        self.info_c = _pick(r, opts.info_topic, (INFO,), "info", ())
        self.count = sum(c.msgcount for c in self.depth_c)
        self.inputs = [self.source] if self.source.is_file() else \
            sorted(p for p in self.source.iterdir() if p.is_file())
        tf_c = [c for c in r.connections if c.msgtype == TF and c.topic in ("/tf", "/tf_static")]
        joint_c = [c for c in r.connections if c.msgtype == JOINTS and
                   (opts.joints_topic is None or c.topic == opts.joints_topic)]
        mode = opts.pose_source
        if mode == "auto":
            mode = "tf" if tf_c and opts.base_frame and opts.camera_frame else \
                "joints" if joint_c and opts.tool_T_cam is not None else "none"
        if mode == "file":
            raise InputError(f"{src}: --pose-source file is for folders; a bag has tf or joints")
        self.pose_source = mode
        # Small messages first: CameraInfo, TF and joint states are read in one pass so that
        # each frame finds them by time stamp.
        wanted = self.info_c + (tf_c if mode == "tf" else []) + \
            (joint_c if mode == "joints" else [])
        self.infos: list[tuple[float, np.ndarray, tuple[int, int]]] = []
        self.tf = TfTree(opts.sync_tolerance_s)
        jt, jq = [], []
        for conn, bag_ns, raw in r.messages(connections=wanted):
            msg = self._deser(raw, conn)
            if conn.msgtype == INFO:
                K, size = camera_K(msg)
                self.infos.append((_stamp(msg, bag_ns), K, size))
            elif conn.msgtype == TF:
                self.tf.add(msg, conn.topic == "/tf_static")
            else:
                q = self._ur_joints(msg, src)
                if q is not None:
                    jt.append(_stamp(msg, bag_ns))
                    jq.append(q)
        if not self.infos:
            raise InputError(f"{src}: {opts.info_topic} has no messages")
        self.infos.sort(key=lambda x: x[0])
        if mode == "tf":
            if not (opts.base_frame and opts.camera_frame):
                raise InputError(f"{src}: --pose-source tf needs --base-frame and --camera-frame",
                                 hint="TF frames: " + (", ".join(self._tf_frames(tf_c)) or
                                                       "none (the bag has no /tf)"))
            if not tf_c:
                raise InputError(f"{src}: --pose-source tf but the bag has no /tf or /tf_static; "
                                 f"the bag has: {topic_list(r)}")
            self.tf.finish()
            self.tf.check(opts.base_frame, opts.camera_frame, src)
        elif mode == "joints":
            if opts.tool_T_cam is None or opts.robot is None:
                raise InputError(f"{src}: --pose-source joints needs --robot and --tool-T-cam")
            if not jt:
                raise InputError(f"{src}: no JointState message names the six UR joints; "
                                 f"the bag has: {topic_list(r)}")
            from surfcli.robot.models import get_robot

            self.robot = get_robot(opts.robot)
            self.joints = VectorTrack(np.array(jt), np.stack(jq), opts.sync_tolerance_s)
        self.sensor = f"rosbag:{self.depth_c[0].topic}"
        self.rs_depth_units = self._librealsense_depth_units(r)

    def _librealsense_depth_units(self, r) -> float | None:
        """A RealSense recording's 16-bit depth is in its sensor's recorded ``Depth Units``
        option (metres per unit: 1 mm on a D435, 0.1 mm on a D405), not ROS's millimetres:
        the option of the depth topic's ``/device_0/sensor_N/`` sensor, if it has one."""
        parts = self.depth_c[0].topic.split("/")
        if len(parts) < 4 or parts[1] != "device_0" or not parts[2].startswith("sensor_"):
            return None
        pre = "/".join(parts[:3]) + "/option/"
        conns = [c for c in r.connections
                 if c.topic in (pre + "Depth Units/value", pre + "Depth_Units/value")]
        for conn, _, raw in r.messages(connections=conns):
            try:
                units = float(self._deser(raw, conn).data)  # std_msgs Float32 or String
            except (TypeError, ValueError):
                continue
            if units > 0:
                self.notes.append(f"depth units {units:g} m (librealsense's Depth Units "
                                  "option)")
                return units
        return None

    def _tf_frames(self, tf_c) -> list[str]:
        t = TfTree(0.0)
        for conn, _, raw in self.reader.messages(connections=tf_c):
            t.add(self._deser(raw, conn), False)
        t.finish() if t.samples else None
        return t.frames() if t.samples else []

    def _deser(self, raw: bytes, conn) -> Any:
        try:
            return self.reader.deserialize(raw, conn.msgtype)
        except Exception as exc:  # noqa: BLE001 - a corrupt message is bad input
            if conn.msgtype == IMAGE[0] and conn.topic.startswith("/device_0/") and \
                    len(raw) > 4:
                # librealsense's ROS 1 images: header "version" (ROS's frame_id) "1" and
                # a float32 depth_units after the data, which ROS's Image does not have
                try:
                    msg = self.reader.deserialize(raw[:-4], conn.msgtype)
                except Exception:  # noqa: BLE001 - not that either: report the first error
                    msg = None
                if msg is not None and msg.header.frame_id == "1":
                    return msg
            raise InputError(f"{self.source}: a {conn.topic} message does not deserialise "
                             f"({type(exc).__name__}: {exc})") from None

    @staticmethod
    def _ur_joints(msg: Any, src: str) -> np.ndarray | None:
        names = list(msg.name)
        idx = []
        for j in UR_JOINTS:
            hit = [i for i, n in enumerate(names) if n == j or n.endswith("_" + j)
                   or n.endswith("/" + j)]
            if len(hit) != 1:
                return None
            idx.append(hit[0])
        pos = np.asarray(msg.position, dtype=np.float64)
        return pos[idx] if len(pos) == len(names) else None

    def _info_at(self, t: float) -> tuple[np.ndarray, tuple[int, int]]:
        times = [x[0] for x in self.infos]
        j = max(0, int(np.searchsorted(times, t, side="right")) - 1)
        return self.infos[j][1], self.infos[j][2]

    def _pose(self, t: float) -> tuple[np.ndarray | None, np.ndarray | None, bool]:
        if self.pose_source == "tf":
            T = self.tf.lookup(self.opts.base_frame, self.opts.camera_frame, t)
            return T, None, T is not None
        if self.pose_source == "joints":
            from surfcli.robot.kinematics import fk

            q = self.joints.at(t)
            if q is None:
                return None, None, False
            return fk(self.robot, q)[0] @ self.opts.tool_T_cam, q, True
        return None, None, True

    def _frames(self) -> Iterator[RecordedFrame]:
        tol = self.opts.sync_tolerance_s
        depth_ids = {c.id for c in self.depth_c}
        pending: deque = deque()
        colours: deque = deque()
        has_color = bool(self.color_c)

        def resolve(t: float, msg: Any, topic: str) -> RecordedFrame | None:
            color = None
            if has_color:
                best = min(colours, key=lambda c: abs(c[0] - t), default=None)
                if best is None or abs(best[0] - t) > tol:
                    self.dropped["no colour image within the sync tolerance"] += 1
                    return None
                if not isinstance(best[1], np.ndarray):
                    colours[colours.index(best)] = best = (best[0],
                                                           decode_color(best[1], best[2]))
                color = best[1]
            pose, q, ok = self._pose(t)
            if not ok:
                need_pose(self, self.pose_source)
                return None
            depth, scale, units = decode_depth(msg, f"{self.source}: {topic}",
                                               self.rs_depth_units or 1e-3)
            K, (w, h) = self._info_at(t)
            if (w, h) != (depth.shape[1], depth.shape[0]):
                raise InputError(f"{self.source}: CameraInfo says {w}x{h} but the depth image "
                                 f"is {depth.shape[1]}x{depth.shape[0]}")
            check_sizes(depth, color, f"{self.source}: {topic}")
            return RecordedFrame(depth_m=depth, depth_scale=scale, color=color, K=K,
                                 timestamp_s=t, base_T_cam=pose, joints=q, depth_units=units)

        for conn, bag_ns, raw in self.reader.messages(connections=self.depth_c + self.color_c):
            msg = self._deser(raw, conn)
            t = _stamp(msg, bag_ns)
            if conn.id in depth_ids:
                pending.append((t, msg, conn.topic))
            else:
                colours.append((t, msg, f"{self.source}: {conn.topic}"))
            # A depth frame is settled once a colour image later than its window has come.
            while pending and (not has_color or (colours and colours[-1][0] > pending[0][0] + tol)):
                f = resolve(*pending.popleft())
                if f is not None:
                    yield f
            horizon = pending[0][0] if pending else t
            while len(colours) > 1 and colours[0][0] < horizon - tol:
                colours.popleft()
        while pending:
            f = resolve(*pending.popleft())
            if f is not None:
                yield f

    def close(self) -> None:
        self.reader.close()
