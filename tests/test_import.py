"""surfcli import: recordings written by the formats' own libraries (rosbags, PIL, Open3D)
from a simulated capture with known poses come back as the same depth (within the format's
quantisation), intrinsics and poses (1e-6 m / 1e-6 rad); malformed recordings exit 2 with one
line and leave nothing in the run directory."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import refused_import
from surfcli.runs.frames import read_frame

pytest.importorskip("rosbags")

UR5E_Q = np.array([[0.1, -1.2, 1.4, -1.8, -1.57, 0.3], [0.2, -1.1, 1.3, -1.7, -1.5, 0.2],
                   [0.3, -1.0, 1.2, -1.6, -1.4, 0.1]])
TOOL_T_CAM = np.array([[0.0, -1.0, 0.0, 0.03], [1.0, 0.0, 0.0, -0.01], [0.0, 0.0, 1.0, 0.05],
                       [0.0, 0.0, 0.0, 1.0]])
T0_S = 1700000000.25


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    """Three d435i frames (640x360) of the cluttered scene at known, tilted poses."""
    from surfcli.geometry.transforms import look_at
    from surfcli.registration.synthetic import cluttered_scene, write_capture

    root = tmp_path_factory.mktemp("sim")
    poses = np.stack([look_at((x, 0.02 * i, 0.32), (0.02 * x, 0.0, 0.0), (0, 1, 0))
                      for i, x in enumerate((-0.04, 0.0, 0.04))])
    cap = write_capture(root / "run/captures/orig", cluttered_scene(), poses, "d435i",
                        seed=3, resolution="640x360")
    (root / "run/run.json").write_text(json.dumps({"schema": "surfcli/run@1",
                                                   "commands": []}))
    frames = [read_frame(cap / f"frame_{i:06d}.npz") for i in range(3)]
    return root, frames, poses


def _stamp(ts, t):
    sec = int(np.floor(t))
    return ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * 1e9)))


def _header(ts, ros1, t, frame_id):
    H = ts.types["std_msgs/msg/Header"]
    return H(seq=0, stamp=_stamp(ts, t), frame_id=frame_id) if ros1 else \
        H(stamp=_stamp(ts, t), frame_id=frame_id)


def _transform(ts, ros1, t, parent, child, T):
    g = ts.types
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    return g["geometry_msgs/msg/TransformStamped"](
        header=_header(ts, ros1, t, parent), child_frame_id=child,
        transform=g["geometry_msgs/msg/Transform"](
            translation=g["geometry_msgs/msg/Vector3"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
            rotation=g["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])))


def write_bag(path: Path, kind: str, frames, poses, variant: str = "tf",
              depth_enc: str = "16UC1", color_enc: str = "bgr8", compressed: bool = False,
              color_size=None, broken_tf: bool = False) -> Path:
    """A recording of ``frames`` written by rosbags: ``kind`` ros1 (.bag), ros2 (.db3 folder)
    or mcap; poses as a TF chain world -> base_link (static) -> camera_link -> optical
    (static), or as UR5e joint states."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ros1 = kind == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms",
                                   "tf2_msgs/msg/TFMessage"))
    g = ts.types
    if ros1:
        from rosbags.rosbag1 import Writer
        writer = Writer(path)
        ser = ts.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer
        writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP if kind == "mcap"
                        else StoragePlugin.SQLITE3)
        ser = ts.serialize_cdr
    img_t = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
    world_T_base = np.eye(4)
    world_T_base[:3, 3] = (0.5, -0.2, 0.1)
    world_T_base[:3, :3] = Rotation.from_euler("z", 0.7).as_matrix()
    link_T_opt = np.eye(4)
    link_T_opt[:3, :3] = Rotation.from_euler("zx", [-np.pi / 2, -np.pi / 2]).as_matrix()
    with writer:
        c = {k: writer.add_connection(t, m, typestore=ts) for k, t, m in (
            ("depth", "/camera/depth/image_rect_raw" + ("/compressedDepth" if compressed
                                                         else ""), img_t),
            ("color", "/camera/color/image_raw" + ("/compressed" if compressed else ""), img_t),
            ("info", "/camera/depth/camera_info", "sensor_msgs/msg/CameraInfo"),
            ("tf", "/tf", "tf2_msgs/msg/TFMessage"),
            ("tfs", "/tf_static", "tf2_msgs/msg/TFMessage"),
            ("joints", "/joint_states", "sensor_msgs/msg/JointState"))}

        def put(key, t, msg, msgtype):
            writer.write(c[key], int(round(t * 1e9)), ser(msg, msgtype))

        tf = "tf2_msgs/msg/TFMessage"
        put("tfs", T0_S - 1, g[tf](transforms=[
            _transform(ts, ros1, T0_S - 1, "world", "base_link", world_T_base),
            _transform(ts, ros1, T0_S - 1, "camera_mount" if broken_tf else "camera_link",
                       "camera_optical", link_T_opt)]), tf)
        for i, f in enumerate(frames):
            t = T0_S + 0.1 * i
            h, w = f.depth_m.shape
            K = f.K
            info = dict(header=_header(ts, ros1, t, "camera_optical"), height=h, width=w,
                        distortion_model="plumb_bob", binning_x=0, binning_y=0,
                        roi=g["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0,
                                                                  height=0, width=0,
                                                                  do_rectify=False))
            P = np.hstack([K, np.zeros((3, 1))]).ravel()
            info.update({"D": np.zeros(5), "K": K.ravel(), "R": np.eye(3).ravel(), "P": P}
                        if ros1 else {"d": np.zeros(5), "k": K.ravel(), "r": np.eye(3).ravel(),
                                      "p": P})
            put("info", t, g["sensor_msgs/msg/CameraInfo"](**info), "sensor_msgs/msg/CameraInfo")
            if depth_enc == "32FC1":
                raw = f.depth_m.astype("<f4")
            else:
                raw = np.rint(f.depth_m * 1000).astype("<u2")
            color = f.color if color_size is None else np.zeros(color_size[::-1] + (3,), np.uint8)
            if compressed:
                import io

                from PIL import Image
                b = io.BytesIO()
                Image.fromarray(raw).save(b, "PNG")
                dmsg = g[img_t](header=_header(ts, ros1, t, "camera_optical"),
                                format="16UC1; compressedDepth png",
                                data=np.frombuffer(bytes(12) + b.getvalue(), np.uint8))
                b = io.BytesIO()
                Image.fromarray(color).save(b, "PNG")  # lossless: the colour round trip is exact
                cmsg = g[img_t](header=_header(ts, ros1, t, "camera_optical"),
                                format="rgb8; png compressed bgr8",
                                data=np.frombuffer(b.getvalue(), np.uint8))
            else:
                dmsg = g[img_t](header=_header(ts, ros1, t, "camera_optical"), height=h,
                                width=w, encoding=depth_enc, is_bigendian=0,
                                step=w * raw.itemsize, data=raw.view(np.uint8).ravel())
                cimg = color[..., ::-1] if color_enc == "bgr8" else color
                ch, cw = cimg.shape[:2]
                cmsg = g[img_t](header=_header(ts, ros1, t, "camera_optical"), height=ch,
                                width=cw, encoding=color_enc, is_bigendian=0, step=cw * 3,
                                data=np.ascontiguousarray(cimg).ravel())
            if variant == "tf":
                base_T_link = np.linalg.solve(world_T_base, poses[i] @ np.linalg.inv(link_T_opt))
                put("tf", t, g[tf](transforms=[_transform(ts, ros1, t, "base_link",
                                                          "camera_link", base_T_link)]), tf)
            else:
                js = g["sensor_msgs/msg/JointState"](
                    header=_header(ts, ros1, t, ""),
                    name=["ur_" + n for n in ("shoulder_pan_joint", "shoulder_lift_joint",
                                              "elbow_joint", "wrist_1_joint", "wrist_2_joint",
                                              "wrist_3_joint")],
                    position=UR5E_Q[i], velocity=np.zeros(6), effort=np.zeros(6))
                put("joints", t, js, "sensor_msgs/msg/JointState")
            put("depth", t, dmsg, img_t)
            put("color", t + 0.004, cmsg, img_t)  # colour 4 ms later: within the tolerance
    return path


