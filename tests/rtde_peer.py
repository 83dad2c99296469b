"""A loopback stand-in for a UR controller, for tests without hardware.

Two servers in one child process:

- an **RTDE peer** (protocol version 2, the controller's port 30004) that answers the real
  ``ur_rtde`` client: ``REQUEST_PROTOCOL_VERSION`` ('V'), ``GET_URCONTROL_VERSION`` ('v'),
  ``CONTROL_PACKAGE_SETUP_OUTPUTS`` ('O'), ``CONTROL_PACKAGE_START`` ('S') and ``PAUSE``
  ('P'), then streams ``DATA_PACKAGE`` ('U') messages. It serves exactly the outputs it is
  asked for (the client sends a trailing comma, and crashes on a ``NOT_FOUND`` type): a name
  it does not know fails the test loudly instead.
- a **script port** (the secondary interface, 30002) that records every program it receives
  and "executes" it. By default the target of the last ``movel(p[...])`` / ``movej([...])``
  becomes the reported pose (and joints, by the shared UR model's IK) after
  ``move_delay_s``. With ``motion=True`` the arm instead moves through every ``movel`` /
  ``movej`` of the program in turn, at the program's own speed and acceleration (trapezoidal
  profile, ``speedup`` times faster if asked), and the state streamed over RTDE follows it:
  the TCP pose along the straight path (rotation slerped), the TCP speed, the joints
  interpolated between the IK solutions of the targets, ``runtime_state`` PLAYING while it
  runs. A stop program (``def surfcli_stop``) halts it where it is.

**Faults** (``PeerHandle.inject``) are injected at a chosen time after the start of a chosen
motion program: a protective stop (safety mode 3, the arm halts), a lost connection (the RTDE
socket is closed, the arm keeps moving), a stalled stream (the socket stays open but no data
package is sent, the arm keeps moving), excess force (``actual_TCP_force`` jumps, the arm keeps
pushing) and a stuck program (the arm stops but ``runtime_state`` stays PLAYING for ever).
The peer records when the fault became observable on the stream (``fault_t``: the first data
package that carries it; for a lost connection the moment the socket closed; for a stall the
moment the next package was due) and when the stop program arrived (``stop_t``), both on
``time.monotonic()``, which is the same clock in every process of the machine.

``ur_rtde``'s ``RTDEReceiveInterface`` takes no port argument (1.6.5: ``hostname, frequency,
variables, verbose, use_upper_range_registers, rt_priority``), so the peer listens on
port 30004 of a random address in 127.0.0.0/8 (every such address is loopback on Linux),
chosen so that concurrent test runs do not collide.

The client blocks in C++ while it connects, holding the GIL, so the peer runs in a child
process; the test controls it through shared memory (``PeerHandle``).
"""

from __future__ import annotations

import multiprocessing as mp
import random
import re
import socket
import struct
import threading
import time
from dataclasses import dataclass

import numpy as np

RTDE_PORT = 30004

# RTDE message types
V_REQ, V_URCTRL, MSG_TEXT, DATA, SETUP_OUT, SETUP_IN, START, PAUSE = (
    ord("V"), ord("v"), ord("M"), ord("U"), ord("O"), ord("I"), ord("S"), ord("P"))

# the outputs the peer can serve, with their RTDE types
TYPES = {
    "timestamp": "DOUBLE", "actual_TCP_pose": "VECTOR6D", "actual_q": "VECTOR6D",
    "actual_qd": "VECTOR6D", "actual_TCP_speed": "VECTOR6D", "actual_TCP_force": "VECTOR6D",
    "target_q": "VECTOR6D", "target_TCP_pose": "VECTOR6D",
    "robot_mode": "INT32", "safety_mode": "INT32", "runtime_state": "UINT32",
    "safety_status_bits": "UINT32", "robot_status_bits": "UINT32", "speed_scaling": "DOUBLE",
}
_FMT = {"DOUBLE": "d", "VECTOR6D": "6d", "INT32": "i", "UINT32": "I"}

