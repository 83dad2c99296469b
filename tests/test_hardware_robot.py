"""The hardware robot backend against a loopback controller: the real ur-rtde RTDE client
reads the state from ``rtde_peer`` (RTDE protocol v2 on 127.x.y.z:30004), and the programs
the backend sends arrive on the peer's script port, where they are checked at the wire."""

from __future__ import annotations

import json
import re
import socket
import time

import numpy as np
import pytest

pytest.importorskip("rtde_receive")

import rtde_peer  # noqa: E402  (tests/ is on sys.path)

from surfcli.errors import InputError, SafetyError  # noqa: E402
from surfcli.runs.frame import Frame  # noqa: E402

from rigfiles import ENVELOPE, write  # noqa: E402  (tests/ is on sys.path)



def rig_doc(host: str, port: int, **hw) -> dict:
    return {"schema": "surfcli/rigfile@1", "robot": "ur5e", "sensor": "d435i",
            "envelope": json.loads(json.dumps(ENVELOPE)),
            "hardware": {"robot_host": host, "script_port": port, "connect_timeout_s": 0.5,
                         "tcp_speed_m_s": 0.10, "tcp_accel_m_s2": 0.30, "settle_s": 0.0,
                         "move_timeout_s": 3.0, "camera": {"model": "fake"}, **hw}}


@pytest.fixture(scope="module")
def peer_module():
    p = rtde_peer.start_peer(model="ur5e")
    yield p
    p.stop()


@pytest.fixture
def peer():
    p = rtde_peer.start_peer(model="ur5e")
    yield p
    p.stop()


class FakeCamera:
    """A camera that returns a flat frame, and can 'disconnect' after some frames."""

    name = "fake-oak"
    width, height = 8, 6
    K = np.array([[5.0, 0, 4], [0, 5.0, 3], [0, 0, 1]])
    depth_scale = 1e-3

    def __init__(self, fail_after: int | None = None):
        self.fail_after, self.n = fail_after, 0

    def capture(self, base_T_cam_true):
        if self.fail_after is not None and self.n >= self.fail_after:
            raise SafetyError("camera disconnected (fake)")
        self.n += 1
        return Frame(depth_m=np.full((6, 8), 0.3, np.float32),
                     color=np.zeros((6, 8, 3), np.uint8), K=self.K, base_T_cam=np.eye(4),
                     sensor=self.name)

    def describe(self):
        return {"model": self.name, "width": 8, "height": 6, "K": self.K}


class CameraFactory:
    """Stands in for ``oak.open_camera``; ``fail_after`` frames, then a 'disconnect'."""

    def __init__(self):
        self.fail_after: int | None = None
        self.opened: list[FakeCamera] = []

    def __call__(self, spec, settle_s):
        cam = FakeCamera(self.fail_after)
        self.opened.append(cam)
        return cam


@pytest.fixture
def fake_camera(monkeypatch):
    factory = CameraFactory()
    monkeypatch.setattr("surfcli.rig.hardware.open_camera", factory)
    return factory


def moves_in(program: str) -> list[tuple[list[float], float, float]]:
    """(target, a, v) of every movel in a program."""
    out = []
    for m in re.finditer(r"movel\(p\[([^\]]+)\], a=([0-9.]+), v=([0-9.]+)", program):
        out.append(([float(x) for x in m.group(1).split(",")], float(m.group(2)),
                    float(m.group(3))))
    return out


# -- state through the real client ----------------------------------------------------------
def test_state_is_read_through_the_real_rtde_client(peer_module):
    from surfcli.rig.hardware.ur import VARIABLES, URState, vec_pose
    from surfcli.robot.kinematics import fk
    from surfcli.robot.models import get_robot

    st = URState(peer_module.host, 125.0, 0.5)
    try:
        s = st.wait_first()
        home = get_robot("ur5e").home_joints
        assert np.allclose(s.q, home)
        assert np.allclose(vec_pose(s.tcp_pose), fk(get_robot("ur5e"), home)[0], atol=1e-9)
        assert s.safety_mode == 1 and s.robot_mode == 7
        # the client asked for exactly our outputs (trailing comma stripped by the peer)
        assert peer_module.asked()[-1] == VARIABLES
        peer_module.state.force[2] = -4.5
        time.sleep(0.1)
        assert st.read().tcp_force[2] == pytest.approx(-4.5)
    finally:
        peer_module.state.force[2] = 0.0
        st.close()


