"""surfcli import of RealSense recordings written by librealsense itself: a simulated capture
recorded through pyrealsense2's ``software_device`` + ``recorder`` (the ROS 2 ``.db3`` layout
of librealsense 2.56+), and a ROS 1 ``.bag`` in librealsense's topic layout written with
rosbags, come back as the recorded depth (within the depth units), intrinsics, every frame,
time stamps in order; malformed recordings exit 2 with one line and leave nothing behind."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import refused_import
from surfcli.runs.frames import read_frame

try:
    import pyrealsense2 as rs
except ModuleNotFoundError:  # the optional extra surfcli[realsense]
    rs = None
needs_rs = pytest.mark.skipif(rs is None, reason="pyrealsense2 is not installed")

T0_MS = 1_700_000_000_250.0  # the device clock of the first frame, ms
PERIOD_MS = 1000.0 / 30


W, H = 160, 90
K_SIM = np.array([[120.0, 0.0, 79.5], [0.0, 121.0, 44.5], [0.0, 0.0, 1.0]])


def scene_depth(k: int) -> np.ndarray:
    """Depth (m, along the optical axis) of frame k: a tilted plane 0.4 m away with a
    sphere of 6 cm radius in front of it, both moving with k, and a strip with no
    measurement (0); ray-cast exactly through the pixels of K_SIM."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    x = (u - K_SIM[0, 2]) / K_SIM[0, 0]
    y = (v - K_SIM[1, 2]) / K_SIM[1, 1]
    # plane n . p = c with n = (0.15, 0.1, 1): z = c / (n . ray)
    z = (0.40 + 0.01 * k) / (0.15 * x + 0.1 * y + 1.0)
    centre = np.array([0.02 * k - 0.02, 0.01, 0.33])
    r = np.stack([x, y, np.ones_like(x)], -1)
    b = r @ centre
    rr = (r * r).sum(-1)
    disc = b * b - rr * (centre @ centre - 0.06 ** 2)
    hit = disc > 0
    t = np.where(hit, (b - np.sqrt(np.where(hit, disc, 0))) / rr, np.inf)
    z = np.minimum(z, t)
    z[:, 5:12] = 0.0
    return z


@pytest.fixture(scope="module")
def sim():
    """Three frames of a known scene: depth (m), colour (a gradient that differs per frame)
    and K."""
    out = []
    for k in range(3):
        u, v = np.meshgrid(np.arange(W), np.arange(H))
        c = np.stack([(u + 40 * k) % 256, (2 * v) % 256, np.full_like(u, 60 + 50 * k)], -1)
        out.append((scene_depth(k), c.astype(np.uint8), K_SIM))
    return out


def _intrinsics(K, w, h):
    i = rs.intrinsics()
    i.width, i.height = w, h
    i.fx, i.fy, i.ppx, i.ppy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    i.model = rs.distortion.none
    i.coeffs = [0.0] * 5
    return i


def _stream(kind, fmt, bpp, K, w, h, uid):
    v = rs.video_stream()
    v.type, v.fmt, v.bpp, v.width, v.height, v.fps, v.index, v.uid = \
        kind, fmt, bpp, w, h, 30, 0, uid
    v.intrinsics = _intrinsics(K, w, h)
    return v