# A controller's data package is one snapshot. The peer's state is written by the script
# thread (``_execute``, ``Motion``) and read field by field by the RTDE loop, so both hold
# this lock: without it a package could carry the old pose with the new STOPPED state (the
# watchdog then sees a program end 0.5 m short of its last pose).
_SNAPSHOT = threading.Lock()


class Shared:
    """Shared state between the test and the peer process."""

    def __init__(self, ctx):
        self.pose = ctx.Array("d", 6)          # actual_TCP_pose x, y, z, rx, ry, rz
        self.q = ctx.Array("d", 6)             # actual_q
        self.force = ctx.Array("d", 6)         # actual_TCP_force
        self.speed = ctx.Array("d", 6)         # actual_TCP_speed
        self.robot_mode = ctx.Value("i", 7)    # RUNNING
        self.safety_mode = ctx.Value("i", 1)   # NORMAL
        self.runtime_state = ctx.Value("i", 1)  # STOPPED
        self.drop = ctx.Event()                 # close the RTDE connection
        # after this many motion programs: -1 never; the next one triggers the event instead
        # of moving ("stop": a protective stop, "drop": the RTDE connection is lost)
        self.fail_after = ctx.Value("i", -1)
        self.fail_kind = ctx.Value("i", 0)      # 1 protective stop, 2 drop
        self.moves = ctx.Value("i", 0)
        # motion simulation and timed faults (see the module docstring)
        self.motion = ctx.Value("i", 0)         # 1: simulate motion along the program's path
        self.speedup = ctx.Value("d", 1.0)
        self.fault = ctx.Value("i", 0)          # FAULTS[name]
        self.fault_program = ctx.Value("i", 0)  # inject during this motion program (0-based)
        self.fault_at_s = ctx.Value("d", 0.0)   # ... this long after it started
        self.fault_force_n = ctx.Value("d", 50.0)
        self.fault_t = ctx.Value("d", 0.0)      # when the fault was observable on the stream
        self.fault_mark = ctx.Value("i", 0)     # 1: stamp fault_t on the next data package
        self.stalled = ctx.Value("i", 0)        # 1: send no data packages
        self.stop_t = ctx.Value("d", 0.0)       # when the first stop program arrived
        self.last_tx_t = ctx.Value("d", 0.0)    # when the last data package was sent
        self.motion_programs = ctx.Value("i", 0)
        self.ready = ctx.Event()
        self.programs = ctx.Queue()
        self.asked = ctx.Queue()                # the output names the client asked for
        self.errors = ctx.Queue()


def _send(conn: socket.socket, kind: int, payload: bytes = b"") -> None:
    conn.sendall(struct.pack(">HB", len(payload) + 3, kind) + payload)


def _recv(conn: socket.socket) -> tuple[int, bytes]:
    head = _exact(conn, 3)
    size, kind = struct.unpack(">HB", head)
    return kind, _exact(conn, size - 3)


def _exact(conn: socket.socket, n: int) -> bytes:
    buf = b""
    while len(buf) < n:
        chunk = conn.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("closed")
        buf += chunk
    return buf


def _value(name: str, st: Shared, t0: float):
    if name == "timestamp":
        return (time.monotonic() - t0,)
    if name in ("actual_TCP_pose", "target_TCP_pose"):
        return tuple(st.pose[:])
    if name in ("actual_q", "target_q"):
        return tuple(st.q[:])
    if name == "actual_TCP_force":
        return tuple(st.force[:])
    if name == "actual_TCP_speed":
        return tuple(st.speed[:])
    if name == "actual_qd":
        return (0.0,) * 6
    if name == "robot_mode":
        return (st.robot_mode.value,)
    if name == "safety_mode":
        return (st.safety_mode.value,)
    if name == "runtime_state":
        return (st.runtime_state.value,)
    if name == "safety_status_bits":
        # bit 0 normal mode, bit 2 protective stopped, bit 7 emergency stopped (robot)
        m = st.safety_mode.value
        return ((1 if m == 1 else 0) | (4 if m == 3 else 0) | (128 if m == 7 else 0),)
    if name == "robot_status_bits":
        return (0b11,)  # power on, program running bit irrelevant here
    if name == "speed_scaling":
        return (1.0,)
    raise KeyError(name)