def _check(run: Path, name: str, frames, poses, depth_tol_m: float, world_T_base=None,
           color_exact=True, color_where_valid=False):
    out = run / "captures" / name
    traj = json.loads((out / "trajectory.json").read_text())
    assert len(traj["poses"]) == len(frames)
    for i, f in enumerate(frames):
        g = read_frame(out / f"frame_{i:06d}.npz")
        np.testing.assert_allclose(g.K, f.K, atol=1e-9)
        assert g.depth_m.shape == f.depth_m.shape
        assert np.max(np.abs(g.depth_m - f.depth_m)) <= depth_tol_m + 1e-6
        assert (g.depth_m > 0).sum() == pytest.approx((f.depth_m > 0).sum(), rel=1e-3)
        diff = np.abs(g.color.astype(int) - f.color.astype(int))
        if color_where_valid:  # a cloud has no colour where it has no point
            diff = diff[f.depth_m > 0]
        assert (diff.max() == 0) if color_exact else diff.mean() < 3  # JPEG in the frame file
        T = poses[i]
        assert np.max(np.abs(g.base_T_cam[:3, 3] - T[:3, 3])) < 1e-6
        ang = Rotation.from_matrix(g.base_T_cam[:3, :3].T @ T[:3, :3]).magnitude()
        assert ang < 1e-6
        assert g.timestamp == pytest.approx(0.1 * i, abs=1e-6)


