"""Physical caps of the safety envelope, the motion watchdog against faults injected into
the loopback controller (``rtde_peer``) during a move, and validation at the edge."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from rigfiles import ENVELOPE, write  # noqa: E402  (tests/ is on sys.path)

HARDWARE = {"robot_host": "127.0.0.1", "script_port": 30002, "connect_timeout_s": 0.5,
            "tcp_speed_m_s": 0.04, "tcp_accel_m_s2": 0.20, "settle_s": 0.0,
            "move_timeout_s": 3.0, "camera": {"model": "fake"}}


def rig_doc(**top) -> dict:
    return {"schema": "surfcli/rigfile@1", "robot": "ur5e", "sensor": "d435i",
            "envelope": json.loads(json.dumps(ENVELOPE)),
            "hardware": json.loads(json.dumps(HARDWARE)), **top}


# -- physical caps --------------------------------------------------------------------------
def test_rig_file_in_millimetres_is_refused_naming_the_cap(cli, tmp_path):
    """Every speed and acceleration of the rig file x1000 (mm/s written as m/s): exit 2
    before anything connects, naming the field and the cap; nothing written."""
    doc = rig_doc()
    env, hw = doc["envelope"], doc["hardware"]
    for k in ("max_tcp_speed_m_s", "max_tcp_accel_m_s2"):
        env[k] *= 1000
    for k in ("max_tcp_speed_m_s", "max_tcp_accel_m_s2"):
        env["near_patient"][k] *= 1000
    for k in ("tcp_speed_m_s", "tcp_accel_m_s2"):
        hw[k] *= 1000
    r = cli("capture", tmp_path / "run", "--rig", "hardware", "--rig-file",
            write(tmp_path, doc, "rig_mm.json"), "--pose", "0,0,0.4")
    assert r.code == 2, r
    assert "'max_tcp_speed_m_s' = 200 m/s exceeds the physical cap 5 m/s" in r.err
    assert "Traceback" not in r.err and not (tmp_path / "run").exists()


@pytest.mark.parametrize("field,value,cap", [
    ("max_tcp_accel_m_s2", 500.0, "'max_tcp_accel_m_s2' = 500 m/s^2 exceeds the physical "
                                  "cap 5 m/s^2"),
    ("near_patient.max_tcp_speed_m_s", 0.3, "'near_patient.max_tcp_speed_m_s' = 0.3 m/s "
                                            "exceeds the physical cap 0.25 m/s"),
    ("near_patient.max_tcp_accel_m_s2", 2.0, "'near_patient.max_tcp_accel_m_s2' = 2 m/s^2 "
                                             "exceeds the physical cap 1.2 m/s^2"),
    ("max_contact_force_n", 10000.0, "'max_contact_force_n' = 10000 N exceeds the physical "
                                     "cap 65 N"),
    ("hardware.rtde_frequency_hz", 1000.0, "'hardware.rtde_frequency_hz' = 1000 Hz exceeds"),
    ("hardware.move_timeout_s", 20000.0, "'hardware.move_timeout_s' = 20000 s exceeds"),
    ("hardware.stop_accel_m_s2", 1500.0, "'hardware.stop_accel_m_s2' = 1500 m/s^2 exceeds"),
    ("hardware.stop_accel_m_s2", 0.0015, "the stop program would let the arm coast"),
    ("workspace", None, "workspace_m is 800 m along x, beyond the physical cap 1.7 m"),
    ("joint_speed_rad_s", 1050.0, "'joint_speed_rad_s' = 1050 rad/s exceeds the physical cap "
                                  "3.142 rad/s"),
])
def test_each_physical_cap_is_enforced(tmp_path, field, value, cap):
    from surfcli.errors import InputError
    from surfcli.robot.rigfile import load_rig_file

    doc = rig_doc()
    if field == "workspace":
        doc["envelope"]["workspace_m"] = {"min": [-400, -300, 100], "max": [400, 300, 700]}
    elif field == "joint_speed_rad_s":
        doc["joint_speed_rad_s"] = value
    elif field.startswith("hardware."):
        doc["hardware"][field.split(".")[1]] = value
    elif field.startswith("near_patient."):
        doc["envelope"]["near_patient"][field.split(".")[1]] = value
        # keep near <= general so that the cap, not the ordering, is what refuses
        doc["envelope"]["max_tcp_speed_m_s"] = max(value, 0.2)
        doc["envelope"]["max_tcp_accel_m_s2"] = max(value, 0.5)
    else:
        doc["envelope"][field] = value
    with pytest.raises(InputError) as e:
        load_rig_file(write(tmp_path, doc))
    assert cap in str(e.value)
    # the same file at the caps themselves is accepted (the caps are inclusive)
    load_rig_file(write(tmp_path, rig_doc()))


def test_effective_envelope_summary_known_values():
    from surfcli.robot.envelope import parse_envelope, parse_hardware

    env = parse_envelope(ENVELOPE, "rig.json")
    hw = parse_hardware({**HARDWARE, "tcp_speed_m_s": 0.1, "tcp_accel_m_s2": 0.3}, "rig.json")
    s = env.summary(hw)
    # away from the patient: the hardware speed (below the envelope's 0.2); near it: 0.04
    assert s["tcp_speed_m_s"] == 0.1 and s["near_patient_tcp_speed_m_s"] == 0.04
    assert s["tcp_accel_m_s2"] == 0.3 and s["near_patient_tcp_accel_m_s2"] == 0.2
    assert s["max_contact_force_n"] == 10.0 and s["caps"]["max_tcp_speed_m_s"] == 5.0
    assert s["watchdog_margin_s"] == 3.0 and s["stop_accel_m_s2"] == 1.5
    rows = dict(env.summary_rows(hw))
    assert rows["within 0.15 m of the patient"].startswith("0.04 m/s, 0.2 m/s^2")



# -- validation at the edge -------------------------------------------------------------------
@pytest.fixture(scope="module")
def cyl_scene(tmp_path_factory):
    from conftest import make_cylinder_run  # noqa: F401  (conftest is importable)
    from surfcli.cli import main

    out = tmp_path_factory.mktemp("edge") / "cyl"
    try:
        main(["sim", "phantom", "cylinder", "--seed", "0", "--length", "0.2", "--out",
              str(out)])
    except SystemExit as e:
        assert e.code == 0
    return out


@pytest.mark.parametrize("args,msg", [
    # the hang: a sweep 1 mm above the table runs through the cylinder lying on it
    (("--sweep", "-0.1,0", "0.1,0", "--height", "0.001", "--step", "0.1"),
     "is inside the scene's subject 'cylinder'"),
    (("--sweep", "1e308,0", "-1e308,0", "--height", "0.4"), "within 5 m of the scene origin"),
    (("--sweep", "-0.1,0", "0.1,0", "--height", "1e9"), "sweep height must be a positive number "
                                                        "of metres, at most 5 m"),
    (("--pose", "0,0,-0.4"), "z = -0.4 m is on or below the table top"),
    (("--pose", "0,0,0"), "z = 0 m is on or below the table top"),
    (("--pose", "1e308,0,0.4"), "beyond 5 m of the scene origin"),
    (("--pose", "0,0,400"), "beyond 5 m of the scene origin"),
    (("--pose", "0,0,0.4", "--pose-error-mm", "inf"), "pose error must be a finite number"),
    (("--pose", "0,0,0.4", "--pose-error-mm", "1e9"), "pose error must be a finite number"),
    (("--pose", "0,0,0.4", "--pose-error-deg", "inf"), "pose error must be a finite number"),
    (("--pose", "0,0,0.4", "--seed", "-1"), "seed must be an integer >= 0, got -1"),
])
def test_capture_refuses_bad_values_with_exit_2(cli, tmp_path, cyl_scene, args, msg):
    t = time.monotonic()
    r = cli("capture", tmp_path / "run", "--scene", cyl_scene, *args)
    assert r.code == 2 and msg in r.err, r
    assert "internal error" not in r.err and "Traceback" not in r.err
    assert time.monotonic() - t < 20  # the hang ran past 60 s
    assert not (tmp_path / "run" / "captures").exists() or \
        not any((tmp_path / "run" / "captures").iterdir())


def test_huge_plane_scene_is_refused_by_its_memory_estimate(cli, tmp_path):
    r = cli("sim", "scene", "plane", "--size", "1e9", "--out", tmp_path / "plane")
    assert r.code == 2 and "GiB; the limit is 2 GiB" in r.err, r
    assert not (tmp_path / "plane").exists()


def test_sweep_and_pose_known_answers():
    from surfcli.errors import InputError
    from surfcli.rig.trajectory import single_pose, sweep_poses

    P = sweep_poses((-0.1, 0), (0.1, 0), 0.3, 0.1)
    assert P.shape == (3, 4, 4) and np.allclose(P[:, 2, 3], 0.3)
    assert np.allclose(P[:, 0, 3], [-0.1, 0, 0.1])
    assert np.allclose(single_pose((0.1, 0.2, 0.3))[0, :3, 3], [0.1, 0.2, 0.3])
    for bad in ((0, 0, float("nan")), (0, 0, 5.01), (0, 0, 0.3, 0, float("inf"), 0), (0, 0)):
        with pytest.raises(InputError):
            single_pose(bad)
    with pytest.raises(InputError, match="makes"):
        sweep_poses((-5, 0), (5, 0), 0.3, 1e-6)


# -- the motion watchdog, against faults injected during a move -------------------------------
rtde_receive = pytest.importorskip("rtde_receive")
import rtde_peer  # noqa: E402  (tests/ is on sys.path)

# A bound on the fault-to-stop time that holds on a loaded, shared test machine; the 0.1 s
# requirement is measured over many repetitions by bench/bench_faults.py (docs/benchmarks.md).
STOP_BOUND_S = 0.25


def hw_rig(tmp_path, peer, **hw):
    doc = rig_doc()
    doc["hardware"].update(robot_host=peer.host, script_port=peer.script_port,
                           tcp_speed_m_s=0.1, tcp_accel_m_s2=0.5, **hw)
    doc["envelope"]["near_patient"].update(max_tcp_speed_m_s=0.1, max_tcp_accel_m_s2=0.5)
    return write(tmp_path, doc)


def executing_arm(tmp_path, peer, **hw):
    from surfcli.rig.hardware import build_hardware

    class Cfg:
        robot = None

    rig, _ = build_hardware(Cfg(), hw_rig(tmp_path, peer, **hw), execute=True, camera=False)
    return rig.robot


def there_and_back(arm, dx=0.06, v=0.1, a=0.5):
    """A two-move program from the arm's pose: +dx along base x, and back; (program, end)."""
    from surfcli.rig.hardware.ur import script_pose, vec_pose

    T0 = vec_pose(arm.state.read().tcp_pose)
    T1 = T0.copy()
    T1[0, 3] += dx
    prog = "\n".join(["def surfcli_test():", f"  movel({script_pose(T1)}, a={a}, v={v})",
                      f"  movel({script_pose(T0)}, a={a}, v={v})", "end", ""])
    return prog, T0


