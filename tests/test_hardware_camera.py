"""The depthai camera backend without a device: host-side ``dai.ImgFrame`` s, a
``dai.CalibrationHandler`` built in the test, a host ``dai.MessageQueue`` in place of the
device's output queue, and the real device discovery (which finds nothing here)."""

from __future__ import annotations

import datetime as dt
import json
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

dai = pytest.importorskip("depthai")

from surfcli.errors import InputError, SafetyError  # noqa: E402
from surfcli.rig.hardware.oak import (  # noqa: E402
    OakCamera, frame_from_dai, get_preset, intrinsics_from_calibration, open_camera,
    presets, validate_spec)
from surfcli.rig.protocols import Camera, Rig  # noqa: E402
from surfcli.runs.frames import read_frame, write_frame  # noqa: E402

S = dai.CameraBoardSocket
# Colour calibration at 1920x1080 with an off-centre principal point (a real one never sits
# exactly at the centre), mono pair at 1280x800, 7.5 cm apart.
K_RGB = np.array([[1500.0, 0.0, 955.5], [0.0, 1502.0, 541.25], [0.0, 0.0, 1.0]])
K_MONO = np.array([[800.0, 0.0, 641.0], [0.0, 800.0, 398.0], [0.0, 0.0, 1.0]])
I3 = np.eye(3).tolist()


def make_calib(tmp_path=None):
    c = dai.CalibrationHandler()
    c.setCameraIntrinsics(S.CAM_A, K_RGB.tolist(), 1920, 1080)
    c.setCameraIntrinsics(S.CAM_B, K_MONO.tolist(), 1280, 800)
    c.setCameraIntrinsics(S.CAM_C, K_MONO.tolist(), 1280, 800)
    c.setCameraExtrinsics(S.CAM_B, S.CAM_C, I3, [-7.5, 0.0, 0.0], [-7.5, 0.0, 0.0])  # cm
    c.setCameraExtrinsics(S.CAM_C, S.CAM_A, I3, [3.75, 0.0, 0.0], [3.75, 0.0, 0.0])
    c.setStereoLeft(S.CAM_B, I3)
    c.setStereoRight(S.CAM_C, I3)
    if tmp_path is None:
        return c
    # Round trip through a calibration JSON file, as a device's EEPROM dump is stored.
    path = tmp_path / "calib.json"
    path.write_text(json.dumps(c.eepromToJson()))
    return dai.CalibrationHandler(str(path))


def depth_frame(units: np.ndarray, ts: float = 100.0, ts_dev: float = 7.0, seq: int = 3,
                kind=dai.ImgFrame.Type.RAW16):
    f = dai.ImgFrame()
    f.setCvFrame(np.ascontiguousarray(units, dtype=np.uint16), dai.ImgFrame.Type.RAW16)
    if kind != dai.ImgFrame.Type.RAW16:
        f.setType(kind)
    f.setTimestamp(dt.timedelta(seconds=ts))
    f.setTimestampDevice(dt.timedelta(seconds=ts_dev))
    f.setSequenceNum(seq)
    return f


def rgb_frame(rgb: np.ndarray, kind: str = "RGB888i", ts: float = 100.0):
    f = dai.ImgFrame()
    h, w, _ = rgb.shape
    if kind == "RGB888i":
        f.setType(dai.ImgFrame.Type.RGB888i)
        f.setWidth(w), f.setHeight(h), f.setStride(3 * w)
        f.setData(np.ascontiguousarray(rgb).ravel())
    else:  # setCvFrame takes BGR and converts to the requested type
        f.setCvFrame(np.ascontiguousarray(rgb[:, :, ::-1]), getattr(dai.ImgFrame.Type, kind))
    f.setTimestamp(dt.timedelta(seconds=ts))
    return f


def plane_depth(K: np.ndarray, w: int, h: int, n: np.ndarray, d: float) -> np.ndarray:
    """Exact depth (m) of the plane n.p = d seen through pinhole K."""
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rays = np.stack(((u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)), -1)
    return d / (rays @ n)