def write_db3(path: Path, depths, colors, K_d, K_c=None, depth_units=1e-3,
              depth_to_color=None, color_fmt="rgb8", color_offset_ms=0.0, color_frames=None):
    """A recording by librealsense's recorder of a software device with a depth sensor (z16
    in ``depth_units``) if ``depths`` and a colour sensor if ``colors``; frame k at
    T0_MS + k/30 s (colour ``color_offset_ms`` later, only frames ``color_frames`` if given)."""
    sd = rs.software_device()
    sensors = []
    if depths is not None:
        H, W = depths[0].shape
        ds = sd.add_sensor("Stereo Module")
        dp = ds.add_video_stream(_stream(rs.stream.depth, rs.format.z16, 2, K_d, W, H, 0))
        ds.add_read_only_option(rs.option.depth_units, depth_units)
        sensors.append((ds, dp, 2))
    if colors is not None:
        h, w = colors[0].shape[:2]
        cs = sd.add_sensor("RGB Camera")
        cp = cs.add_video_stream(_stream(rs.stream.color, getattr(rs.format, color_fmt), 3,
                                         K_d if K_c is None else K_c, w, h, 1))
        if depths is not None:
            e = rs.extrinsics()
            T = np.eye(4) if depth_to_color is None else depth_to_color
            e.rotation = list(T[:3, :3].T.ravel())  # librealsense: column-major
            e.translation = list(T[:3, 3])
            dp.register_extrinsics_to(cp, e)
        sensors.append((cs, cp, 3))
    sd.register_info(rs.camera_info.name, "Intel RealSense D435I (software)")
    rec = rs.recorder(str(path), sd)
    for s, p, _ in sensors:
        s.open(p)
        s.start(lambda f: None)
    keep = []  # librealsense reads the pixels when the frame is written
    for k in range(len(depths if depths is not None else colors)):
        images = [] if depths is None else [np.round(depths[k] / depth_units).astype(np.uint16)]
        if colors is not None:
            c = colors[k][..., ::-1] if color_fmt == "bgr8" else colors[k]
            images.append(np.ascontiguousarray(c))
        for (s, p, bpp), img in zip(sensors, images):
            if bpp == 3 and color_frames is not None and k not in color_frames:
                continue
            keep.append(img)
            f = rs.software_video_frame()
            f.pixels, f.stride, f.bpp = img, img.shape[1] * bpp, bpp
            f.timestamp = T0_MS + k * PERIOD_MS + (color_offset_ms if bpp == 3 else 0.0)
            f.frame_number = k
            f.domain = rs.timestamp_domain.hardware_clock
            f.profile = p.as_video_stream_profile()
            if bpp == 2:
                f.depth_units = depth_units
            s.on_video_frame(f)
    for s, _, _ in sensors:
        s.stop()
        s.close()
    del rec, sd
    return path


def _import(cli, tmp_path, src, *args):
    run = tmp_path / "run"
    r = cli("import", run, src, "--format", "realsense", "--json", *args)
    assert r.code == 0, r
    summary = json.loads(r.out.strip().splitlines()[0])
    cap = run / "captures" / summary["capture"]
    return summary, [read_frame(cap / f"frame_{i:06d}.npz") for i in range(summary["frames"])]


def _check_times(summary, frames, n):
    assert summary["frames"] == n and summary["dropped"] == {}
    src_t = [g.extra["source_timestamp_s"] for g in frames]
    np.testing.assert_allclose(src_t, (T0_MS + PERIOD_MS * np.arange(n)) * 1e-3, atol=1e-6)
    np.testing.assert_allclose([g.timestamp for g in frames], PERIOD_MS * 1e-3 * np.arange(n),
                               atol=1e-6)


@needs_rs
def test_db3_depth_only_is_the_recorded_depth(cli, sim, tmp_path):
    depths = [d for d, _, _ in sim]
    K = sim[0][2]
    src = write_db3(tmp_path / "d.db3", depths, None, K, depth_units=1e-4)
    summary, frames = _import(cli, tmp_path, src)
    _check_times(summary, frames, 3)
    assert summary["resolution"] == [W, H]
    cap = tmp_path / "run/captures/d"
    assert float(np.load(cap / "frame_000000.npz")["depth_scale"]) == pytest.approx(1e-4,
                                                                                    rel=1e-6)
    for g, d in zip(frames, depths):
        np.testing.assert_allclose(g.K, K, rtol=1e-6)  # librealsense stores K as float32
        assert np.max(np.abs(g.depth_m - d)) <= 0.5e-4 + 1e-7  # the depth units' rounding
        assert ((g.depth_m > 0) == (d > 0)).all() and (g.depth_m > 0).mean() > 0.5


@needs_rs
def test_db3_depth_and_colour_every_frame_with_its_own_colour(cli, sim, tmp_path):
    """Each depth frame comes back with its own colour frame (no first frame lost, no depth
    paired with the previous colour); the colour camera is the depth camera (same K,
    identity extrinsics), so depth is the recorded depth, not resampled by alignment."""
    depths = [d for d, _, _ in sim]
    colors = [c for _, c, _ in sim]
    K = sim[0][2]
    src = write_db3(tmp_path / "c.db3", depths, colors, K, color_fmt="bgr8")
    summary, frames = _import(cli, tmp_path, src)
    _check_times(summary, frames, 3)
    for g, d, c in zip(frames, depths, colors):
        np.testing.assert_allclose(g.K, K, rtol=1e-6)
        assert np.max(np.abs(g.depth_m - d)) <= 0.5e-3 + 1e-7
        assert ((g.depth_m > 0) == (d > 0)).all()
        assert np.abs(g.color.astype(int) - c.astype(int)).mean() < 3  # JPEG in the frame file
    # the frames differ, so a depth frame paired with another frame's colour would show
    assert min(np.abs(colors[k].astype(int) - frames[k - 1].color).mean() for k in (1, 2)) > 20