class FreshPeer:
    """A moving loopback controller shared by the tests of this module, its faults cleared:
    ``inject`` counts programs from the test's start."""

    def __init__(self, peer):
        st = peer.state
        st.fault.value, st.safety_mode.value, st.stalled.value = 0, 1, 0
        st.force[2] = 0.0
        st.fault_t.value = st.stop_t.value = 0.0
        st.runtime_state.value = 1
        peer.programs()  # drop what earlier tests sent
        self.peer, self.base = peer, st.motion_programs.value
        self.host, self.script_port, self.state = peer.host, peer.script_port, st

    def inject(self, fault, at_s, program=0, force_n=50.0):
        self.peer.inject(fault, at_s, program=self.base + program, force_n=force_n)

    def timing(self):
        return self.peer.timing()

    def programs(self, wait_s=0.0):
        return self.peer.programs(wait_s)


@pytest.fixture(scope="module")
def shared_peer():
    p = rtde_peer.start_peer(model="ur5e", motion=True)
    yield p
    p.stop()


@pytest.fixture
def motion_peer(request, shared_peer):
    if getattr(request, "param", None) == "own":  # a dropped connection stays dropped
        p = rtde_peer.start_peer(model="ur5e", motion=True)
        yield FreshPeer(p)
        p.stop()
    else:
        yield FreshPeer(shared_peer)