def test_a_snapshot_never_mixes_two_packages():
    """ur_rtde reads one field per call while packages arrive: a package landing between the
    pose and the runtime state must not give the old pose with the new state (a program
    seen to end 0.5 m short of its last pose)."""
    from surfcli.rig.hardware.ur import URState

    class Rx:  # package 1: the arm PLAYING at home; package 2: STOPPED 0.5 m away
        def __init__(self):
            self.package, self.reads = 1, 0

        def isConnected(self):
            return True

        def getTimestamp(self):
            return float(self.package)

        def getActualTCPPose(self):
            self.reads += 1
            pose = [0.0] * 6 if self.package == 1 else [0.5, 0, 0, 0, 0, 0]
            if self.reads == 1:
                self.package = 2  # the next package arrives right after the first field
            return pose

        def getActualQ(self):
            return [0.0] * 6

        getActualTCPSpeed = getActualTCPForce = getActualQ

        def getRobotMode(self):
            return 7

        def getSafetyMode(self):
            return 1

        def getRuntimeState(self):
            return 2 if self.package == 1 else 1

    st = object.__new__(URState)
    st.host, st._rx, st._last_ts, st._last_change, st.last = "127.0.0.1", Rx(), None, 0.0, None
    s = st.read()
    assert s.timestamp == 2.0 and s.runtime_state == 1 and s.tcp_pose[0] == 0.5


def test_protective_stop_is_a_safety_error(peer_module):
    from surfcli.rig.hardware.ur import URState

    st = URState(peer_module.host, 125.0, 0.5)
    try:
        st.wait_first()
        peer_module.state.safety_mode.value = 3
        time.sleep(0.1)
        with pytest.raises(SafetyError, match="PROTECTIVE_STOP"):
            st.read()
    finally:
        peer_module.state.safety_mode.value = 1
        st.close()


def test_unreachable_robot_names_host_and_port_fast():
    from surfcli.rig.hardware.ur import URState

    host = rtde_peer.free_loopback_host()  # nothing listens on its 30004
    t = time.monotonic()
    with pytest.raises(SafetyError) as e:
        URState(host, 125.0, 0.5)
    assert time.monotonic() - t < 2.0
    msg = str(e.value)
    assert f"{host}:30004" in msg and "ping" in msg and "Remote Control" in msg


# -- the envelope, checked at the wire ------------------------------------------------------
def test_rig_file_without_envelope_or_malformed_is_exit_2(cli, tmp_path):
    doc = rig_doc("127.0.0.1", 30002)
    del doc["envelope"]
    r = cli("capture", tmp_path / "run", "--rig", "hardware", "--rig-file",
            write(tmp_path, doc), "--pose", "0,0,0.4")
    assert r.code == 2 and "no 'envelope' block" in r.err
    r = cli("capture", tmp_path / "run", "--rig", "hardware", "--pose", "0,0,0.4")
    assert r.code == 2 and "--rig-file" in r.err
    for broken, what in ((lambda e: e.pop("clearance_m"), "missing field(s) clearance_m"),
                         (lambda e: e.update(max_tcp_speed_m_s=-1), "max_tcp_speed_m_s"),
                         (lambda e: e.update(workspace_m={"min": [0, 0, 1], "max": [1, 1, 0]}),
                          "workspace_m.min must be below max"),
                         (lambda e: e.update(joint_limits_rad=[[0, 1]] * 5), "joint_limits_rad"),
                         (lambda e: e.update(max_speed=1), "unknown field(s) max_speed")):
        doc = rig_doc("127.0.0.1", 30002)
        broken(doc["envelope"])
        r = cli("capture", tmp_path / "run", "--rig", "hardware", "--rig-file",
                write(tmp_path, doc), "--pose", "0,0,0.4")
        assert r.code == 2 and what in r.err, (what, r)
    # hardware speed beyond the envelope
    doc = rig_doc("127.0.0.1", 30002, tcp_speed_m_s=0.5)
    r = cli("capture", tmp_path / "run", "--rig", "hardware", "--rig-file",
            write(tmp_path, doc), "--pose", "0,0,0.4")
    assert r.code == 2 and "exceed the envelope" in r.err
    assert not (tmp_path / "run").exists()


