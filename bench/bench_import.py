"""surfcli import: an 848x480 depth + colour ROS 1 bag, imported end to end, against rosbags'
own bare loop (open, iterate, deserialise every message) over the same file, on one core."""

from __future__ import annotations

import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

FRAMES = 90


def _sim_frame():
    from surfcli.geometry.transforms import pose_from_xyz_rpy
    from surfcli.rig.sim.primitives import cylinder_scene
    from surfcli.rig.sim.raycast import SceneRaycaster
    from surfcli.rig.sim.sensors import SimCamera, get_sensor

    cam = SimCamera(get_sensor("d435i"), SceneRaycaster(cylinder_scene()), seed=0)
    return cam.capture(pose_from_xyz_rpy((0.0, 0.0, 0.3)))


def _write_bag(path: Path, frame) -> None:
    from rosbags.rosbag1 import Writer

    from surfcli.io.rosbag import typestore

    ts = typestore(ros1=True)
    g = ts.types
    h, w = frame.depth_m.shape
    depth = np.rint(frame.depth_m * 1000).astype("<u2")
    with Writer(path) as wr:
        cd = wr.add_connection("/camera/depth/image_rect_raw", "sensor_msgs/msg/Image", typestore=ts)
        cc = wr.add_connection("/camera/color/image_raw", "sensor_msgs/msg/Image", typestore=ts)
        ci = wr.add_connection("/camera/depth/camera_info", "sensor_msgs/msg/CameraInfo",
                               typestore=ts)
        for i in range(FRAMES):
            t = 1000.0 + i / 30.0
            st = g["builtin_interfaces/msg/Time"](sec=int(t), nanosec=int(round((t % 1) * 1e9)))
            hd = g["std_msgs/msg/Header"](seq=i, stamp=st, frame_id="cam")
            roi = g["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0,
                                                        width=0, do_rectify=False)
            info = g["sensor_msgs/msg/CameraInfo"](
                header=hd, height=h, width=w, distortion_model="plumb_bob", D=np.zeros(5),
                K=frame.K.ravel(), R=np.eye(3).ravel(), P=np.zeros(12), binning_x=0,
                binning_y=0, roi=roi)
            dm = g["sensor_msgs/msg/Image"](header=hd, height=h, width=w, encoding="16UC1",
                                            is_bigendian=0, step=2 * w,
                                            data=depth.view(np.uint8).ravel())
            cm = g["sensor_msgs/msg/Image"](header=hd, height=h, width=w, encoding="rgb8",
                                            is_bigendian=0, step=3 * w,
                                            data=np.ascontiguousarray(frame.color).ravel())
            ns = int(round(t * 1e9))
            wr.write(ci, ns, ts.serialize_ros1(info, "sensor_msgs/msg/CameraInfo"))
            wr.write(cd, ns, ts.serialize_ros1(dm, "sensor_msgs/msg/Image"))
            wr.write(cc, ns, ts.serialize_ros1(cm, "sensor_msgs/msg/Image"))


def _bare(path: Path) -> int:
    from rosbags.highlevel import AnyReader

    n = 0
    with AnyReader([path]) as r:
        for conn, _, raw in r.messages():
            r.deserialize(raw, conn.msgtype)
            n += 1
    return n


def _timed(fn) -> tuple[float, float]:
    """Wall and CPU seconds of ``fn()`` (CPU: the process's, every thread's)."""
    w, c = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w, time.process_time() - c


def run() -> list[dict]:
    from surfcli.runs.rundir import RunDir
    from surfcli.stages.import_ import Config, run as import_run

    os.environ.setdefault("SURFCLI_QUIET", "1")
    affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    d = Path(tempfile.mkdtemp(prefix="bench-import-"))
    load = os.getloadavg()[0]
    try:
        bag = d / "rec.bag"
        _write_bag(bag, _sim_frame())
        if affinity:
            os.sched_setaffinity(0, {min(affinity)})  # one core, as the target says
        assert _bare(bag) == 3 * FRAMES
        counter = iter(range(10 ** 6))

        def do_import(codec):
            k = next(counter)
            import_run(RunDir(d / f"run{k}"), Config(source=str(bag), name="rec",
                                                     depth_codec=codec))
            shutil.rmtree(d / f"run{k}")

        do_import("zstd")  # warm up: imports, page cache
        # Interleaved, so that a change of the machine's load hits all three alike.
        t: dict[str, list[tuple[float, float]]] = {"bare": [], "zstd": [], "deflate": []}
        for _ in range(3):
            t["bare"].append(_timed(lambda: _bare(bag)))
            t["zstd"].append(_timed(lambda: do_import("zstd")))
            t["deflate"].append(_timed(lambda: do_import("deflate")))
        if affinity and len(affinity) > 1:  # every core: two writer threads, the digest's
            os.sched_setaffinity(0, affinity)
            t["all cores"] = [_timed(lambda: do_import("zstd")) for _ in range(3)]
    finally:
        if affinity:
            os.sched_setaffinity(0, affinity)
        shutil.rmtree(d, ignore_errors=True)
    wall = {k: statistics.median(x[0] for x in v) for k, v in t.items()}
    cpu = {k: statistics.median(x[1] for x in v) for k, v in t.items()}
    size_mb = FRAMES * 848 * 480 * 5 / 2 ** 20
    note = f"one core; median of 3 interleaved; load average {load:.1f} on {os.cpu_count()} cores"
    return [
        {"name": f"import an 848x480 depth + colour ROS 1 bag ({FRAMES} frames, {size_mb:.0f} MiB)",
         "value": FRAMES / wall["zstd"], "unit": "frames/s", "target": ">= 90 frames/s",
         "note": note + "; wall time; sha256 of the bag, decode, JPEG colour and zstd depth "
                        "per frame, fsync, manifest"},
        {"name": "... the same, in frames per CPU second (every thread's CPU time)",
         "value": FRAMES / cpu["zstd"], "unit": "frames/s", "target": ">= 90 frames/s",
         "note": "an estimate of one unloaded core: wall = CPU when nothing else runs and the "
                 "fsyncs overlap the encoding; CPU time itself runs high under contention"},
        {"name": "... with --depth-codec deflate (frame@1 files), per CPU second",
         "value": FRAMES / cpu["deflate"], "unit": "frames/s", "target": "",
         "note": f"wall {FRAMES / wall['deflate']:.1f} frames/s"},
        *([{"name": f"... the same on all {len(affinity)} cores (wall time)",
             "value": FRAMES / wall["all cores"], "unit": "frames/s", "target": "",
             "note": "two writer threads and the checksum beside the reader; median of 3, "
                     "after the one-core runs"}] if "all cores" in t else []),
        {"name": "... rosbags' bare loop over the same bag (iterate + deserialise)",
         "value": FRAMES / wall["bare"], "unit": "frames/s", "target": "",
         "note": f"wall; per CPU second {FRAMES / cpu['bare']:.0f} frames/s; the format "
                 "library's own floor"},
        {"name": "... import time / bare loop time", "value": wall["zstd"] / wall["bare"],
         "unit": "x", "target": "",
         "note": f"wall; in CPU time {cpu['zstd'] / cpu['bare']:.1f}x (deflate "
                 f"{cpu['deflate'] / cpu['bare']:.1f}x)"},
    ]