def test_program_is_watched_to_its_end_along_the_simulated_path(tmp_path, motion_peer):
    """No fault: the peer moves the TCP along the path at the program's speed (the pose
    half-way through is between the ends, the speed is the program's), and run_program
    returns when the program has ended at its last pose."""
    from surfcli.rig.hardware.ur import move_duration_s, program_duration_s, vec_pose

    arm = executing_arm(tmp_path, motion_peer)
    try:
        eff = arm.envelope_summary()  # what a dry run prints
        assert eff["stall_s"] == pytest.approx(0.064) and not eff["patient_surface"]
        assert eff["tcp_speed_m_s"] == 0.1 and eff["near_patient_tcp_speed_m_s"] == 0.1
        assert dict(arm.envelope_rows())["RTDE stall stop"] == "no new state for 64 ms"
        prog, T0 = there_and_back(arm)
        s0 = arm.state.read()
        planned = program_duration_s(prog, vec_pose(s0.tcp_pose), s0.q)
        assert planned == pytest.approx(2 * move_duration_s(0.06, 0.1, 0.5)) == \
            pytest.approx(1.6)
        t = time.monotonic()
        import threading

        seen = {}

        def look():  # one timer reads both, in order, and when it really ran
            seen["t"] = time.monotonic() - t
            seen["pose"] = arm.state._rx.getActualTCPPose()
            seen["speed"] = arm.state._rx.getActualTCPSpeed()
        threading.Timer(0.4, look).start()
        arm.run_program(prog, expect_tcp=T0)
        took = time.monotonic() - t
        assert 1.5 < took < 2.5
        # the first move: 0.06 m along x, 0.2 s up to 0.1 m/s at 0.5 m/s^2 (0.01 m), 0.4 s at
        # 0.1 m/s, 0.2 s down; a timer on a loaded machine runs late, so the expected x is
        # taken at the time the pose was read (the program starts a little after t)
        tr = seen["t"]
        assert 0.4 <= tr < 0.8, tr  # on the first move
        x = seen["pose"][0] - T0[0, 3]
        expect = 0.01 + 0.1 * (tr - 0.2) if tr <= 0.6 else 0.06 - 0.25 * (0.8 - tr) ** 2
        assert expect - 0.02 < x < expect + 0.01, (x, tr)
        if tr <= 0.55:
            assert np.linalg.norm(seen["speed"][:3]) == pytest.approx(0.1, abs=0.02)
    finally:
        arm.close()
    progs = motion_peer.programs(wait_s=0.3)
    assert progs == [prog]  # no stop was needed