def test_rig_file_round_trip_keeps_the_hardware_blocks(tmp_path):
    from surfcli.robot.rigfile import load_rig_file, save_rig_file

    rig = load_rig_file(write(tmp_path, rig_doc("10.0.0.2", 30002)))
    assert rig.envelope.max_contact_force_n == 10.0 and rig.hardware.robot_host == "10.0.0.2"
    again = load_rig_file(save_rig_file(rig, tmp_path / "again.json"))
    assert again.envelope.body() == rig.envelope.body()
    assert again.hardware.body() == rig.hardware.body()


def test_unreachable_robot_via_cli_is_exit_3(cli, tmp_path):
    host = rtde_peer.free_loopback_host()
    r = cli("capture", tmp_path / "run", "--rig", "hardware", "--rig-file",
            write(tmp_path, rig_doc(host, 30002)), "--pose", "0,0,0.4")
    assert r.code == 3 and f"{host}:30004" in r.err and "ping" in r.err


def test_dry_run_plans_checks_and_sends_nothing(cli, tmp_path, peer):
    r = cli("capture", tmp_path / "run", "--rig", "hardware", "--rig-file",
            write(tmp_path, rig_doc(peer.host, peer.script_port)), "--sweep", "-0.1,0",
            "0.1,0", "--height", "0.35", "--step", "0.05", "--json")
    assert r.code == 0, r
    out = json.loads(r.out)
    assert out["dry_run"] and out["moves"] == 5 and out["sent"] == 0
    # no surface given: every move gets the near-patient limits
    assert out["max_speed_m_s"] == pytest.approx(0.04) and out["near_patient_moves"] == 5
    assert "clearance from the patient is not checked" in r.err
    assert peer.programs(wait_s=0.5) == []
    assert not (tmp_path / "run").exists()  # a dry run writes nothing


def test_envelope_excluding_the_plan_is_refused_before_anything_is_sent(cli, tmp_path, peer):
    doc = rig_doc(peer.host, peer.script_port)
    r = cli("capture", tmp_path / "run", "--rig", "hardware", "--rig-file",
            write(tmp_path, doc), "--sweep", "-0.1,0", "0.1,0", "--height", "0.05",
            "--step", "0.05", "--execute")
    assert r.code == 3, r
    assert "5 of 5 moves violate it" in r.err and "outside the workspace box" in r.err
    assert "z = 0.050 m is beyond the box's min 0.100 m" in r.err
    # a single pose out of the box in an otherwise fine plan: refused too
    traj = {"schema": "surfcli/trajectory@1",
            "poses": [{"xyz": [0.0, 0.0, 0.35]}, {"xyz": [0.0, 0.32, 0.35]}]}
    tp = write(tmp_path, traj, "traj.json")
    r = cli("capture", tmp_path / "run", "--rig", "hardware", "--rig-file",
            write(tmp_path, doc), "--trajectory", tp, "--execute")
    # the first sample of the straight path that leaves the box is named
    assert r.code == 3 and "1 of 2 moves" in r.err and "move to pose 2 of 2" in r.err, r
    assert re.search(r"the flange y = 0\.30\d m is beyond the box's max 0\.300 m", r.err), r
    assert peer.programs(wait_s=0.5) == []


def test_clearance_from_the_patient_surface(tmp_path, peer):
    from surfcli.rig.hardware import build_hardware
    from surfcli.rig.trajectory import single_pose

    rig_path = write(tmp_path, rig_doc(peer.host, peer.script_port))

    class Cfg:
        robot = None

    # a patient slab 0.25 m high under the camera: 0.30 m is 5 cm above it, 0.27 m is not
    xs, ys = np.meshgrid(np.linspace(-0.2, 0.2, 41), np.linspace(-0.15, 0.15, 31))
    rig, _ = build_hardware(Cfg(), rig_path, execute=False, surface_points=None)
    slab_scene = np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, 0.25)])
    slab = slab_scene @ rig.base_T_scene[:3, :3].T + rig.base_T_scene[:3, 3]
    rig.robot.close()
    rig, _ = build_hardware(Cfg(), rig_path, execute=False, surface_points=slab)
    arm = rig.robot
    try:
        from surfcli.geometry.transforms import inv

        ok = rig.base_T_scene @ single_pose((0.0, 0.0, 0.36)) @ inv(rig.tool_T_cam)
        arm.check_path(ok)
        (p,) = arm.last_plan
        assert p.near_patient and p.speed_m_s == pytest.approx(0.04)
        assert p.accel_m_s2 == pytest.approx(0.2) and p.min_clearance_m >= 0.05
        # far above the slab (> 0.15 m from it all the way): the rig file's own speed
        high = rig.base_T_scene @ single_pose((0.0, 0.0, 0.60)) @ inv(rig.tool_T_cam)
        arm.check_path(high)
        (p,) = arm.last_plan
        assert not p.near_patient and p.speed_m_s == pytest.approx(0.10)
        low = rig.base_T_scene @ single_pose((0.0, 0.0, 0.27)) @ inv(rig.tool_T_cam)
        with pytest.raises(SafetyError, match="closer than 0.05 m to the patient"):
            arm.check_path(low)
    finally:
        arm.close()
    assert peer.programs(wait_s=0.3) == []