def _serve_rtde(conn: socket.socket, st: Shared, period_s: float) -> None:
    names: list[str] = []
    fmt = ">B"
    started = False
    t0 = time.monotonic()
    conn.settimeout(0.0005)
    while not st.drop.is_set():
        try:
            kind, payload = _recv(conn)
        except socket.timeout:
            kind = None
        except (ConnectionError, OSError):
            return
        if kind == V_REQ:
            (version,) = struct.unpack(">H", payload)
            _send(conn, V_REQ, struct.pack(">B", 1 if version == 2 else 0))
        elif kind == V_URCTRL:
            _send(conn, V_URCTRL, struct.pack(">IIII", 5, 15, 0, 0))  # an e-series, PolyScope 5.15
        elif kind == SETUP_OUT:
            (freq,) = struct.unpack(">d", payload[:8])
            names = [n for n in payload[8:].decode().split(",") if n]  # trailing comma
            st.asked.put(names)
            unknown = [n for n in names if n not in TYPES]
            if unknown:
                st.errors.put(f"peer asked for outputs it cannot serve: {unknown}")
                return
            types = ",".join(TYPES[n] for n in names)
            _send(conn, SETUP_OUT, struct.pack(">B", 1) + types.encode())
            fmt = ">B" + "".join(_FMT[TYPES[n]] for n in names)
        elif kind == SETUP_IN:
            _send(conn, SETUP_IN, struct.pack(">B", 0) + b"NOT_FOUND")
        elif kind == START:
            started = True
            _send(conn, START, struct.pack(">B", 1))
        elif kind == PAUSE:
            started = False
            _send(conn, PAUSE, struct.pack(">B", 1))
        if started and not st.stalled.value:
            vals = [1]
            with _SNAPSHOT:
                for n in names:
                    vals.extend(_value(n, st, t0))
            try:
                _send(conn, DATA, struct.pack(fmt, *vals))
            except OSError:
                return
            now = time.monotonic()
            st.last_tx_t.value = now
            if st.fault_mark.value:
                st.fault_t.value, st.fault_mark.value = now, 0
            time.sleep(period_s)
        elif started:
            time.sleep(period_s)


_MOVEL = re.compile(r"movel\(\s*p\[([^\]]+)\]")
_MOVEJ = re.compile(r"movej\(\s*\[([^\]]+)\]")


def _execute(program: str, st: Shared, model_name: str | None, delay_s: float) -> None:
    """Pretend to run ``program``: the arm ends at its last movel/movej target."""
    from scipy.spatial.transform import Rotation

    targets = [("l", m) for m in _MOVEL.finditer(program)] + \
              [("j", m) for m in _MOVEJ.finditer(program)]
    if not targets:
        return
    if st.fail_after.value >= 0 and st.moves.value >= st.fail_after.value:
        if st.fail_kind.value == 1:
            st.safety_mode.value = 3  # PROTECTIVE_STOP
        else:
            st.drop.set()
        return
    st.moves.value += 1
    kind, m = max(targets, key=lambda t: t[1].start())
    vals = [float(v) for v in m.group(1).split(",")]
    with _SNAPSHOT:
        st.runtime_state.value = 2  # PLAYING
        for i in range(6):
            st.speed[i] = 0.05 if i < 3 else 0.0
    time.sleep(delay_s)
    if model_name is not None:
        from surfcli.robot.kinematics import fk, ik
        from surfcli.robot.models import get_robot

        model = get_robot(model_name)
        if kind == "l":
            T = np.eye(4)
            T[:3, :3] = Rotation.from_rotvec(vals[3:]).as_matrix()
            T[:3, 3] = vals[:3]
            sol = ik(model, T[None], q_ref=np.array(st.q[:]))
            ok = np.flatnonzero(sol.valid[0])
            if len(ok):
                d = np.abs(sol.joints[0, ok] - np.array(st.q[:])).sum(axis=1)
                st.q[:] = list(sol.joints[0, ok[np.argmin(d)]])
        else:
            st.q[:] = vals
            T = fk(model, np.array(vals))[0]
            vals = list(T[:3, 3]) + list(Rotation.from_matrix(T[:3, :3]).as_rotvec())
    with _SNAPSHOT:
        if kind == "l" or model_name is not None:
            st.pose[:] = vals[:6]
        for i in range(6):
            st.speed[i] = 0.0
        st.runtime_state.value = 1  # STOPPED