@pytest.mark.parametrize("fault,kind,msg,motion_peer", [
    ("protective_stop", "safety_mode", "safety mode PROTECTIVE_STOP", "shared"),
    ("disconnect", None, "lost the RTDE connection", "own"),
    ("stall", "stalled", "no new state for", "shared"),
    ("force", "force", "TCP force 50.0 N exceeds the envelope's max_contact_force_n 10 N",
     "shared"),
], indirect=["motion_peer"])
def test_fault_during_a_program_stops_the_arm_and_records_its_pose(tmp_path, motion_peer,
                                                                  fault, kind, msg):
    from surfcli.rig.hardware.probe import execute_probe_plan
    from surfcli.rig.hardware.ur import MotionFault

    arm = executing_arm(tmp_path, motion_peer)
    try:
        prog, T0 = there_and_back(arm)
        motion_peer.inject(fault, at_s=0.4)
        with pytest.raises(MotionFault) as e:
            execute_probe_plan(arm, prog, T0, 1.6)
    finally:
        motion_peer.state.stalled.value = 0  # lets the client disconnect without its timeout
        arm.close()
    fault_t, stop_t = motion_peer.timing()
    assert fault_t > 0 and stop_t > 0
    assert 0 <= stop_t - fault_t <= STOP_BOUND_S, (fault, stop_t - fault_t)
    rec = e.value.record
    assert kind is None or rec["kind"] == kind
    if fault == "disconnect":  # the client sees a closed socket, or at worst the silence
        assert rec["kind"] in ("disconnected", "stalled")
    assert msg in str(e.value) and "the stop program was sent" in str(e.value)
    # the arm's last reported pose: part-way along the first move (0.4 s in: ~3 cm)
    assert 0.005 < rec["tcp_pose"][0] - T0[0, 3] < 0.06
    assert "last reported TCP position (x, y, z)" in str(e.value) and rec["stop_delivered"]
    progs = motion_peer.programs(wait_s=0.3)
    assert progs[0] == prog and progs[-1].startswith("def surfcli_stop")
    assert len(progs) == 2  # one stop, not one per layer