@pytest.mark.parametrize("kind,depth_enc,color_enc,compressed", [
    ("ros1", "16UC1", "bgr8", False), ("ros2", "32FC1", "rgb8", False),
    ("mcap", "16UC1", "rgb8", True)])
def test_bag_round_trip_tf(cli, sim, tmp_path, kind, depth_enc, color_enc, compressed):
    _, frames, poses = sim
    src = write_bag(tmp_path / {"ros1": "s.bag", "ros2": "s", "mcap": "s"}[kind], kind, frames,
                    poses, "tf", depth_enc, color_enc, compressed)
    if kind == "mcap":
        src = next(src.glob("*.mcap"))  # a bare .mcap file, as other tools write them
    run = tmp_path / "run"
    r = cli("import", run, src, "--name", "b", "--base-frame", "world", "--camera-frame",
            "camera_optical", "--json")
    assert r.code == 0, r
    doc = json.loads(r.out)
    assert doc["frames"] == 3 and doc["poses_found"] == 3 and doc["pose_source"] == "tf"
    assert doc["resolution"] == [640, 360] and doc["duration_s"] == pytest.approx(0.2)
    tol = 0.5e-3 if depth_enc == "16UC1" else 0.5e-4  # 1 mm steps; 32FC1 stored in 0.1 mm
    _check(run, "b", frames, poses, tol, color_exact=False)
    man = json.loads((run / "run.json").read_text())["commands"][-1]
    assert man["command"] == "import" and man["exit_status"] == 0
    assert len(man["inputs"][-1]["sha256"]) == 64


def test_bag_round_trip_joints(cli, sim, tmp_path):
    from surfcli.robot.kinematics import fk
    from surfcli.robot.models import get_robot

    _, frames, poses = sim
    src = write_bag(tmp_path / "j", "ros2", frames, poses, "joints")
    hand_eye = tmp_path / "hand_eye.json"
    hand_eye.write_text(json.dumps({"tool_T_cam": TOOL_T_CAM.tolist(), "robot": "ur5e"}))
    run = tmp_path / "run"
    r = cli("import", run, src, "--pose-source", "joints", "--tool-T-cam", hand_eye, "--json")
    assert r.code == 0, r
    expect = fk(get_robot("ur5e"), UR5E_Q) @ TOOL_T_CAM
    _check(run, "j", frames, expect, 0.5e-3, color_exact=False)
    g = read_frame(run / "captures/j/frame_000002.npz")
    np.testing.assert_allclose(g.joints, UR5E_Q[2], atol=1e-12)