def test_execute_sends_checked_programs_and_records(cli, tmp_path, peer, fake_camera):
    rig_path = write(tmp_path, rig_doc(peer.host, peer.script_port))
    r = cli("capture", tmp_path / "run", "--rig", "hardware", "--rig-file", rig_path,
            "--sweep", "-0.1,0", "0.1,0", "--height", "0.35", "--step", "0.1", "--execute",
            "--json")
    assert r.code == 0, r
    progs = peer.programs(wait_s=0.5)
    assert len(progs) == 3
    traj = json.loads((tmp_path / "run/captures/sweep/trajectory.json").read_text())
    assert traj["complete"] is True and len(traj["poses"]) == 3 and traj["rig"] == "hardware"
    from surfcli.robot.envelope import parse_envelope

    env = parse_envelope(ENVELOPE, "x")
    for prog, pose in zip(progs, traj["poses"]):
        (target, a, v), = moves_in(prog)
        assert 0 < v <= env.near_max_tcp_speed_m_s and 0 < a <= env.near_max_tcp_accel_m_s2
        assert "is_within_safety_limits(p[" in prog  # the controller's own second check
        # the target is the planned camera pose's flange, inside the box
        planned = np.asarray(pose["planned_base_T_cam"])
        rig = json.loads((tmp_path / "run/rig/rig.json").read_text())
        flange = planned @ np.linalg.inv(np.asarray(rig["tool_T_cam"]))
        assert np.allclose(target[:3], flange[:3, 3], atol=1e-6)
        # the frame's pose is the pose read back over RTDE at capture
        assert np.allclose(np.asarray(pose["base_T_cam"]), planned, atol=1e-5)
    assert rig["robot"]["kind"] == "ur_rtde" and rig["backend"] == "hardware"


def test_camera_disconnect_keeps_frames_so_far(cli, tmp_path, peer, fake_camera):
    fake_camera.fail_after = 2
    rig_path = write(tmp_path, rig_doc(peer.host, peer.script_port))
    r = cli("capture", tmp_path / "run", "--rig", "hardware", "--rig-file", rig_path,
            "--sweep", "-0.1,0", "0.1,0", "--height", "0.35", "--step", "0.05", "--execute")
    assert r.code == 3 and "camera disconnected" in r.err, r
    d = tmp_path / "run/captures/sweep"
    traj = json.loads((d / "trajectory.json").read_text())
    assert traj["complete"] is False and len(traj["poses"]) == 2
    assert traj["planned_frames"] == 5 and "camera disconnected" in traj["stopped"]
    assert sorted(p.name for p in d.glob("frame_*.npz")) == ["frame_000000.npz",
                                                             "frame_000001.npz"]
    man = json.loads((tmp_path / "run/run.json").read_text())
    rec = man["commands"][-1]
    assert rec["exit_status"] == 3
    assert "captures/sweep/frame_000001.npz" in {o["path"] for o in rec["outputs"]}
    assert "rig/rig.json" in {o["path"] for o in rec["outputs"]}
    assert rec["results"]["complete"] is False and rec["results"]["frames"] == 2
    assert "capture sweep stopped after 2 of 5 frames" in r.err
    progs = peer.programs(wait_s=0.5)
    assert "stopl(" in progs[-1] and "end_force_mode()" in progs[-1]  # stop sent on failure