FAULTS = {"protective_stop": 1, "disconnect": 2, "stall": 3, "force": 4, "stuck": 5}
_ARGS = re.compile(r"(movel)\(\s*p\[([^\]]+)\]([^\n]*)|(movej)\(\s*\[([^\]]+)\]([^\n]*)")
_KW = re.compile(r"\b([av])\s*=\s*([0-9.eE+-]+)")


def _profile(length: float, v: float, a: float) -> tuple[float, float, float]:
    """Trapezoidal profile of a move of ``length``: (duration, top speed, accel time)."""
    if length <= 0:
        return 0.0, 0.0, 0.0
    if length >= v * v / a:
        return length / v + v / a, v, v / a
    ta = (length / a) ** 0.5
    return 2 * ta, a * ta, ta


def _progress(t: float, length: float, v: float, a: float) -> tuple[float, float]:
    """(distance travelled, speed) at time ``t`` of the profile."""
    dur, vt, ta = _profile(length, v, a)
    if t >= dur:
        return length, 0.0
    if t < ta:
        return 0.5 * a * t * t, a * t
    if t > dur - ta:
        r = dur - t
        return length - 0.5 * a * r * r, a * r
    return 0.5 * a * ta * ta + vt * (t - ta), vt


class Motion:
    """The arm moving through a program's movel/movej targets (``motion=True``)."""

    def __init__(self, st: Shared, model_name: str | None, period_s: float):
        self.st, self.model_name, self.period_s = st, model_name, period_s
        self.lock = _SNAPSHOT  # a package is never streamed half-way through an update
        self.segments: list = []
        self.t_start = 0.0
        self.index = -1
        self.model = None
        if model_name is not None:  # imported now: the first program must not wait for it
            from surfcli.robot.kinematics import fk, ik
            from surfcli.robot.models import get_robot

            self.model = get_robot(model_name)
            ik(self.model, fk(self.model, self.model.home_joints), q_ref=self.model.home_joints)
        threading.Thread(target=self._loop, daemon=True).start()

    def start(self, program: str) -> None:
        from scipy.spatial.transform import Rotation

        st = self.st
        pose = np.array(st.pose[:])
        q = np.array(st.q[:])
        segs = []
        for m in _ARGS.finditer(program):
            kw = dict(_KW.findall(m.group(3) or m.group(6) or ""))
            a, v = float(kw.get("a", 1.2)), float(kw.get("v", 0.25))
            if m.group(1):
                target = np.array([float(x) for x in m.group(2).split(",")])
                q_end = q
                if self.model is not None:
                    from surfcli.robot.kinematics import ik

                    T = np.eye(4)
                    T[:3, :3] = Rotation.from_rotvec(target[3:]).as_matrix()
                    T[:3, 3] = target[:3]
                    sol = ik(self.model, T[None], q_ref=q)
                    ok = np.flatnonzero(sol.valid[0])
                    if len(ok):
                        d = np.abs(sol.joints[0, ok] - q).sum(axis=1)
                        q_end = sol.joints[0, ok[np.argmin(d)]]
                length = float(np.linalg.norm(target[:3] - pose[:3]))
                segs.append(("l", pose, target, q, q_end, length, v, a))
                pose, q = target, q_end
            else:
                q_end = np.array([float(x) for x in m.group(5).split(",")])
                length = float(np.abs(q_end - q).max())
                target = pose
                if self.model is not None:
                    from surfcli.robot.kinematics import fk

                    T = fk(self.model, q_end)[0]
                    target = np.r_[T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_rotvec()]
                segs.append(("j", pose, target, q, q_end, length, v, a))
                pose, q = target, q_end
        with self.lock:
            self.index = st.motion_programs.value
            st.motion_programs.value += 1
            self.segments, self.t_start = segs, time.monotonic()
            st.runtime_state.value = 2  # PLAYING

    def halt(self) -> None:
        with self.lock:
            self.segments = []
            for i in range(6):
                self.st.speed[i] = 0.0
            if self.st.fault.value != FAULTS["stuck"] or self.st.stop_t.value:
                self.st.runtime_state.value = 1

    def _inject(self) -> None:
        st = self.st
        kind = st.fault.value
        if kind == FAULTS["protective_stop"]:
            st.safety_mode.value = 3
            self.segments = []
            for i in range(6):
                st.speed[i] = 0.0
            st.runtime_state.value = 1
            st.fault_mark.value = 1
        elif kind == FAULTS["force"]:
            st.force[2] = -st.fault_force_n.value  # pushing back along the base -z
            st.fault_mark.value = 1
        elif kind == FAULTS["stall"]:
            st.stalled.value = 1
            st.fault_t.value = st.last_tx_t.value + self.period_s
        elif kind == FAULTS["disconnect"]:
            st.drop.set()  # fault_t is stamped when the socket has closed
        elif kind == FAULTS["stuck"]:
            self.segments = []  # the arm stands still, the program "plays" on
            for i in range(6):
                st.speed[i] = 0.0
            st.fault_t.value = time.monotonic()
        st.fault.value = -kind  # injected once

    def _loop(self) -> None:
        from scipy.spatial.transform import Rotation, Slerp

        st = self.st
        while True:
            time.sleep(0.001)
            with self.lock:
                if not self.segments:
                    continue
                t = (time.monotonic() - self.t_start) * st.speedup.value
                if st.fault.value > 0 and self.index == st.fault_program.value and \
                        t >= st.fault_at_s.value * st.speedup.value:
                    self._inject()
                    if not self.segments:
                        continue
                for kind, p0, p1, q0, q1, length, v, a in self.segments:
                    dur = _profile(length, v, a)[0]
                    if t <= dur:
                        break
                    t -= dur
                else:  # the program has ended
                    st.pose[:], st.q[:] = list(p1), list(q1)
                    for i in range(6):
                        st.speed[i] = 0.0
                    self.segments = []
                    st.runtime_state.value = 1
                    continue
                d, speed = _progress(t, length, v, a)
                s = d / length if length > 0 else 1.0
                q = q0 + s * (q1 - q0)
                if kind == "l":
                    rot = Slerp([0.0, 1.0], Rotation.from_rotvec(np.stack([p0[3:], p1[3:]])))
                    pos = p0[:3] + s * (p1[:3] - p0[:3])
                    pose = np.r_[pos, rot([s])[0].as_rotvec()]
                    u = (p1[:3] - p0[:3]) / length if length > 0 else np.zeros(3)
                    vel = u * speed * st.speedup.value
                else:
                    pose = p0 + s * (p1 - p0)
                    if self.model is not None:
                        from surfcli.robot.kinematics import fk

                        T = fk(self.model, q)[0]
                        pose = np.r_[T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_rotvec()]
                    vel = np.zeros(3)
                st.pose[:], st.q[:] = list(pose), list(q)
                st.speed[:] = list(vel) + [0.0, 0.0, 0.0]