def test_every_start_end_select_frames(cli, sim, tmp_path):
    _, frames, poses = sim
    src = write_bag(tmp_path / "s.bag", "ros1", frames, poses)
    r = cli("import", tmp_path / "run", src, "--pose-source", "none", "--start", "0.05",
            "--json")
    doc = json.loads(r.out)
    assert r.code == 0 and doc["frames"] == 2 and doc["poses_found"] == 0
    assert doc["dropped"] == {"outside --start/--end": 1}
    r = cli("import", tmp_path / "run", src, "--name", "e", "--every", "2", "--pose-source",
            "none", "--json")
    assert json.loads(r.out)["frames"] == 2


def test_depth_codecs_store_the_same_depth_and_the_manifest_hashes_the_files(cli, sim,
                                                                            tmp_path):
    from surfcli.runs.rundir import sha256_file

    _, frames, poses = sim
    src = write_bag(tmp_path / "c.bag", "ros1", frames[:2], poses[:2])
    run = tmp_path / "run"
    for codec in ("zstd", "deflate"):
        r = cli("import", run, src, "--name", codec, "--pose-source", "none",
                "--depth-codec", codec)
        assert r.code == 0, r
    for i in range(2):
        z = run / f"captures/zstd/frame_{i:06d}.npz"
        d = run / f"captures/deflate/frame_{i:06d}.npz"
        np.testing.assert_array_equal(read_frame(z).depth_m, read_frame(d).depth_m)
        with np.load(d) as f:  # frame@1: plain numpy reads the recording's millimetres
            np.testing.assert_array_equal(f["depth"], np.rint(frames[i].depth_m * 1000))
            assert json.loads(str(f["meta"]))["schema"] == "surfcli/frame@1"
        with np.load(z) as f:
            assert json.loads(str(f["meta"]))["schema"] == "surfcli/frame@2"
    # the frames' digests are hashed from the bytes the writer threads wrote
    outputs = [o for c in json.loads((run / "run.json").read_text())["commands"]
               for o in c["outputs"] if o["path"].startswith("captures/")]
    assert len(outputs) == 2 * (2 + 1)  # frames, trajectory.json (config/ is rewritten)
    for o in outputs:
        assert sha256_file(run / o["path"]) == o["sha256"], o


