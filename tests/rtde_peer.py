"""A loopback stand-in for a UR controller, for tests without hardware.

Two servers in one child process:

- an **RTDE peer** (protocol version 2, the controller's port 30004) that answers the real
  ``ur_rtde`` client: ``REQUEST_PROTOCOL_VERSION`` ('V'), ``GET_URCONTROL_VERSION`` ('v'),
  ``CONTROL_PACKAGE_SETUP_OUTPUTS`` ('O'), ``CONTROL_PACKAGE_START`` ('S') and ``PAUSE``
  ('P'), then streams ``DATA_PACKAGE`` ('U') messages. It serves exactly the outputs it is
  asked for (the client sends a trailing comma, and crashes on a ``NOT_FOUND`` type): a name
  it does not know fails the test loudly instead.
- a **script port** (the secondary interface, 30002) that records every program it receives
  and "executes" it: the target of the last ``movel(p[...])`` / ``movej([...])`` becomes the
  reported pose (and joints, by the shared UR model's IK) after ``move_delay_s``.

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
        if started:
            vals = [1]
            for n in names:
                vals.extend(_value(n, st, t0))
            try:
                _send(conn, DATA, struct.pack(fmt, *vals))
            except OSError:
                return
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
    if kind == "l" or model_name is not None:
        st.pose[:] = vals[:6]
    for i in range(6):
        st.speed[i] = 0.0
    st.runtime_state.value = 1  # STOPPED


def _serve_script(srv: socket.socket, st: Shared, model_name: str | None,
                  delay_s: float) -> None:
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
    st.programs.put(program)
    _execute(program, st, model_name, delay_s)


def _main(host: str, script_port: int, st: Shared, model_name: str | None, delay_s: float,
          period_s: float) -> None:
    import threading

    rtde = socket.create_server((host, RTDE_PORT))
    script = socket.create_server((host, script_port))
    st.ready.set()

    def script_loop():
        while True:
            _serve_script(script, st, model_name, delay_s)

    threading.Thread(target=script_loop, daemon=True).start()
    while True:
        conn, _ = rtde.accept()
        with conn:
            _serve_rtde(conn, st, period_s)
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

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.join(5)


def start_peer(q0=None, model: str | None = "ur5e", move_delay_s: float = 0.05,
               period_s: float = 0.004) -> PeerHandle:
    """Start the peer process; the arm starts at joints ``q0`` (default home) of ``model``."""
    ctx = mp.get_context("spawn")
    st = Shared(ctx)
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