def _serve_script(srv: socket.socket, st: Shared, model_name: str | None,
                  delay_s: float, motion: Motion | None = None) -> None:
    srv.settimeout(0.05)
    try:
        conn, _ = srv.accept()
    except socket.timeout:
        return
    with conn:
        conn.settimeout(2.0)
        data = b""
        while True:
            try:
                chunk = conn.recv(65536)
            except socket.timeout:
                break
            if not chunk:
                break
            data += chunk
    program = data.decode(errors="replace")
    if not program:  # a connection probe
        return
    if program.startswith("def surfcli_stop") and not st.stop_t.value:
        st.stop_t.value = time.monotonic()
    st.programs.put(program)
    if motion is None:
        _execute(program, st, model_name, delay_s)
    elif program.startswith("def surfcli_stop"):
        motion.halt()
    elif _ARGS.search(program) and st.safety_mode.value in (1, 2):
        motion.start(program)


def _main(host: str, script_port: int, st: Shared, model_name: str | None, delay_s: float,
          period_s: float) -> None:
    if model_name is not None:  # imported before streaming: an import holds the GIL for a
        # second, which would stall the stream in the middle of the first move
        from scipy.spatial.transform import Rotation  # noqa: F401

        from surfcli.robot.kinematics import fk, ik  # noqa: F401
        from surfcli.robot.models import get_robot  # noqa: F401
    rtde = socket.create_server((host, RTDE_PORT))
    script = socket.create_server((host, script_port))
    motion = Motion(st, model_name, period_s) if st.motion.value else None
    st.ready.set()

    def script_loop():
        while True:
            _serve_script(script, st, model_name, delay_s, motion)

    threading.Thread(target=script_loop, daemon=True).start()
    while True:
        conn, _ = rtde.accept()
        with conn:
            _serve_rtde(conn, st, period_s)
        if st.drop.is_set() and st.fault.value == -FAULTS["disconnect"] \
                and not st.fault_t.value:
            st.fault_t.value = time.monotonic()  # the socket has just closed
        if st.drop.is_set():  # a dropped connection stays dropped: refuse reconnects
            rtde.close()
            time.sleep(3600)