def test_intrinsics_scaled_to_the_output_resolution(tmp_path):
    for calib in (make_calib(), make_calib(tmp_path)):
        # Same 16:9 aspect: a pure scale by 1/3.
        K = intrinsics_from_calibration(calib, "CAM_A", 640, 360)
        np.testing.assert_allclose(K, [[500.0, 0, 318.5], [0, 1502 / 3, 541.25 / 3], [0, 0, 1]],
                                   rtol=1e-6)
        # 16:10 from 16:9: scale by height (400/1080) and crop the width centrally, as the
        # Camera node's CROP resize mode does.
        s = 400 / 1080
        crop = (1920 * s - 640) / 2
        K = intrinsics_from_calibration(calib, S.CAM_A, 640, 400)
        np.testing.assert_allclose(K, [[1500 * s, 0, 955.5 * s - crop],
                                       [0, 1502 * s, 541.25 * s], [0, 0, 1]], rtol=1e-5)


def test_plane_converts_with_units_intrinsics_and_timestamps(tmp_path):
    calib = make_calib(tmp_path)
    w, h = 640, 360
    K = K_RGB * np.array([[1 / 3], [1 / 3], [1]])
    n = np.array([0.10, -0.15, 1.0])
    n /= np.linalg.norm(n)
    z = plane_depth(K, w, h, n, 0.55)  # 0.52..0.60 m over the image
    mm = np.rint(z * 1000).astype(np.uint16)
    mm[:10, :20] = 0  # a hole
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    for kind in ("RGB888i", "BGR888i"):
        f = frame_from_dai(depth_frame(mm, ts=123.25, ts_dev=4.5, seq=17),
                           rgb_frame(rgb, kind), calib, "CAM_A", (w, h), sensor="oak-d-pro")
        assert f.depth_m.dtype == np.float32 and f.depth_m.shape == (h, w)
        assert f.color.dtype == np.uint8 and f.color.shape == (h, w, 3)
        np.testing.assert_array_equal(f.color, rgb)
        np.testing.assert_allclose(f.K, K, rtol=1e-6)
        valid = mm > 0
        assert np.all(f.depth_m[~valid] == 0)
        assert np.max(np.abs(f.depth_m[valid] - z[valid])) <= 0.5e-3 + 1e-6  # 1 mm steps
        assert f.timestamp == pytest.approx(123.25)
        assert f.extra["device_timestamp_s"] == pytest.approx(4.5)
        assert f.extra["sequence_num"] == 17 and f.extra["K_source"] == "calibration"
        assert f.sensor == "oak-d-pro" and f.base_T_cam_true is None

    # Round trip through the frame store with the camera's depth_scale: the device's
    # millimetres are stored exactly and the plane comes back at 0.55 m.
    path = write_frame(tmp_path / "frame_000000.npz", f, depth_scale=1e-3, color_codec="raw")
    with np.load(path) as zf:
        np.testing.assert_array_equal(zf["depth"], mm)
        assert float(zf["depth_scale"]) == 1e-3
    back = read_frame(path)
    np.testing.assert_array_equal(back.color, rgb)
    np.testing.assert_array_equal(back.K, f.K)
    assert back.extra["device_timestamp_s"] == pytest.approx(4.5)
    pts, _ = back.points_cam()
    assert len(pts) == valid.sum()
    dist = pts @ n
    assert abs(float(np.mean(dist)) - 0.55) < 1e-4
    assert float(np.max(np.abs(dist - 0.55))) < 0.6e-3  # within quantisation along the normal


def test_tenth_millimetre_units_and_nv12_colour():
    calib = make_calib()
    w, h = 640, 360
    K = K_RGB * np.array([[1 / 3], [1 / 3], [1]])
    z = plane_depth(K, w, h, np.array([0.0, 0.0, 1.0]), 0.4321)
    units = np.rint(z * 1e4).astype(np.uint16)
    grey = np.full((h, w, 3), 128, np.uint8)
    f = frame_from_dai(depth_frame(units), rgb_frame(grey, "NV12"), calib, "CAM_A", (w, h),
                       depth_unit_m=1e-4)
    assert np.max(np.abs(f.depth_m - 0.4321)) < 0.06e-3
    assert np.all(np.abs(f.color.astype(int) - 128) <= 2)  # YUV round trip
    assert f.extra["depth_scale"] == 1e-4 and f.extra["color_type"] == "NV12"