def write_tum(root: Path, frames, poses) -> Path:
    from PIL import Image

    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb, depth, gt = ["# color images"], ["# depth maps"], ["# timestamp tx ty tz qx qy qz qw"]
    for i, f in enumerate(frames):
        t = T0_S + 0.1 * i
        Image.fromarray(f.color).save(root / f"rgb/{t:.6f}.png")
        Image.fromarray(np.rint(f.depth_m * 5000).astype(np.uint16)).save(
            root / f"depth/{t:.6f}.png")
        rgb.append(f"{t + 0.01:.6f} rgb/{t:.6f}.png")
        depth.append(f"{t:.6f} depth/{t:.6f}.png")
    # ground truth at 4x the frame rate, bracketing every frame: interpolated exactly on the
    # frame times because the motion between samples is a constant screw (same sample rows).
    for i, f in enumerate(frames):
        T = poses[i]
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        gt.append(f"{T0_S + 0.1 * i:.6f} " + " ".join(f"{v:.12f}" for v in (*T[:3, 3], *q)))
    (root / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (root / "depth.txt").write_text("\n".join(depth) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    K = frames[0].K
    h, w = frames[0].depth_m.shape
    (root / "intrinsic.json").write_text(json.dumps(
        {"width": w, "height": h, "intrinsic_matrix": K.T.ravel().tolist()}))
    return root


def test_tum_round_trip_and_register_score_match_the_original(cli, sim, tmp_path):
    root, frames, poses = sim
    src = write_tum(tmp_path / "rgbd_dataset_sim", frames, poses)
    run = root / "run"
    r = cli("import", run, src, "--name", "tum", "--json")
    assert r.code == 0, r
    assert json.loads(r.out)["pose_source"] == "file"
    _check(run, "tum", frames, poses, 1e-4, color_exact=False)
    out = {}
    for cap in ("orig", "tum"):
        r = cli("register", run, "--capture", cap, "--json")
        assert r.code == 0, r
        s = cli("score", run, "--capture", cap, "--json")
        assert s.code == 0, s
        out[cap] = (json.loads(r.out), json.loads(s.out))
    assert out["tum"][0]["frames"] == out["orig"][0]["frames"] == 3
    # The same valid pixels at the same poses; TUM's 0.2 mm depth steps and a second JPEG
    # pass over the colour move a few points across the subject's boundary (3696 vs 3665
    # subject points): the metrics agree to a few hundredths.
    a, b = out["orig"][1], out["tum"][1]
    assert b["score"] == pytest.approx(a["score"], abs=0.03)
    for k in a["metrics"]:
        assert b["metrics"][k]["value"] == pytest.approx(a["metrics"][k]["value"], abs=0.03), k


def test_open3d_folder_round_trip(cli, sim, tmp_path):
    import open3d as o3d

    _, frames, poses = sim
    root = tmp_path / "o3d"
    (root / "color").mkdir(parents=True)
    (root / "depth").mkdir()
    for i, f in enumerate(frames):
        o3d.io.write_image(str(root / f"color/{i:06d}.jpg"), o3d.geometry.Image(f.color),
                           quality=100)
        o3d.io.write_image(str(root / f"depth/{i:06d}.png"),
                           o3d.geometry.Image(np.rint(f.depth_m * 1000).astype(np.uint16)))
    h, w = frames[0].depth_m.shape
    K = frames[0].K
    intr = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    o3d.io.write_pinhole_camera_intrinsic(str(root / "intrinsic.json"), intr)
    traj = o3d.camera.PinholeCameraTrajectory()
    params = []
    for T in poses:
        p = o3d.camera.PinholeCameraParameters()
        p.intrinsic, p.extrinsic = intr, np.linalg.inv(T)
        params.append(p)
    traj.parameters = params
    o3d.io.write_pinhole_camera_trajectory(str(root / "trajectory.log"), traj)
    run = tmp_path / "run"
    r = cli("import", run, root, "--json")
    assert r.code == 0, r
    doc = json.loads(r.out)
    assert doc["format"] == "open3d" and doc["poses_found"] == 3
    out = run / "captures/o3d"
    for i, f in enumerate(frames):
        g = read_frame(out / f"frame_{i:06d}.npz")
        np.testing.assert_allclose(g.K, K, atol=1e-9)
        assert np.max(np.abs(g.depth_m - f.depth_m)) <= 0.5e-3 + 1e-6
        # Open3D's .log stores 8 significant digits
        assert np.max(np.abs(g.base_T_cam - poses[i])) < 1e-6


# -- bad input: one line, exit 2, nothing left behind -------------------------------------



def test_truncated_bag(cli, sim, tmp_path):
    _, frames, poses = sim
    src = write_bag(tmp_path / "s.bag", "ros1", frames, poses)
    data = src.read_bytes()
    src.write_bytes(data[:len(data) // 2])
    refused_import(cli("import", tmp_path / "run", src), tmp_path / "run", "truncated or corrupt")


def test_missing_topic_lists_the_bag_topics(cli, sim, tmp_path):
    _, frames, poses = sim
    src = write_bag(tmp_path / "s.bag", "ros1", frames, poses)
    refused_import(cli("import", tmp_path / "run", src, "--depth-topic", "/nope"), tmp_path / "run",
             "/nope", "/camera/depth/image_rect_raw", "/camera/color/image_raw")


def test_unknown_depth_encoding(cli, sim, tmp_path):
    _, frames, poses = sim
    src = write_bag(tmp_path / "s.bag", "ros1", frames, poses, depth_enc="8UC2")
    refused_import(cli("import", tmp_path / "run", src, "--pose-source", "none"), tmp_path / "run",
             "8UC2")


def test_mismatched_image_sizes(cli, sim, tmp_path):
    _, frames, poses = sim
    src = write_bag(tmp_path / "s.bag", "ros1", frames, poses, color_size=(320, 180))
    refused_import(cli("import", tmp_path / "run", src, "--pose-source", "none"), tmp_path / "run",
             "320x180", "640x360")


def test_tf_chain_that_does_not_connect(cli, sim, tmp_path):
    _, frames, poses = sim
    src = write_bag(tmp_path / "s.bag", "ros1", frames, poses, broken_tf=True)
    refused_import(cli("import", tmp_path / "run", src, "--base-frame", "world", "--camera-frame",
                 "camera_optical"), tmp_path / "run", "does not connect", "camera_mount")


def test_folders_with_missing_files(cli, sim, tmp_path):
    _, frames, poses = sim
    src = write_tum(tmp_path / "tum", frames, poses)
    next((src / "depth").iterdir()).unlink()
    refused_import(cli("import", tmp_path / "run", src), tmp_path / "run", "missing")
    (src / "rgb.txt").unlink()
    refused_import(cli("import", tmp_path / "run", src), tmp_path / "run", "depth")
    o3d = tmp_path / "o3d"
    (o3d / "color").mkdir(parents=True)
    (o3d / "depth").mkdir()
    from PIL import Image
    Image.fromarray(np.zeros((4, 4), np.uint16)).save(o3d / "depth/0.png")
    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(o3d / "color/0.png")
    refused_import(cli("import", tmp_path / "run", o3d), tmp_path / "run", "intrinsic.json")


def test_failure_half_way_leaves_no_partial_capture(cli, sim, tmp_path):
    """The second frame has another size: the first, already written, is not left behind."""
    from surfcli.runs.frame import Frame

    _, frames, poses = sim
    small = Frame(depth_m=frames[1].depth_m[::2, ::2], color=frames[1].color[::2, ::2],
                  K=frames[1].K, base_T_cam=frames[1].base_T_cam)
    src = write_bag(tmp_path / "t.bag", "ros1", [frames[0], small], poses)
    r = cli("import", tmp_path / "run", src, "--pose-source", "none")
    assert r.code == 2, r
    caps = tmp_path / "run" / "captures"
    assert not caps.exists() or not any(caps.iterdir())
    man = json.loads((tmp_path / "run/run.json").read_text())["commands"][-1]
    assert man["exit_status"] == 2 and man["outputs"] == []


# -- a folder of clouds -------------------------------------------------------------------

def write_cloud_folder(root: Path, frames, poses, scale: float = 1.0, pose_file="txt",
                       intrinsics: bool = True) -> Path:
    """Each frame back-projected into its camera frame and written by Open3D (PLY and PCD
    alternately), times ``scale`` (1000: millimetres), with the poses as ``poses.txt`` (TUM
    lines) or ``poses.json`` (4x4 lists) and, optionally, the camera as intrinsic.json."""
    import open3d as o3d

    root.mkdir(parents=True)
    for i, f in enumerate(frames):
        pts, col = f.points_cam()
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts * scale))
        pcd.colors = o3d.utility.Vector3dVector(col / 255.0)
        o3d.io.write_point_cloud(str(root / f"view_{i:03d}.{'ply' if i % 2 == 0 else 'pcd'}"),
                                 pcd)
    T = poses.copy()
    T[:, :3, 3] *= scale
    if pose_file == "txt":
        q = Rotation.from_matrix(T[:, :3, :3]).as_quat()
        (root / "poses.txt").write_text("# timestamp tx ty tz qx qy qz qw\n" + "".join(
            " ".join(f"{v:.17g}" for v in (0.1 * i, *T[i, :3, 3], *q[i])) + "\n"
            for i in range(len(T))))
    elif pose_file == "json":
        (root / "poses.json").write_text(json.dumps(T.tolist()))
    if intrinsics:
        h, w = frames[0].depth_m.shape
        K = frames[0].K
        o3d.io.write_pinhole_camera_intrinsic(
            str(root / "intrinsic.json"),
            o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    return root


def test_cloud_folder_round_trip_and_register_score(cli, sim, tmp_path):
    root, frames, poses = sim
    src = write_cloud_folder(tmp_path / "clouds", frames, poses)
    run = root / "run"
    r = cli("import", run, src, "--name", "clouds", "--json")
    assert r.code == 0, r
    doc = json.loads(r.out)
    assert doc["format"] == "folder" and doc["poses_found"] == 3 and doc["frames"] == 3
    # Points from a depth image with this K fall back on their own pixels: the same depth
    # (stored in 0.1 mm units, as the original), the same colour (a JPEG pass), exact poses.
    _check(run, "clouds", frames, poses, 0.5e-4, color_exact=False, color_where_valid=True)
    assert not doc["dropped"], doc["dropped"]
    r = cli("register", run, "--capture", "clouds", "--json")
    assert r.code == 0, r
    assert json.loads(r.out)["frames"] == 3
    s = cli("score", run, "--capture", "clouds", "--json")
    assert s.code == 0, s
    o = cli("score", run, "--capture", "orig", "--json")
    assert o.code == 0, o
    # The same points at the same poses; the colour went through a second JPEG pass (as
    # TUM's does), which moves a few points across the subject's colour boundary.
    a, b = json.loads(o.out), json.loads(s.out)
    assert b["score"] == pytest.approx(a["score"], abs=0.03)
    for k in a["metrics"]:
        assert b["metrics"][k]["value"] == pytest.approx(a["metrics"][k]["value"], abs=0.03), k


def test_cloud_folder_in_millimetres_and_a_virtual_camera(cli, sim, tmp_path):
    _, frames, poses = sim
    src = write_cloud_folder(tmp_path / "mm", frames[:2], poses[:2], scale=1000.0,
                             pose_file="json", intrinsics=False)
    run = tmp_path / "run"
    refused_import(cli("import", run, src), run, "--units")  # 300 mm read as 300 m
    r = cli("import", run, src, "--units", "mm", "--json")
    assert r.code == 0, r
    doc = json.loads(r.out)
    assert any("virtual camera" in n for n in doc["notes"])
    for i, f in enumerate(frames[:2]):
        g = read_frame(run / f"captures/mm/frame_{i:06d}.npz")
        assert np.max(np.abs(g.base_T_cam - poses[i])) < 1e-9  # translations back in metres
        # Every point back within half a virtual pixel sideways and 0.05 mm in depth: the
        # cloud's nearest neighbour of each re-projected point.
        from scipy.spatial import cKDTree

        pts, _ = f.points_cam()
        back, _ = g.points_cam()
        d, _ = cKDTree(pts).query(back)
        half_px = 0.5 * np.max(pts[:, 2]) / g.K[0, 0]
        assert np.max(d) <= np.hypot(half_px, 0.5e-4) + 1e-9
        assert len(back) >= 0.7 * len(pts)  # one pixel per median spacing keeps most points


@pytest.mark.parametrize("content,words", [
    ("0 0 0 0 0 0 1\n" * 3, ("line 1", "timestamp tx ty tz qx qy qz qw")),
    ("0 0 0 0 0 0 0 2\n" * 3, ("unit length",)),
    ("0 0 0 0 0 0 0 1\n" * 2, ("2 poses for 3 clouds",)),
    ("0 a 0 0 0 0 0 1\n" * 3, ("not numbers",))])
def test_cloud_folder_malformed_poses_txt(cli, sim, tmp_path, content, words):
    _, frames, poses = sim
    src = write_cloud_folder(tmp_path / "c", frames, poses, pose_file=None)
    (src / "poses.txt").write_text(content)
    run = tmp_path / "run"
    refused_import(cli("import", run, src, "--format", "folder"), run, "poses.txt", *words)


def test_cloud_folder_malformed_poses_json_and_two_pose_files(cli, sim, tmp_path):
    _, frames, poses = sim
    src = write_cloud_folder(tmp_path / "c", frames, poses, pose_file="json")
    run = tmp_path / "run"
    (src / "poses.json").write_text(json.dumps([np.eye(3).tolist()] * 3))
    refused_import(cli("import", run, src), run, "poses.json", "4x4")
    scaled = np.eye(4)
    scaled[0, 0] = 2.0
    (src / "poses.json").write_text(json.dumps([scaled.tolist()] * 3))
    refused_import(cli("import", run, src), run, "poses.json", "rigid")
    (src / "poses.json").write_text("[[1, 2")
    refused_import(cli("import", run, src), run, "poses.json", "JSON")
    (src / "poses.json").write_text(json.dumps(poses.tolist()))
    (src / "poses.txt").write_text("")
    refused_import(cli("import", run, src), run, "both poses.txt and poses.json")