def free_loopback_host() -> str:
    """A 127.x.y.z address whose port 30004 is free."""
    rnd = random.Random()
    for _ in range(50):
        host = f"127.{rnd.randint(1, 254)}.{rnd.randint(1, 254)}.{rnd.randint(2, 254)}"
        try:
            with socket.create_server((host, RTDE_PORT)):
                return host
        except OSError:
            continue
    raise RuntimeError("no free loopback address for the RTDE peer")


def free_port(host: str) -> int:
    with socket.create_server((host, 0)) as s:
        return s.getsockname()[1]


@dataclass
class PeerHandle:
    host: str
    script_port: int
    state: Shared
    proc: mp.Process

    def programs(self, wait_s: float = 0.0) -> list[str]:
        """Programs received on the script port so far."""
        out = []
        deadline = time.monotonic() + wait_s
        while True:
            try:
                out.append(self.state.programs.get(timeout=0.05))
            except Exception:  # queue.Empty
                if time.monotonic() >= deadline:
                    return out

    def asked(self) -> list[list[str]]:
        out = []
        while not self.state.asked.empty():
            out.append(self.state.asked.get())
        return out

    def inject(self, fault: str, at_s: float, program: int = 0, force_n: float = 50.0) -> None:
        """Arm ``fault`` (a key of ``FAULTS``) ``at_s`` seconds into the ``program``-th motion
        program (0-based, counted from the peer's start)."""
        st = self.state
        st.fault_program.value, st.fault_at_s.value = program, at_s
        st.fault_force_n.value = force_n
        st.fault.value = FAULTS[fault]

    def timing(self) -> tuple[float, float]:
        """(fault_t, stop_t) on ``time.monotonic()``; 0 where it has not happened."""
        return self.state.fault_t.value, self.state.stop_t.value

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.join(5)


def start_peer(q0=None, model: str | None = "ur5e", move_delay_s: float = 0.05,
               period_s: float = 0.004, motion: bool = False,
               speedup: float = 1.0) -> PeerHandle:
    """Start the peer process; the arm starts at joints ``q0`` (default home) of ``model``.
    ``motion``: simulate motion along each program's path (else jump after
    ``move_delay_s``), ``speedup`` times faster than the program asks."""
    ctx = mp.get_context("spawn")
    st = Shared(ctx)
    st.motion.value, st.speedup.value = int(motion), float(speedup)
    host = free_loopback_host()
    port = free_port(host)
    if model is not None:
        from scipy.spatial.transform import Rotation

        from surfcli.robot.kinematics import fk
        from surfcli.robot.models import get_robot

        m = get_robot(model)
        q = m.home_joints if q0 is None else np.asarray(q0, float)
        T = fk(m, q)[0]
        st.q[:] = list(q)
        st.pose[:] = list(T[:3, 3]) + list(Rotation.from_matrix(T[:3, :3]).as_rotvec())
    proc = ctx.Process(target=_main, args=(host, port, st, model, move_delay_s, period_s),
                       daemon=True)
    proc.start()
    if not st.ready.wait(30):
        proc.terminate()
        raise RuntimeError("RTDE peer did not start")
    return PeerHandle(host, port, st, proc)