@pytest.mark.parametrize("kind,msg", [(1, "PROTECTIVE_STOP"), (2, "lost the RTDE connection")])
def test_protective_stop_or_lost_connection_mid_sweep_is_exit_3(cli, tmp_path, fake_camera,
                                                                kind, msg):
    p = rtde_peer.start_peer(model="ur5e")
    try:
        p.state.fail_after.value, p.state.fail_kind.value = 2, kind
        rig_path = write(tmp_path, rig_doc(p.host, p.script_port))
        r = cli("capture", tmp_path / "run", "--rig", "hardware", "--rig-file", rig_path,
                "--sweep", "-0.1,0", "0.1,0", "--height", "0.35", "--step", "0.05",
                "--execute")
        assert r.code == 3 and msg in r.err, r
        traj = json.loads((tmp_path / "run/captures/sweep/trajectory.json").read_text())
        assert traj["complete"] is False and len(traj["poses"]) == 2
    finally:
        p.stop()


def test_dry_run_arm_refuses_to_move(tmp_path, peer):
    from surfcli.rig.hardware import build_hardware

    class Cfg:
        robot = None

    rig, _ = build_hardware(Cfg(), write(tmp_path, rig_doc(peer.host, peer.script_port)))
    try:
        with pytest.raises(SafetyError, match="dry run"):
            rig.robot.move_to(rig.robot.reported_pose())
        assert rig.robot.stop() is False
    finally:
        rig.robot.close()
    assert peer.programs(wait_s=0.3) == []


def test_sigterm_sends_the_stop_program(tmp_path, peer):
    import os
    import signal

    from surfcli.rig.hardware import build_hardware

    class Cfg:
        robot = None

    rig, _ = build_hardware(Cfg(), write(tmp_path, rig_doc(peer.host, peer.script_port)),
                            execute=True, camera=False)
    try:
        with pytest.raises(KeyboardInterrupt):
            with rig.robot.session():
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(1.0)
        assert signal.getsignal(signal.SIGTERM) in (signal.SIG_DFL, signal.default_int_handler)
    finally:
        rig.robot.close()
    (prog,) = peer.programs(wait_s=0.5)
    assert "stopl(1.5000)" in prog and "end_force_mode()" in prog and "movel" not in prog


def test_send_script_to_closed_port_is_safety_error():
    from surfcli.rig.hardware.ur import send_script

    host = rtde_peer.free_loopback_host()
    with socket.create_server((host, 0)) as s:
        port = s.getsockname()[1]
    with pytest.raises(SafetyError, match=f"{host}:{port}"):
        send_script(host, port, "def f():\nend\n", 0.5)


def test_envelope_parser_known_answers():
    from surfcli.robot.envelope import Envelope, parse_envelope

    env = parse_envelope(ENVELOPE, "rig.json")
    assert isinstance(env, Envelope)
    assert env.in_box(np.array([[0, 0, 0.1], [0, 0, 0.09], [0.41, 0, 0.3]])).tolist() == \
        [True, False, False]
    with pytest.raises(InputError, match="near_patient limits must not exceed"):
        parse_envelope({**ENVELOPE, "near_patient": {"distance_m": 0.1,
                                                     "max_tcp_speed_m_s": 0.24,
                                                     "max_tcp_accel_m_s2": 0.1}}, "rig.json")
    with pytest.raises(InputError, match="must be an object"):
        parse_envelope([1, 2], "rig.json")


# -- usplan's probe program on the hardware arm ----------------------------------------------
@pytest.fixture(scope="module")
def leg_cloud_base(tmp_path_factory):
    """A reconstruction of the leg phantom in the UR3e's base frame (as a hardware capture
    would give it), from a simulated sweep."""
    from surfcli.registration.composite import CompositeConfig, compose_capture
    from surfcli.rig.capture import CaptureConfig, record
    from surfcli.rig.registry import build_sim
    from surfcli.rig.sim.phantoms import make_phantom
    from surfcli.rig.trajectory import sweep_poses
    from surfcli.robot.rigfile import default_base_T_scene
    from surfcli.runs.clouds import Cloud, write_cloud
    from surfcli.runs.rundir import RunDir

    scene = make_phantom("leg", seed=0)
    cfg = CaptureConfig(seed=0)
    rig, ds = build_sim(cfg, scene=scene)
    root = tmp_path_factory.mktemp("hwus")
    run = RunDir(root / "sim")
    run.ensure()
    record(run, "sweep", rig, sweep_poses((-0.3, 0), (0.35, 0), 0.36, 0.05), cfg, ds)
    c = compose_capture(run.capture_dir("sweep"), CompositeConfig(cluster=False)).cloud
    B = default_base_T_scene("ur3e")
    path = root / "recon_base.ply"
    write_cloud(path, Cloud(c.points @ B[:3, :3].T + B[:3, 3], c.colors))
    return path