def test_controller_that_keeps_playing_is_stopped_at_the_deadline(tmp_path, motion_peer):
    """The arm stops moving but the controller reports PLAYING for ever: the deadline (the
    planned 1.6 s plus move_timeout_s) stops it."""
    from surfcli.rig.hardware.ur import MotionFault

    arm = executing_arm(tmp_path, motion_peer, move_timeout_s=0.5)
    try:
        prog, T0 = there_and_back(arm)
        motion_peer.inject("stuck", at_s=0.4)
        t = time.monotonic()
        with pytest.raises(MotionFault, match="did not end within its planned duration "
                                              r"plus 0.5 s \(2.1 s\)") as e:
            arm.run_program(prog, expect_tcp=T0)
        # not before the deadline; how soon after it is the stop bound below (a wall-clock
        # upper bound here would time the machine's load, not the deadline)
        assert time.monotonic() - t > 2.0
    finally:
        arm.close()
    rec = e.value.record
    _, stop_t = motion_peer.timing()
    assert rec["kind"] == "deadline"
    assert 0 <= stop_t - rec["deadline_monotonic_s"] <= STOP_BOUND_S
    assert motion_peer.state.runtime_state.value == 1  # the stop ended the program


def test_program_that_never_starts_is_a_fault(tmp_path, motion_peer):
    from surfcli.rig.hardware.ur import MotionFault

    arm = executing_arm(tmp_path, motion_peer, move_timeout_s=0.5)
    try:
        with pytest.raises(MotionFault, match="never started"):
            arm.run_program("def surfcli_test():\n  textmsg(\"nothing\")\nend\n",
                            expect_tcp=np.eye(4), duration_s=0.1)
    finally:
        arm.close()


@pytest.mark.parametrize("fault", ["force"])
def test_fault_during_a_capture_move_is_exit_3_and_keeps_the_frames(cli, tmp_path, monkeypatch,
                                                                   motion_peer, fault):
    """capture --execute (a camera stand-in): a fault during the third move stops the arm
    within the bound, exit 3, the two frames before it kept, the last pose in the record."""
    from test_hardware_robot import CameraFactory

    monkeypatch.setattr("surfcli.rig.hardware.open_camera", CameraFactory())
    motion_peer.inject(fault, at_s=0.2, program=2)
    r = cli("capture", tmp_path / "run", "--rig", "hardware", "--rig-file",
            hw_rig(tmp_path, motion_peer), "--sweep", "-0.05,0", "0.05,0", "--height",
            "0.45", "--step", "0.05", "--execute")
    assert r.code == 3, r
    assert "last reported TCP position (x, y, z)" in r.err, r.err
    assert "the stop program was sent" in r.err
    fault_t, stop_t = motion_peer.timing()
    assert 0 <= stop_t - fault_t <= STOP_BOUND_S
    traj = json.loads((tmp_path / "run/captures/sweep/trajectory.json").read_text())
    assert traj["complete"] is False and len(traj["poses"]) == 2
    assert "last reported TCP" in traj["stopped"]
    progs = motion_peer.programs(wait_s=0.3)
    assert progs[-1].startswith("def surfcli_stop") and \
        sum(p.startswith("def surfcli_stop") for p in progs) == 1



# -- crash cleanliness ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def top_run(tmp_path_factory):
    from conftest import make_cylinder_run

    return make_cylinder_run(tmp_path_factory.mktemp("crash"))