def test_frame_transformation_intrinsics_win_over_calibration():
    calib = make_calib()
    w, h = 640, 360
    d = depth_frame(np.full((h, w), 600, np.uint16))
    K_dev = [[505.0, 0.0, 321.0], [0.0, 505.0, 179.0], [0.0, 0.0, 1.0]]
    d.setTransformation(dai.ImgTransformation(w, h, K_dev))
    f = frame_from_dai(d, None, calib, "CAM_A", (w, h))
    np.testing.assert_allclose(f.K, K_dev)
    assert f.extra["K_source"] == "frame transformation"
    assert f.extra["K_transformation_minus_calibration_px"] == pytest.approx(5.0)
    assert f.extra["color"] == "none" and not f.color.any()


def test_malformed_input_is_refused():
    calib = make_calib()
    w, h = 64, 36
    mm = np.full((h, w), 700, np.uint16)
    rgb = np.zeros((h, w, 3), np.uint8)
    assert frame_from_dai(depth_frame(mm), rgb_frame(rgb), calib).color.shape == (h, w, 3)
    with pytest.raises(InputError, match="RAW8, expected RAW16"):
        frame_from_dai(depth_frame(mm, kind=dai.ImgFrame.Type.RAW8), None, calib)
    with pytest.raises(InputError, match="built for 640x400"):
        frame_from_dai(depth_frame(mm), None, calib, size=(640, 400))
    with pytest.raises(InputError, match="aligned to the colour camera"):
        frame_from_dai(depth_frame(mm), rgb_frame(np.zeros((h, 2 * w, 3), np.uint8)), calib)
    with pytest.raises(InputError, match="not a colour image"):
        frame_from_dai(depth_frame(mm), depth_frame(mm), calib)
    with pytest.raises(InputError, match="ImgFrame"):
        frame_from_dai(mm, None, calib)
    short = dai.ImgFrame()
    short.setType(dai.ImgFrame.Type.RAW16)
    short.setWidth(w), short.setHeight(h), short.setStride(2 * w)
    short.setData(np.zeros(100, np.uint8))
    with pytest.raises(InputError, match="truncated"):
        frame_from_dai(short, None, calib)
    with pytest.raises(InputError, match="no intrinsics for CAM_D"):
        frame_from_dai(depth_frame(mm), None, calib, socket="CAM_D")
    with pytest.raises(InputError, match="unknown camera socket"):
        intrinsics_from_calibration(calib, "LEFTISH", 640, 400)
    with pytest.raises(InputError, match="no intrinsics"):
        frame_from_dai(depth_frame(mm), None, None)
    with pytest.raises(InputError, match="CalibrationHandler"):
        intrinsics_from_calibration({"K": K_RGB.tolist()}, "CAM_A", 640, 400)