@needs_rs
def test_db3_depth_paired_with_the_colour_nearest_in_time(cli, sim, tmp_path):
    """Colour 6 ms after depth (a real camera's streams are not simultaneous) and missing
    for frame 1: frames 0, 2, 3 come back with their own colour, frame 1 is dropped (its
    nearest colour frame is 27 ms away, beyond --sync-tolerance-s 0.02)."""
    depths = [scene_depth(k) for k in range(4)]
    colors = [np.full((H, W, 3), 50 * k + 20, np.uint8) for k in range(4)]
    src = write_db3(tmp_path / "o.db3", depths, colors, K_SIM, color_offset_ms=6.0,
                    color_frames={0, 2, 3})
    run = tmp_path / "run"
    r = cli("import", run, src, "--json")  # --format auto: recognised by its topics
    assert r.code == 0, r
    summary = json.loads(r.out.strip().splitlines()[0])
    assert summary["format"] == "realsense" and summary["frames"] == 3
    assert summary["dropped"] == {"no colour frame within the sync tolerance": 1}
    for i, k in enumerate((0, 2, 3)):
        g = read_frame(run / "captures/o" / f"frame_{i:06d}.npz")
        assert g.extra["source_timestamp_s"] == pytest.approx((T0_MS + k * PERIOD_MS) * 1e-3,
                                                              abs=1e-6)
        assert np.max(np.abs(g.depth_m - depths[k])) <= 0.5e-3 + 1e-7
        assert abs(float(np.median(g.color)) - (50 * k + 20)) <= 2