def usplan_rig(host, port):
    doc = rig_doc(host, port)
    doc["robot"] = "ur3e"
    doc["envelope"]["workspace_m"] = {"min": [-0.5, -0.4, 0.0], "max": [0.5, 0.4, 0.7]}
    doc["envelope"]["near_patient"]["max_tcp_speed_m_s"] = 0.05
    doc["envelope"]["clearance_m"] = 0.01
    return doc


def test_usplan_probe_program_dry_run_then_execute(cli, tmp_path, leg_cloud_base):
    p = rtde_peer.start_peer(model="ur3e")
    try:
        rig_path = write(tmp_path, usplan_rig(p.host, p.script_port))
        args = ("usplan", tmp_path / "run", "--input", leg_cloud_base, "--no-figure",
                "--rig", "hardware", "--rig-file", rig_path, "--step-mm", "10", "--json")
        # too much force for the envelope: refused, nothing sent
        r = cli(*args, "--force-n", "20")
        assert r.code == 3 and "max_contact_force_n 10 N" in r.err, r
        r = cli(*args)
        assert r.code == 0, r
        hw = json.loads(r.out)["hardware"]
        assert hw["dry_run"] and not hw["executed"] and hw["force_n"] == 5.0
        assert hw["min_clearance_m"] >= 0.01
        assert p.programs(wait_s=0.5) == []
        prog = (tmp_path / "run/usplan/hardware_program.script").read_text()
        m = re.search(r"force_mode\(get_actual_tcp_pose\(\), \[0, 0, 1, 0, 0, 0\], "
                      r"\[0\.0, 0\.0, ([0-9.]+),", prog)
        assert m and float(m.group(1)) == pytest.approx(5.0) and float(m.group(1)) <= 10.0
        moves = moves_in(prog.replace(", r=", ", XX="))
        assert moves and all(v <= 0.05 and a <= 0.2 for _, a, v in moves)
        assert "end_force_mode()" in prog
        r = cli(*args, "--execute")
        assert r.code == 0, r
        assert json.loads(r.out)["hardware"]["executed"] is True
        (sent,) = p.programs(wait_s=0.5)
        assert sent == prog and "force_mode(" in sent
    finally:
        p.stop()


def test_protective_stop_during_usplan_execute_is_exit_3(cli, tmp_path, leg_cloud_base):
    """usplan --execute on the moving loopback arm (20x faster than planned): a protective
    stop 0.3 s into the probe program stops it (one stop program, within 0.25 s of the
    fault on the stream), exit 3 with the last pose."""
    p = rtde_peer.start_peer(model="ur3e", motion=True, speedup=20.0)
    try:
        rig_path = write(tmp_path, usplan_rig(p.host, p.script_port))
        p.inject("protective_stop", at_s=0.3)  # wall seconds
        r = cli("usplan", tmp_path / "run", "--input", leg_cloud_base, "--no-figure",
                "--rig", "hardware", "--rig-file", rig_path, "--step-mm", "10", "--execute")
        assert r.code == 3, r
        assert "PROTECTIVE_STOP" in r.err and "last reported TCP position" in r.err
        fault_t, stop_t = p.timing()
        assert 0 <= stop_t - fault_t <= 0.25
        progs = p.programs(wait_s=0.3)
        assert len(progs) == 2 and "force_mode(" in progs[0]
        assert progs[1].startswith("def surfcli_stop")
    finally:
        p.stop()


def test_scan_on_hardware_dry_run_plans_the_first_step_and_sends_nothing(cli, tmp_path, peer):
    rig = write(tmp_path, rig_doc(peer.host, peer.script_port))
    r = cli("scan", tmp_path / "run", "--job", "rus", "--rig", "hardware", "--rig-file", rig)
    assert r.code == 0, r
    assert "dry run of step top" in r.err and "add --execute" in r.err
    assert peer.programs(wait_s=0.5) == []
    assert not (tmp_path / "run").exists()