def test_presets_and_spec_validation():
    table = presets()
    assert {"oak-d", "oak-d-lite", "oak-d-pro", "oak-d-pro-w", "oak-d-s2",
            "oak-d-sr"} <= set(table)
    pro = get_preset("OAK-D-PRO")
    # MinZ = f B / 95 px with f = 320 / tan(40 deg) at 640x400 (OV9282, HFOV 80 deg).
    assert pro.min_depth_m() == pytest.approx(320 / np.tan(np.radians(40)) * 0.075 / 95)
    assert pro.min_depth_m(extended_disparity=True) == pytest.approx(pro.min_depth_m() / 2)
    assert get_preset("oak-d-sr").baseline_m == 0.02
    assert get_preset("oak-d-sr").color_socket == "CAM_B"
    s = validate_spec({"backend": "depthai", "model": "oak-d-pro", "device": "192.168.1.44",
                       "resolution": [1280, 720], "fps": 10})
    assert (s.width, s.height, s.fps, s.device) == (1280, 720, 10.0, "192.168.1.44")
    assert s.depth_unit_m == 1e-3 and s.subpixel and not s.extended_disparity
    assert s.ir_projector == 0.5
    d = validate_spec({"model": "oak-d-lite"})
    assert (d.width, d.height, d.ir_projector) == (640, 480, 0.0)
    bad = [({"model": "oak-z"}, "unknown OAK model"),
           ({"backend": "realsense", "model": "oak-d"}, "not 'depthai'"),
           ({}, "lacks 'model'"),
           ([1, 2], "JSON object"),
           ({"model": "oak-d", "resolution": [641, 400]}, "not supported by oak-d"),
           ({"model": "oak-d", "resolution": [4096, 3040]}, "not supported by oak-d"),
           ({"model": "oak-d", "resolution": "640x400"}, r"\[width, height\]"),
           ({"model": "oak-d", "resolution": [640, 400, 3]}, r"\[width, height\]"),
           ({"model": "oak-d", "resolution": [640.0, 400]}, r"\[width, height\]"),
           ({"model": "oak-d", "fps": 0}, "fps"),
           ({"model": "oak-d", "fps": True}, "fps"),
           ({"model": "oak-d", "exposure": 3}, "unknown key"),
           ({"model": "oak-d", "extended_disparity": True, "subpixel": True}, "cannot both"),
           ({"model": "oak-d", "ir_projector": 0.3}, "no IR dot projector"),
           ({"model": "oak-d", "depth_unit_m": 0.01}, "depth_unit_m"),
           ({"model": "oak-d", "device": ""}, "mxid or IP")]
    for spec, msg in bad:
        with pytest.raises(InputError, match=msg):
            validate_spec(spec)
    with pytest.raises(InputError, match="unknown OAK model"):
        open_camera({"model": "oak-z"})  # refused before any device search
    with pytest.raises(InputError, match="settle_s"):
        open_camera({"model": "oak-d"}, settle_s=-1)


def _group(h: int, w: int, ts: float, seq: int, z_mm: int = 600):
    g = dai.MessageGroup()
    g["depth"] = depth_frame(np.full((h, w), z_mm, np.uint16), ts=ts, seq=seq)
    g["rgb"] = rgb_frame(np.full((h, w, 3), seq % 256, np.uint8), ts=ts)
    return g


def _camera(queue, timeout_s: float = 2.0, settle_s: float = 0.5) -> OakCamera:
    spec = validate_spec({"model": "oak-d-pro", "resolution": [640, 360],
                          "frame_timeout_s": timeout_s})
    return OakCamera(queue, make_calib(), spec, settle_s=settle_s,
                     device_info={"device_id": "TESTMXID"})


def test_capture_takes_the_first_frame_exposed_after_the_call():
    q = dai.MessageQueue("rgbd", 8, False)
    cam = _camera(q)
    now = dai.Clock.now().total_seconds()
    for i in range(3):  # exposed while the arm was still moving: flushed
        q.send(_group(360, 640, now - 1.0 + 0.1 * i, seq=i))

    def device():  # one frame in flight (exposed before the call), then a fresh one
        time.sleep(0.15)
        q.send(_group(360, 640, now - 0.05, seq=10))
        time.sleep(0.05)
        q.send(_group(360, 640, dai.Clock.now().total_seconds(), seq=11, z_mm=612))

    th = threading.Thread(target=device)
    th.start()
    frame = cam.capture(np.eye(4))
    th.join()
    assert frame.extra["sequence_num"] == 11
    assert frame.extra["stale_frames_dropped"] == 1
    assert frame.extra["exposure_start_host_s"] > frame.extra["capture_called_host_s"]
    assert frame.extra["device_id"] == "TESTMXID"
    np.testing.assert_allclose(frame.depth_m, 0.612, atol=1e-6)
    assert np.all(frame.color == 11)

    # Through the Rig on the hardware backend: the rig's reported pose, no true pose.
    from surfcli.robot.arm import FreeMount

    assert isinstance(cam, Camera)
    rig = Rig(cam, FreeMount(0.0, 0.0, seed=0), backend="hardware")
    threading.Timer(0.1, lambda: q.send(
        _group(360, 640, dai.Clock.now().total_seconds(), seq=12))).start()
    f2 = rig.capture(index=4, timestamp=1.5)
    assert f2.extra["sequence_num"] == 12
    assert f2.index == 4 and f2.base_T_cam_true is None
    np.testing.assert_allclose(f2.base_T_cam, np.eye(4))
    d = cam.describe()
    json.dumps(d, allow_nan=False)  # goes into rig/rig.json
    json.dumps(f2.extra, allow_nan=False)  # goes into the frame's meta and trajectory.json
    assert d["backend"] == "depthai" and d["model"] == "oak-d-pro"
    assert d["spec"]["frame_timeout_s"] == 2.0 and d["spec"]["preset"] == "oak-d-pro"
    assert d["baseline_m"] == pytest.approx(0.075, rel=1e-6) and d["baseline_source"] == \
        "calibration"
    assert d["settle_s"] == 0.5 and d["depth_scale"] == 1e-3
    np.testing.assert_allclose(d["K"], K_RGB * np.array([[1 / 3], [1 / 3], [1]]), rtol=1e-6)
    # f of CAM_B at 640x400 is 400 px: MinZ = 400 * 0.075 / 95.
    assert d["min_depth_m"] == pytest.approx(400 * 0.075 / 95, rel=1e-5)