@needs_rs
def test_db3_colour_camera_elsewhere_plane_at_known_depth(cli, tmp_path):
    """A plane 0.6 m in front of the depth camera seen by a wider colour camera 15 mm to the
    side, with other intrinsics and size: depth comes back aligned to the colour camera (its
    K and size), 0.6 m wherever the plane's depth image projects and 0 outside it."""
    W, H, w, h, z = 96, 72, 80, 60, 0.6
    K_d = np.array([[70.0, 0, 47.5], [0, 70.0, 35.5], [0, 0, 1]])
    K_c = np.array([[40.0, 0, 40.0], [0, 41.0, 29.0], [0, 0, 1]])
    T = np.eye(4)  # depth_T_color: a depth-camera point p is at T p in the colour camera
    T[0, 3] = -0.015
    depths = [np.full((H, W), z) for _ in range(4)]
    colors = [np.full((h, w, 3), 40 * k, np.uint8) for k in range(4)]
    src = write_db3(tmp_path / "p.db3", depths, colors, K_d, K_c, depth_to_color=T)
    summary, frames = _import(cli, tmp_path, src)
    _check_times(summary, frames, 4)
    assert summary["resolution"] == [w, h]

    def reach(n_d, f_d, c_d, f_c, c_c, t, n_c):
        """Colour pixels the depth image's outer pixel edges (-0.5 .. n_d - 0.5) project to:
        surely inside (1 pixel in from the edges), surely outside (1 pixel out)."""
        e = f_c * ((np.array([-0.5, n_d - 0.5]) - c_d) / f_d + t / z) + c_c
        i = np.arange(n_c)
        return (i >= np.ceil(e[0]) + 1) & (i <= np.floor(e[1]) - 1), \
            (i <= np.floor(e[0]) - 1) | (i >= np.ceil(e[1]) + 1)

    col_in, col_out = reach(W, K_d[0, 0], K_d[0, 2], K_c[0, 0], K_c[0, 2], T[0, 3], w)
    row_in, row_out = reach(H, K_d[1, 1], K_d[1, 2], K_c[1, 1], K_c[1, 2], T[1, 3], h)
    inside = row_in[:, None] & col_in[None, :]
    outside = row_out[:, None] | col_out[None, :]
    assert inside.sum() > 0.4 * w * h and outside.sum() > 0.2 * w * h
    for k, g in enumerate(frames):
        np.testing.assert_allclose(g.K, K_c, rtol=1e-6)
        assert g.depth_m.shape == (h, w)
        assert np.all(np.abs(g.depth_m[inside] - z) < 1e-6)
        assert np.all(g.depth_m[outside] == 0)
        assert abs(int(g.color[h // 2, w // 2, 0]) - 40 * k) <= 2


# -- ROS 1 .bag in librealsense's topic layout, written by rosbags --------------------------

STREAM_INFO = ("uint32 fps\nstring encoding\nbool is_recommended\n",  # its md5 is librealsense's
               "realsense_msgs/msg/StreamInfo")


def write_ros1_bag(path: Path, depths, colors, K, depth_units=1e-3,
                   image_depth_units=False):
    """librealsense's ROS 1 file format (version 4, src/media/ros/ros_writer.cpp): device and
    sensor info, stream info, camera info, extrinsics, the depth units option, and per frame
    a sensor_msgs/Image with its metadata."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    ts.register(get_types_from_msg(*STREAM_INFO))
    g = ts.types
    ser = ts.serialize_ros1
    static = 1  # librealsense's "static file info" time: ros::TIME_MIN, 1 ns
    H, W = depths[0].shape
    streams = [("sensor_0", "Depth_0", "Stereo Module", "mono16", 2)]  # z16
    if colors is not None:
        streams.append(("sensor_1", "Color_0", "RGB Camera", "rgb8", 3))
    conns = {}
    with Writer(path) as w:
        def put(topic, t_ns, msg, msgtype):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[topic], t_ns, ser(msg, msgtype))

        kv = "diagnostic_msgs/msg/KeyValue"
        put("/file_version", static, g["std_msgs/msg/UInt32"](data=4), "std_msgs/msg/UInt32")
        for key, val in (("Name", "Intel RealSense D435I (rosbags)"), ("Serial Number", "0")):
            put("/device_0/info", static, g[kv](key=key, value=val), kv)
        for sensor, stream, name, enc, _ in streams:
            pre = f"/device_0/{sensor}"
            put(f"{pre}/info", static, g[kv](key="Name", value=name), kv)
            put(f"{pre}/{stream}/info", static,
                g["realsense_msgs/msg/StreamInfo"](fps=30, encoding=enc, is_recommended=True),
                "realsense_msgs/msg/StreamInfo")
            info = g["sensor_msgs/msg/CameraInfo"](
                header=g["std_msgs/msg/Header"](seq=0, stamp=g["builtin_interfaces/msg/Time"](
                    sec=0, nanosec=0), frame_id=""),
                height=H, width=W, distortion_model="Brown Conrady", D=np.zeros(5),
                K=np.array([K[0, 0], 0, K[0, 2], 0, K[1, 1], K[1, 2], 0, 0, 1.0]),
                R=np.zeros(9), P=np.zeros(12), binning_x=0, binning_y=0,
                roi=g["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0,
                                                          width=0, do_rectify=False))
            put(f"{pre}/{stream}/info/camera_info", static, info, "sensor_msgs/msg/CameraInfo")
            tf = g["geometry_msgs/msg/Transform"](
                translation=g["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                rotation=g["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
            put(f"{pre}/{stream}/tf/0", static, tf, "geometry_msgs/msg/Transform")
        put("/device_0/sensor_0/option/Depth Units/value", static,
            g["std_msgs/msg/Float32"](data=depth_units), "std_msgs/msg/Float32")
        put("/device_0/sensor_0/option/Depth Units/description", static,
            g["std_msgs/msg/String"](data="Number of meters represented by a single depth unit"),
            "std_msgs/msg/String")
        for k, d in enumerate(depths):
            t_ms = T0_MS + k * PERIOD_MS
            t_ns = int(round((k + 1) * PERIOD_MS * 1e6))  # the bag's time: since recording start
            imgs = [np.round(d / depth_units).astype(np.uint16)]
            if colors is not None:
                imgs.append(colors[k])
            for (sensor, stream, _, enc, bpp), img in zip(streams, imgs):
                sec = int(t_ms // 1000)
                # librealsense's header has "version" where ROS's has frame_id; version "1"
                # says a float32 depth_units follows the image data
                hdr = g["std_msgs/msg/Header"](
                    seq=k, stamp=g["builtin_interfaces/msg/Time"](
                        sec=sec, nanosec=int(round((t_ms - 1000 * sec) * 1e6))),
                    frame_id="1" if image_depth_units else "")
                msg = g["sensor_msgs/msg/Image"](
                    header=hdr, height=H, width=W, encoding=enc, is_bigendian=0, step=W * bpp,
                    data=np.frombuffer(img.tobytes(), np.uint8))
                pre = f"/device_0/{sensor}/{stream}/image"
                raw = ser(msg, "sensor_msgs/msg/Image")
                if image_depth_units:
                    raw = bytes(raw) + np.float32(depth_units if bpp == 2 else 0).tobytes()
                if f"{pre}/data" not in conns:
                    conns[f"{pre}/data"] = w.add_connection(f"{pre}/data",
                                                            "sensor_msgs/msg/Image", typestore=ts)
                w.write(conns[f"{pre}/data"], t_ns, raw)
                for key, val in (("timestamp_domain", "Hardware Clock"),
                                 ("system_time", f"{t_ms:.6f}")):
                    put(f"{pre}/metadata", t_ns, g[kv](key=key, value=val), kv)
    return path


ROS1_TOPICS = ("--depth-topic", "/device_0/sensor_0/Depth_0/image/data",
               "--color-topic", "/device_0/sensor_1/Color_0/image/data",
               "--info-topic", "/device_0/sensor_0/Depth_0/info/camera_info")


@needs_rs
@pytest.mark.parametrize("depth_units,image_depth_units", [(1e-3, False), (1e-4, True)])
def test_ros1_bag_plays_back_in_librealsense_and_imports_as_written(cli, sim, tmp_path,
                                                                    depth_units,
                                                                    image_depth_units):
    """Played back by librealsense: the written depth in the recorded depth units (1 mm; 0.1
    mm as a D405 records, carried in the image as librealsense 2.5x writes it), the written
    K, every frame, each with its own colour."""
    depths = [d for d, _, _ in sim]
    colors = [c for _, c, _ in sim]
    K = sim[0][2]
    src = write_ros1_bag(tmp_path / "r.bag", depths, colors, K, depth_units, image_depth_units)
    summary, frames = _import(cli, tmp_path, src)
    _check_times(summary, frames, 3)
    for g, d, c in zip(frames, depths, colors):
        np.testing.assert_allclose(g.K, K, rtol=1e-6)
        assert np.max(np.abs(g.depth_m - d)) <= 0.5 * depth_units + 1e-7
        assert ((g.depth_m > 0) == (d > 0)).all()
        assert np.abs(g.color.astype(int) - c.astype(int)).mean() < 3


@pytest.mark.parametrize("depth_units,image_depth_units", [(1e-3, False), (1e-4, True)])
def test_ros1_bag_of_librealsense_through_rosbags(cli, sim, tmp_path, depth_units,
                                                  image_depth_units):
    """The same bag read message by message by rosbags (--format rosbag, the way in without
    pyrealsense2): depth in the recorded Depth Units option, not ROS's millimetres, and the
    image's trailing depth_units field skipped."""
    depths = [d for d, _, _ in sim]
    colors = [c for _, c, _ in sim]
    K = sim[0][2]
    src = write_ros1_bag(tmp_path / "r.bag", depths, colors, K, depth_units, image_depth_units)
    run = tmp_path / "run"
    r = cli("import", run, src, "--format", "rosbag", "--pose-source", "none", "--json",
            *ROS1_TOPICS)
    assert r.code == 0, r
    summary = json.loads(r.out.strip().splitlines()[0])
    assert summary["frames"] == 3 and any("Depth Units" in n for n in summary["notes"])
    for i, (d, c) in enumerate(zip(depths, colors)):
        path = run / "captures/r" / f"frame_{i:06d}.npz"
        g = read_frame(path)
        assert float(np.load(path)["depth_scale"]) == pytest.approx(depth_units, rel=1e-6)
        assert np.max(np.abs(g.depth_m - d)) <= 0.5 * depth_units + 1e-7
        np.testing.assert_allclose(g.K, K, atol=1e-9)
        assert np.abs(g.color.astype(int) - c.astype(int)).mean() < 3
        assert g.extra["source_timestamp_s"] == pytest.approx((T0_MS + i * PERIOD_MS) * 1e-3,
                                                              abs=1e-6)


# -- bad input: one line, exit 2, nothing left behind -------------------------------------



@needs_rs
def test_truncated_db3_and_bag(cli, sim, tmp_path):
    depths = [d for d, _, _ in sim]
    colors = [c for _, c, _ in sim]
    K = sim[0][2]
    for src in (write_db3(tmp_path / "t.db3", depths, colors, K),
                write_ros1_bag(tmp_path / "t.bag", depths, colors, K)):
        data = src.read_bytes()
        src.write_bytes(data[:len(data) // 2])
        refused_import(cli("import", tmp_path / "run", src, "--format", "realsense"),
                 tmp_path / "run", str(src))


@needs_rs
def test_recording_without_depth(cli, sim, tmp_path):
    """A recording of a colour camera alone, by librealsense's recorder."""
    src = write_db3(tmp_path / "n.db3", None, [c for _, c, _ in sim], sim[0][2])
    refused_import(cli("import", tmp_path / "run", src, "--format", "realsense"), tmp_path / "run",
             "no depth stream", "color rgb8")


def test_without_pyrealsense2_the_error_names_it_and_the_rosbag_way(cli, sim, tmp_path,
                                                                     monkeypatch):
    import sys

    src = write_ros1_bag(tmp_path / "w.bag", [d for d, _, _ in sim], None, sim[0][2])
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # import raises ImportError
    refused_import(cli("import", tmp_path / "run", src), tmp_path / "run", "needs pyrealsense2",
             "--format rosbag")