def fresh(top_run, tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(top_run[1], run)
    return top_run[0], run


def test_next_command_clears_a_killed_captures_leftovers(cli, tmp_path, top_run):
    """A SIGKILLed capture leaves captures/.tmp-NAME-PID-XXXX/ (with a frame in it); the next
    command on the run removes it when PID is gone, keeps a live command's, restores a
    capture moved aside for replacement, and leaves folders it cannot attribute alone."""
    import subprocess

    scene, run = fresh(top_run, tmp_path)
    dead = subprocess.Popen(["true"])
    dead.wait()
    alive = subprocess.Popen(["sleep", "60"])
    try:
        caps = run / "captures"
        killed = caps / f".tmp-sweep-{dead.pid}-ab12cd34"
        killed.mkdir()
        (killed / "frame_000000.npz").write_bytes(b"half a frame")
        running = caps / f".tmp-other-{alive.pid}-ef56gh78"
        running.mkdir()
        (caps / "top").rename(caps / f".old-top-{dead.pid}")  # killed between two renames
        legacy = caps / ".tmp-x-k3j4h5"
        legacy.mkdir()
        r = cli("capture", run, "--scene", scene, "--pose", "0,0,0.45", "--name", "again")
        assert r.code == 0, r
        assert not killed.exists() and running.is_dir() and legacy.is_dir()
        assert (caps / "top" / "trajectory.json").is_file()  # put back
        assert not (caps / f".old-top-{dead.pid}").exists()
    finally:
        alive.kill()
        alive.wait()


def test_stale_report_known_answer(tmp_path):
    from surfcli.runs.rundir import RunDir

    run = RunDir(tmp_path / "run").ensure()
    caps = run.root / "captures"
    caps.mkdir()
    (caps / ".tmp-a-999999999-xyz").mkdir()  # no such PID
    (caps / ".tmp-b").mkdir()
    run.ensure()
    assert run.stale.removed == [".tmp-a-999999999-xyz"] and run.stale.unknown == [".tmp-b"]


def test_replay_capture_keeps_its_own_rig_record(cli, tmp_path, top_run):
    scene, run = fresh(top_run, tmp_path)
    r = cli("capture", run, "--scene", scene, "--pose", "0,0,0.45", "--name", "sim2")
    assert r.code == 0, r
    own = json.loads((run / "captures/sim2/rig.json").read_text())
    assert own["backend"] == "sim"
    before = (run / "captures/sim2/rig.json").read_bytes()
    r = cli("capture", run, "--rig", "replay", "--from", run / "captures/sim2", "--pose",
            "0,0,0.45", "--name", "rep")
    assert r.code == 0, r
    rep = json.loads((run / "captures/rep/rig.json").read_text())
    assert rep["backend"] == "replay"
    assert (run / "captures/sim2/rig.json").read_bytes() == before


def test_replay_refuses_frames_without_depth(cli, tmp_path, top_run):
    from surfcli.runs.frames import read_frame, write_frame

    scene, run = fresh(top_run, tmp_path)
    src = run / "captures/top"
    (f,) = sorted(src.glob("frame_*.npz"))
    fr = read_frame(f)
    fr.depth_m[:] = np.nan
    write_frame(f, fr, depth_scale=1e-4)
    r = cli("capture", run, "--rig", "replay", "--from", src, "--pose", "0,0,0.45",
            "--name", "rep")
    assert r.code == 2 and "has no valid depth (all NaN or zero)" in r.err, r
    assert not (run / "captures/rep").exists()


def test_a_mesh_is_closed_when_every_edge_has_exactly_two_triangles():
    import open3d as o3d

    from surfcli.rig.capture import _closed

    T = np.asarray(o3d.geometry.TriangleMesh.create_sphere(0.1, 20).triangles)
    assert _closed(T) and _closed(T[:, ::-1])                   # winding does not matter
    assert _closed(np.vstack([T, T + T.max() + 1]))             # two spheres
    assert not _closed(T[:-1])                                  # a hole
    assert not _closed(np.vstack([T, T[:1]]))                   # a triangle twice
    assert not _closed(np.vstack([T, T]))                       # every edge four times
    fan = np.array([[0, 1, 2], [0, 2, 1], [0, 1, 3], [0, 3, 1]])  # edge 0-1 four times
    assert not _closed(fan) and not _closed(T[:3])