def test_no_fresh_frame_and_disconnect_are_safety_errors():
    q = dai.MessageQueue("rgbd", 8, False)
    cam = _camera(q, timeout_s=0.3)
    q.send(_group(360, 640, dai.Clock.now().total_seconds() - 1.0, seq=1))
    t0 = time.monotonic()
    with pytest.raises(SafetyError, match="no frame exposed after the capture request"):
        cam.capture(np.eye(4))
    assert time.monotonic() - t0 < 2.0

    cam = _camera(q, timeout_s=5.0)
    threading.Timer(0.2, q.close).start()
    t0 = time.monotonic()
    with pytest.raises(SafetyError, match="disconnected during capture") as exc:
        cam.capture(np.eye(4))
    assert exc.value.exit_code == 3 and time.monotonic() - t0 < 2.0


def test_no_device_is_a_clear_safety_error_quickly():
    t0 = time.monotonic()
    with pytest.raises(SafetyError) as exc:
        open_camera({"backend": "depthai", "model": "oak-d-pro",
                     "device": "1844301011D0C0DE00"})
    took = time.monotonic() - t0
    msg = str(exc.value)
    assert "no OAK device found with id '1844301011D0C0DE00'" in msg
    assert "lsusb -d 03e7:" in msg and "udev" in msg and "PoE" in msg and "power" in msg
    assert exc.value.exit_code == 3
    assert took < 8.0, f"device discovery took {took:.1f} s"
    if dai.Device.getAllAvailableDevices():
        pytest.skip("an OAK device is attached: the any-device case would open it")
    t0 = time.monotonic()
    with pytest.raises(SafetyError, match="no OAK device found "):
        open_camera({"model": "oak-d"})
    assert time.monotonic() - t0 < 8.0


def test_unreachable_ip_is_a_safety_error():
    """A PoE IP that discovery does not see is tried directly; depthai's search time
    (DEPTHAI_SEARCH_TIMEOUT, read at import) bounds it, so run in a fresh process."""
    code = ("from surfcli.rig.hardware.oak import open_camera\n"
            "from surfcli.errors import SafetyError\n"
            "try:\n open_camera({'model': 'oak-d-pro', 'device': '192.0.2.1'})\n"
            "except SafetyError as e:\n print('SAFETY', e.exit_code, e)\n")
    env = dict(os.environ, DEPTHAI_SEARCH_TIMEOUT="1000")
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, timeout=60)
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("SAFETY")]  # not depthai's log
    assert lines, out.stdout + out.stderr
    assert lines[0].startswith("SAFETY 3 no OAK device found at 192.0.2.1"), lines[0]
    assert "direct connection failed" in lines[0] and "ping" in lines[0]
    assert time.monotonic() - t0 < 30
