"""A real UR arm (``Robot`` protocol): state through RTDE, motion as URScript programs.

- **State**: ``rtde_receive.RTDEReceiveInterface`` (ur-rtde) on the controller's port
  30004: actual TCP pose, joints, TCP speed and force, robot mode, safety mode, runtime
  state. Every read checks the connection (and that the data keeps coming) and the safety
  mode: a protective stop, an emergency stop or a lost connection raises ``SafetyError``
  (exit code 3).
- **Motion**: one short URScript program per move, sent to the secondary interface (port
  30002, a plain TCP socket: connect, send, close). The program sets the TCP, asks the
  controller's own ``is_within_safety_limits`` (the check ur-rtde's
  ``RTDEControlInterface.isPoseWithinSafetyLimits`` runs in its control script) and halts if
  it refuses, else ``movel`` with the rig file's speed and acceleration. The backend then
  polls RTDE until the TCP is within tolerance of the target and still, and waits the settle
  time (Filko §5.2) before the frame is taken.
- **Envelope** (``surfcli.robot.envelope``): every move is checked before anything is
  sent (``check_path``): the targets and the straight TCP path between them inside the
  workspace box, inverse kinematics inside the envelope's joint limits (the shared UR model,
  ``surfcli.robot``), the arm's collision spheres clear of the patient surface, speeds and
  accelerations within the limits (near-patient limits close to the surface).
- **Motion watchdog**: every program sent is watched until it has ended (``_watch``): each
  RTDE reading is checked for the connection, a stalled stream (no new package for
  ``stall_s``: eight state periods, at least 40 ms), the safety mode, and the TCP force against
  the envelope; and the program has a deadline, its planned duration (``program_duration_s``:
  the trapezoidal profile of every ``movel``/``movej`` at its own speed and acceleration) plus
  ``move_timeout_s``, enforced whatever the controller reports (a controller that keeps
  reporting PLAYING is stopped at the deadline). On any of them the stop program is sent at
  once and a ``MotionFault`` (exit code 3) is raised that records the fault and the arm's last
  reported pose (``URArm.faults``).
- **Stop**: ``stop()`` sends ``end_force_mode(); stopl(a)``; ``session()`` sends it on SIGINT,
  SIGTERM and on any failure after a motion was sent.
- **Dry run**: with ``execute=False`` the arm plans and checks but never opens the script
  port; ``move_to`` refuses.
"""

from __future__ import annotations

import math
import re
import signal
import socket
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Iterator

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from surfcli.errors import InputError, SafetyError
from surfcli.geometry.transforms import inv
from surfcli.robot.envelope import Envelope, HardwareConfig, PatientSurface
from surfcli.robot.collision import ArmSpheres, SensorBody
from surfcli.robot.kinematics import link_frames
from surfcli.robot.models import RobotModel
from surfcli.robot.reachability import check_poses

RTDE_PORT = 30004  # fixed: ur-rtde's RTDEReceiveInterface takes no port
VARIABLES = ["timestamp", "actual_TCP_pose", "actual_q", "actual_TCP_speed",
             "actual_TCP_force", "robot_mode", "safety_mode", "runtime_state"]
SAFETY_MODES = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY",
                5: "SAFEGUARD_STOP", 6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP",
                8: "VIOLATION", 9: "FAULT", 10: "VALIDATE_JOINT_ID", 11: "UNDEFINED",
                12: "AUTOMATIC_MODE_SAFEGUARD_STOP", 13: "SYSTEM_THREE_POSITION_ENABLING_STOP"}
ROBOT_MODES = {-1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING",
               3: "POWER_OFF", 4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING",
               8: "UPDATING_FIRMWARE"}
RUNTIME_PLAYING = 2
STALE_S = 1.0  # no new RTDE package for this long: the connection is lost (arm at rest)
# While a program runs the stream is held to a tighter bound: eight state periods (64 ms at
# 125 Hz) and at least 40 ms, so that a stalled stream is stopped within 0.1 s of the first
# missing package, while a host that is briefly busy (a GC pause) is not.
STALL_PERIODS, STALL_MIN_S = 8, 0.04
POLL_S = 0.002  # the watchdog's polling period (the client buffers the latest package)
SNAPSHOT_TRIES = 5  # reads of the RTDE fields until one package's timestamp brackets them
START_TIMEOUT_S = 2.0  # a program not PLAYING by then never started
SAMPLE_M = 0.01  # the TCP path between targets is checked every centimetre
STILL_M_S, STILL_RAD_S = 0.005, 0.02
CONTACT_CHECKED_LINKS = 3  # during probe contact only links 0..3 keep the clearance (the
# wrist, 4-6, and the tool/sensor, 7, are exempt)


class StreamFault(SafetyError):
    """The RTDE stream failed a check (``kind``: ``disconnected``, ``stalled`` or
    ``safety_mode``)."""

    def __init__(self, kind: str, message: str, hint: str | None = None):
        super().__init__(message, hint)
        self.kind = kind


class MotionFault(SafetyError):
    """The motion watchdog stopped the arm (exit code 3). ``record`` holds what happened:
    ``kind`` (``deadline``, ``disconnected``, ``stalled``, ``safety_mode``, ``force``,
    ``never_started``, ``ended_early``), when, whether the stop was delivered, and the arm's
    last reported TCP pose, joints and force."""

    def __init__(self, message: str, hint: str | None, record: dict[str, Any]):
        super().__init__(message, hint)
        self.kind = record["kind"]
        self.record = record


class EnvelopeViolation(SafetyError):
    """A plan the safety envelope refuses (``URArm.plan_moves``), raised before anything is
    sent; unlike the other ``SafetyError``s (a stop, a lost connection) the arm is fine and
    a caller may plan something else."""


def _check_hint(host: str, port: int) -> str:
    return (f"check the network (ping {host}), that the controller is on and in Remote "
            f"Control mode (PolyScope: Settings > System > Remote Control, then the pendant's "
            f"'Remote' switch), and that port {port} is not firewalled; docs/hardware.md")


def probe_port(host: str, port: int, timeout_s: float, what: str) -> None:
    """Open and close a TCP connection to ``host:port``; ``SafetyError`` if it fails."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as exc:
        raise SafetyError(f"cannot reach the robot's {what} at {host}:{port} "
                          f"({exc.strerror or exc})", hint=_check_hint(host, port)) from None


def pose_vec(T: np.ndarray) -> np.ndarray:
    """(6,) ``[x, y, z, rx, ry, rz]`` (rotation vector) of a (4, 4) pose, as URScript has it."""
    return np.concatenate([T[:3, 3], Rotation.from_matrix(T[:3, :3]).as_rotvec()])


def vec_pose(v) -> np.ndarray:
    """(4, 4) pose of a URScript ``p[x, y, z, rx, ry, rz]``."""
    v = np.asarray(v, np.float64)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(v[3:6]).as_matrix()
    T[:3, 3] = v[:3]
    return T


def script_pose(T: np.ndarray) -> str:
    return "p[" + ", ".join(f"{x:.6f}" for x in pose_vec(T)) + "]"


def move_program(tcp_target: np.ndarray, tcp_offset: np.ndarray, accel_m_s2: float,
                 speed_m_s: float, label: str) -> str:
    """One ``movel`` to ``tcp_target`` (base frame), guarded by the controller's own check."""
    p = script_pose(tcp_target)
    off = "p[" + ", ".join(f"{x:.6f}" for x in tcp_offset) + "]"
    return "\n".join([
        "def surfcli_move():",
        f"  # surfcli: {label}",
        f"  set_tcp({off})",
        f"  if not is_within_safety_limits({p}):",
        f"    textmsg(\"surfcli: {label} is outside the controller's safety limits\")",
        "    halt",
        "  end",
        f"  movel({p}, a={accel_m_s2:.4f}, v={speed_m_s:.4f})",
        "end", ""])


def stop_program(accel_m_s2: float) -> str:
    return "\n".join(["def surfcli_stop():", "  end_force_mode()",
                      f"  stopl({accel_m_s2:.4f})", "end", ""])


@dataclass
class URSnapshot:
    """One RTDE reading."""

    tcp_pose: np.ndarray  # (6,) actual_TCP_pose
    q: np.ndarray  # (6,)
    tcp_speed: np.ndarray  # (6,)
    tcp_force: np.ndarray  # (6,)
    robot_mode: int
    safety_mode: int
    runtime_state: int
    timestamp: float


class URState:
    """RTDE state of the controller at ``host`` (``RTDEReceiveInterface``).

    Raises
    ------
    SafetyError
        ur-rtde missing, or the controller cannot be reached (names host and port).
    """

    def __init__(self, host: str, frequency_hz: float = 125.0, connect_timeout_s: float = 2.0):
        self.host = host
        probe_port(host, RTDE_PORT, connect_timeout_s, "RTDE interface")
        try:
            import rtde_receive
        except ImportError:
            raise SafetyError("the ur-rtde package is not installed",
                              hint="pip install ur-rtde (or surfcli's test extras)") from None
        try:
            self._rx = rtde_receive.RTDEReceiveInterface(host, float(frequency_hz),
                                                         list(VARIABLES))
        except RuntimeError as exc:
            raise SafetyError(f"RTDE connection to {host}:{RTDE_PORT} failed ({exc})",
                              hint=_check_hint(host, RTDE_PORT)) from None
        self._last_ts, self._last_change = None, time.monotonic()
        self.last: URSnapshot | None = None  # the last reading that passed the checks

    def read(self, stale_s: float = STALE_S) -> URSnapshot:
        """The latest state; ``StreamFault`` (a ``SafetyError``) on a lost connection, no new
        package for ``stale_s``, or a safety stop."""
        rx = self._rx
        hint = "the arm may still be moving: check it; " + _check_hint(self.host, RTDE_PORT)
        if not rx.isConnected():
            raise StreamFault("disconnected", f"lost the RTDE connection to the robot at "
                                              f"{self.host}:{RTDE_PORT}", hint=hint)
        # ur_rtde reads one field per call while its receive thread writes whole packages:
        # a snapshot counts only when the package's timestamp is the same before and after
        # its fields were read (else the pose could be one package's and the runtime state
        # the next one's)
        for _ in range(SNAPSHOT_TRIES):
            ts = float(rx.getTimestamp())
            fields = (rx.getActualTCPPose(), rx.getActualQ(), rx.getActualTCPSpeed(),
                      rx.getActualTCPForce(), rx.getRobotMode(), rx.getSafetyMode(),
                      rx.getRuntimeState())
            if float(rx.getTimestamp()) == ts:
                break
        now = time.monotonic()
        if ts != self._last_ts:
            self._last_ts, self._last_change = ts, now
        elif now - self._last_change > stale_s:
            raise StreamFault("stalled", f"lost the RTDE connection to the robot at "
                                         f"{self.host}:{RTDE_PORT}: no new state for "
                                         f"{now - self._last_change:.2f} s", hint=hint)
        pose, q, speed, force, robot_mode, safety_mode, runtime = fields
        s = URSnapshot(tcp_pose=np.asarray(pose, float), q=np.asarray(q, float),
                       tcp_speed=np.asarray(speed, float), tcp_force=np.asarray(force, float),
                       robot_mode=int(robot_mode), safety_mode=int(safety_mode),
                       runtime_state=int(runtime), timestamp=ts)
        if s.safety_mode not in (1, 2):
            name = SAFETY_MODES.get(s.safety_mode, str(s.safety_mode))
            raise StreamFault("safety_mode", f"the robot is in safety mode {name}: it stopped "
                                             f"itself; surfcli sends no further motion",
                              hint="look at the arm and the teach pendant, clear the stop "
                                   "there, then re-run the command")
        self.last = s
        return s

    def wait_first(self, timeout_s: float = 2.0) -> URSnapshot:
        """The first reading once data flows (the client starts with zeros)."""
        deadline = time.monotonic() + timeout_s
        while self._rx.isConnected() and float(self._rx.getTimestamp()) <= 0:
            if time.monotonic() > deadline:
                raise SafetyError(f"no RTDE data from {self.host}:{RTDE_PORT} within "
                                  f"{timeout_s:g} s", hint=_check_hint(self.host, RTDE_PORT))
            time.sleep(0.01)
        return self.read()

    def close(self) -> None:
        try:
            self._rx.disconnect()
        except Exception:  # noqa: BLE001 - closing a dead connection
            pass


@dataclass
class MovePlan:
    """One checked move: the program that would be sent and what the check found."""

    index: int
    tcp_target: np.ndarray  # (4, 4) base frame
    flange_target: np.ndarray
    joints: np.ndarray  # (6,) IK at the target, nearest the start
    speed_m_s: float
    accel_m_s2: float
    near_patient: bool
    min_clearance_m: float | None
    program: str

    def command(self) -> str:
        return (f"movel({script_pose(self.tcp_target)}, a={self.accel_m_s2:.4f}, "
                f"v={self.speed_m_s:.4f})")

    def summary(self) -> dict[str, Any]:
        return {"index": self.index, "command": self.command(),
                "near_patient": self.near_patient,
                "min_clearance_m": None if self.min_clearance_m is None
                else round(self.min_clearance_m, 4)}


class URArm:
    """A UR e-series arm behind the safety envelope (``Robot`` protocol).

    Parameters
    ----------
    model : RobotModel
        The shared planning model (IK, collision spheres).
    hw : HardwareConfig
    envelope : Envelope
    base_T_scene, tool_T_cam : (4, 4) float
    sensor : SensorBody or None
        Housing on the flange (collision spheres).
    surface : PatientSurface or None
        Patient surface in the base frame; ``None``: clearance cannot be checked and the
        near-patient limits apply everywhere.
    execute : bool
        ``False`` (dry run): plan and check only; the script port is never opened.
    state : URState, optional
        An open RTDE connection (default: connect to ``hw.robot_host``).
    """

    def __init__(self, model: RobotModel, hw: HardwareConfig, envelope: Envelope,
                 base_T_scene: np.ndarray, tool_T_cam: np.ndarray,
                 sensor: SensorBody | None = None, surface: PatientSurface | None = None,
                 execute: bool = False, state: URState | None = None):
        self.model, self.name = model, model.name
        self.hw, self.envelope, self.surface, self.execute = hw, envelope, surface, execute
        self.base_T_scene = np.asarray(base_T_scene, float)
        self.scene_T_base = inv(self.base_T_scene)
        self.tool_T_cam = np.asarray(tool_T_cam, float)
        self.flange_T_tcp = vec_pose(hw.tcp_offset)
        self.spheres = ArmSpheres.from_model(model, sensor, self.tool_T_cam)
        lim = np.asarray(model.joint_limits, float)
        self.joint_limits = np.stack([np.maximum(lim[:, 0], envelope.joint_limits_rad[:, 0]),
                                      np.minimum(lim[:, 1], envelope.joint_limits_rad[:, 1])],
                                     axis=1)
        if np.any(self.joint_limits[:, 0] >= self.joint_limits[:, 1]):
            raise InputError("the envelope's joint limits leave no range inside the "
                             f"{model.name}'s own limits")
        self.state = state or URState(hw.robot_host, hw.rtde_frequency_hz,
                                      hw.connect_timeout_s)
        self.sent: list[str] = []  # programs sent, in order
        self.last_plan: list[MovePlan] = []
        self.faults: list[dict[str, Any]] = []  # the watchdog's records (MotionFault.record)
        self._moves = 0  # moves sent by move_to
        self.stall_s = max(STALL_MIN_S, STALL_PERIODS / hw.rtde_frequency_hz)
        self._snap = self.state.wait_first()
        if execute:
            if self._snap.robot_mode != 7:
                mode = ROBOT_MODES.get(self._snap.robot_mode, str(self._snap.robot_mode))
                raise SafetyError(f"the robot is in mode {mode}, not RUNNING",
                                  hint="power the arm on and release the brakes on the "
                                       "teach pendant, then re-run")
            probe_port(hw.robot_host, hw.script_port, hw.connect_timeout_s,
                       "script port (secondary interface)")

    # -- Robot protocol -------------------------------------------------------------------
    def reported_pose(self) -> np.ndarray:
        """``base_T_tool`` (flange) from the controller's actual TCP pose."""
        self._snap = self.state.read()
        return vec_pose(self._snap.tcp_pose) @ inv(self.flange_T_tcp)

    def true_pose(self) -> np.ndarray:
        return self.reported_pose()

    def joints(self) -> np.ndarray:
        self._snap = self.state.read()
        return self._snap.q.copy()

    def describe(self) -> dict[str, Any]:
        hw = self.hw.body()
        hw.pop("camera", None)
        return {"kind": "ur_rtde", **self.model.describe(), "hardware": hw,
                "envelope": self.envelope.body(), "base_T_scene": self.base_T_scene,
                "tool_T_cam": self.tool_T_cam, "execute": self.execute,
                "patient_surface_points": None if self.surface is None
                else int(len(self.surface.points))}

    def envelope_summary(self) -> dict[str, Any]:
        """The effective envelope of this arm (``Envelope.summary`` with the rig file's
        hardware block), the watchdog's stall bound, and whether the patient surface is known;
        what a dry run prints (``envelope_rows`` for a table)."""
        out = self.envelope.summary(self.hw)
        out.update(stall_s=self.stall_s, patient_surface=self.surface is not None)
        return out

    def envelope_rows(self) -> list[tuple[str, str]]:
        rows = self.envelope.summary_rows(self.hw)
        rows.append(("RTDE stall stop", f"no new state for {self.stall_s * 1000:.0f} ms"))
        if self.surface is None:
            rows.append(("patient surface", "none: clearance not checked, near-patient "
                                            "limits on every move"))
        return rows

    def move_to(self, base_T_tool: np.ndarray) -> None:
        """Check the move against the envelope, send it, wait for arrival and settle."""
        if not self.execute:
            raise SafetyError("dry run: the arm does not move without --execute")
        (plan,) = self.plan_moves(np.asarray(base_T_tool, float)[None])
        self._moves += 1
        self._send(plan.program)
        self._wait_arrival(plan)
        self._settle()

    def check_path(self, base_T_tool: np.ndarray) -> np.ndarray:
        """Check a whole sequence of flange poses (n, 4, 4) from the current state against
        the envelope without moving; returns the IK joints (n, 6) and keeps the plan in
        ``last_plan``. ``SafetyError`` names what was violated."""
        self.last_plan = self.plan_moves(np.asarray(base_T_tool, float).reshape(-1, 4, 4))
        return np.stack([p.joints for p in self.last_plan])

    # -- planning -------------------------------------------------------------------------
    def check_views(self, base_T_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The envelope test of independent candidate camera poses (n, 4, 4), base frame,
        each at its own pose (no path): flange, camera and TCP in the workspace box, IK
        within the envelope's joint limits (nearest the current joints), every collision
        sphere ``clearance_m`` from the patient surface when one is given. Returns ok (n,)
        and a reason per pose (``ok``, ``outside the workspace box``, the IK reason, ``too
        close to the patient``). The path to a chosen view is checked by ``plan_moves``."""
        T = np.asarray(base_T_cam, float).reshape(-1, 4, 4)
        F = T @ inv(self.tool_T_cam)
        pts = np.stack([F[:, :3, 3], T[:, :3, 3], (F @ self.flange_T_tcp)[:, :3, 3]], axis=1)
        pts_scene = pts @ self.scene_T_base[:3, :3].T + self.scene_T_base[:3, 3]
        box_ok = self.envelope.in_box(pts_scene.reshape(-1, 3)).reshape(-1, 3).all(axis=1)
        q = self.state.read().q
        reach = check_poses(self.model, T, self.tool_T_cam, None, self.base_T_scene,
                            spheres=self.spheres, q_ref=q, joint_limits=self.joint_limits)
        clear_ok = np.ones(len(T), bool)
        if self.surface is not None and reach.ok.any():
            ok = np.flatnonzero(reach.ok)
            c = self.spheres.world(link_frames(self.model, reach.joints[ok]))
            d = self.surface.distance(c.reshape(-1, 3)).reshape(c.shape[:2]) - self.spheres.radii
            clear_ok[ok] = d.min(axis=1) >= self.envelope.clearance_m
        reason = np.where(~box_ok, "outside the workspace box",
                          np.where(~reach.ok, reach.reason,
                                   np.where(~clear_ok, "too close to the patient", "ok")))
        return box_ok & reach.ok & clear_ok, reason

    def plan_moves(self, flange_targets: np.ndarray, contact: np.ndarray | None = None,
                   what: str = "pose") -> list[MovePlan]:
        """Envelope check of moves from the current pose through ``flange_targets``.

        ``contact`` (n,) marks moves *into* a target during the probe's contact phase (the
        wrist, the tool and the probe are then exempt from the clearance). The move from the
        current pose to the first target is checked for reach and clearance, and its end
        for the workspace box (the arm may start parked outside the box).
        """
        env, n = self.envelope, len(flange_targets)
        contact = np.zeros(n, bool) if contact is None else np.asarray(contact, bool)
        snap = self.state.read()
        start = vec_pose(snap.tcp_pose) @ inv(self.flange_T_tcp)
        F, seg = _sample_path(start, flange_targets)  # (m, 4, 4), (m,) index of the move
        first_leg = seg == 0
        is_end = np.r_[seg[1:] != seg[:-1], True]
        TCP = F @ self.flange_T_tcp
        pts = np.stack([F[:, :3, 3], (F @ self.tool_T_cam)[:, :3, 3], TCP[:, :3, 3]], axis=1)
        pts_scene = pts @ self.scene_T_base[:3, :3].T + self.scene_T_base[:3, 3]
        box_ok = env.in_box(pts_scene.reshape(-1, 3)).reshape(-1, 3).all(axis=1)
        box_ok |= first_leg & ~is_end
        reach = check_poses(self.model, F @ self.tool_T_cam, self.tool_T_cam, None,
                            self.base_T_scene, spheres=self.spheres, q_ref=snap.q,
                            joint_limits=self.joint_limits)
        clear = np.full(len(F), np.inf)
        near = np.ones(len(F), bool)
        if self.surface is not None:
            ok = np.flatnonzero(reach.ok)
            if len(ok):
                frames = link_frames(self.model, reach.joints[ok])
                c = self.spheres.world(frames)  # (k, s, 3)
                d = self.surface.distance(c.reshape(-1, 3)).reshape(c.shape[:2]) \
                    - self.spheres.radii
                exempt = contact[seg[ok]][:, None] & \
                    (self.spheres.link > CONTACT_CHECKED_LINKS)[None, :]
                clear[ok] = np.where(exempt, np.inf, d).min(axis=1)
            near = self.surface.distance(pts.reshape(-1, 3)).reshape(-1, 3).min(axis=1) \
                < env.near_distance_m
        clear_ok = clear >= env.clearance_m
        bad = ~(box_ok & reach.ok & clear_ok)
        if bad.any():
            raise EnvelopeViolation(self._violation_text(bad, box_ok, reach, clear_ok, clear,
                                                   pts_scene, seg, n, what),
                              hint="nothing was sent; change the plan or the rig file's "
                                   "envelope (docs/hardware.md)")
        plans = []
        for i in range(n):  # one program per move (n moves, not per point)
            sel = seg == i
            is_near = bool(near[sel].any()) or contact[i]
            v = min(self.hw.tcp_speed_m_s, env.near_max_tcp_speed_m_s if is_near
                    else env.max_tcp_speed_m_s)
            a = min(self.hw.tcp_accel_m_s2, env.near_max_tcp_accel_m_s2 if is_near
                    else env.max_tcp_accel_m_s2)
            k = np.flatnonzero(sel)[-1]
            mc = float(clear[sel].min()) if self.surface is not None else None
            tcp = flange_targets[i] @ self.flange_T_tcp
            plans.append(MovePlan(index=i, tcp_target=tcp, flange_target=flange_targets[i],
                                  joints=reach.joints[k], speed_m_s=v, accel_m_s2=a,
                                  near_patient=is_near, min_clearance_m=mc,
                                  program=move_program(tcp, self.hw.tcp_offset, a, v,
                                                       f"{what} {i + 1} of {n}")))
        return plans

    def _violation_text(self, bad, box_ok, reach, clear_ok, clear, pts_scene, seg, n,
                        what) -> str:
        env = self.envelope
        moves = np.unique(seg[bad])
        counts = {"outside the workspace box": int(np.unique(seg[~box_ok]).size),
                  "unreachable within the joint limits": int(np.unique(seg[~reach.ok]).size),
                  f"closer than {env.clearance_m:g} m to the patient":
                      int(np.unique(seg[reach.ok & ~clear_ok]).size)}
        parts = [f"{v} {k}" for k, v in counts.items() if v]
        j = int(np.flatnonzero(bad)[0])
        i = int(seg[j])
        p = np.round(pts_scene[j, 0], 3).tolist()
        if not box_ok[j]:
            names = ["flange", "camera", "TCP"]
            w = int(np.flatnonzero(~env.in_box(pts_scene[j]))[0])
            q = pts_scene[j, w]
            ax = int(np.flatnonzero((q < env.box_min) | (q > env.box_max))[0])
            side = "min" if q[ax] < env.box_min[ax] else "max"
            lim = (env.box_min if side == "min" else env.box_max)[ax]
            why = (f"the {names[w]} {'xyz'[ax]} = {q[ax]:.3f} m is beyond the box's {side} "
                   f"{lim:.3f} m (scene frame)")
        elif not reach.ok[j]:
            why = f"inverse kinematics: {reach.reason[j]} (envelope joint limits)"
        else:
            why = f"the arm comes within {clear[j]:.3f} m of the patient surface"
        return (f"the safety envelope refuses the plan: {len(moves)} of {n} moves violate it "
                f"({', '.join(parts)}); first: the move to {what} {i + 1} of {n}, flange at "
                f"{p} m (scene frame): {why}")

    # -- execution ------------------------------------------------------------------------
    def _send(self, program: str) -> None:
        if not self.execute:
            raise SafetyError("dry run: nothing is sent without --execute")
        send_script(self.hw.robot_host, self.hw.script_port, program,
                    self.hw.connect_timeout_s)
        self._t_sent = time.monotonic()
        self.sent.append(program)

    def _force_n(self, s: URSnapshot) -> float:
        return float(np.linalg.norm(s.tcp_force[:3]))

    def _fault(self, kind: str, message: str, hint: str | None, what: str,
               t_sent: float, deadline: float | None = None) -> None:
        """Stop the arm at once, record the fault with the arm's last reported pose, raise
        ``MotionFault``."""
        t = time.monotonic()
        delivered = self.stop()
        last = self.state.last
        rec: dict[str, Any] = {"kind": kind, "what": what, "message": message,
                               "seconds_after_send": round(t - t_sent, 4),
                               "detected_monotonic_s": t, "deadline_monotonic_s": deadline,
                               "stop_delivered": delivered}
        pose = ""
        if last is not None:
            rec.update(tcp_pose=last.tcp_pose.tolist(), q=last.q.tolist(),
                       tcp_force=last.tcp_force.tolist(), rtde_timestamp=last.timestamp)
            xyz = ", ".join(f"{v:.4f}" for v in last.tcp_pose[:3])
            pose = f"; last reported TCP position (x, y, z) = ({xyz}) m, base frame"
        self.faults.append(rec)
        stop = "the stop program was sent" if delivered else \
            "the stop program could NOT be delivered: use the emergency stop"
        raise MotionFault(f"{message} during {what}: {stop}{pose}", hint, rec)

    def _watch(self, what: str, budget_s: float, t_sent: float, done) -> URSnapshot:
        """Poll RTDE until ``done(snapshot)``; on a lost or stalled stream, a safety stop,
        force beyond the envelope or ``budget_s`` past ``t_sent``, stop and raise."""
        deadline = t_sent + budget_s
        while True:
            try:
                s = self.state.read(stale_s=self.stall_s)
            except StreamFault as exc:
                self._fault(exc.kind, exc.message, exc.hint, what, t_sent)
            f = self._force_n(s)
            if f > self.envelope.max_contact_force_n:
                self._fault("force", f"TCP force {f:.1f} N exceeds the envelope's "
                                     f"max_contact_force_n {self.envelope.max_contact_force_n:g}"
                                     f" N", "check what the arm touched before re-running",
                            what, t_sent)
            if done(s):
                return s
            if time.monotonic() > deadline:
                self._fault("deadline", f"the program did not end within its planned "
                                        f"duration plus {self.hw.move_timeout_s:g} s "
                                        f"({budget_s:.1f} s)",
                            "the controller may have refused the pose (is_within_safety_"
                            "limits; see its log on the teach pendant), or it is not in "
                            "Remote Control", what, t_sent, deadline)
            time.sleep(POLL_S)

    def _wait_arrival(self, plan: MovePlan) -> None:
        snap = self.state.last or self.state.read()
        start = vec_pose(snap.tcp_pose)
        budget = program_duration_s(plan.program, start, snap.q) + self.hw.move_timeout_s
        t_sent = self._t_sent
        target = plan.tcp_target

        def arrived(s: URSnapshot) -> bool:
            T = vec_pose(s.tcp_pose)
            dp = float(np.linalg.norm(T[:3, 3] - target[:3, 3]))
            dr = float(np.linalg.norm(Rotation.from_matrix(
                T[:3, :3].T @ target[:3, :3]).as_rotvec()))
            still = np.linalg.norm(s.tcp_speed[:3]) < STILL_M_S and \
                np.linalg.norm(s.tcp_speed[3:]) < STILL_RAD_S
            return dp <= self.hw.arrival_tol_m and dr <= self.hw.arrival_tol_rad and still

        self._snap = self._watch(f"move {self._moves} ({plan.command()})", budget, t_sent,
                                 arrived)

    def _settle(self) -> None:
        end = time.monotonic() + self.hw.settle_s
        self._snap = self._watch("the settle time", self.hw.settle_s + 1.0, time.monotonic(),
                                 lambda s: time.monotonic() >= end)

    def stop(self) -> bool:
        """Send the stop program (end force mode, ``stopl``); best effort, never raises.
        Returns whether it was delivered. Sends nothing in a dry run."""
        if not self.execute:
            return False
        try:
            send_script(self.hw.robot_host, self.hw.script_port,
                        stop_program(self.hw.stop_accel_m_s2), min(self.hw.connect_timeout_s,
                                                                   1.0))
            self.sent.append(stop_program(self.hw.stop_accel_m_s2))
            return True
        except SafetyError:
            return False

    def run_program(self, program: str, expect_tcp: np.ndarray,
                    duration_s: float | None = None) -> None:
        """Send a whole program (e.g. usplan's force-mode trajectory) and watch it to its end
        (``_watch``): it must start PLAYING, stop PLAYING and leave the TCP at
        ``expect_tcp``. Its deadline is its planned duration (the larger of ``duration_s``
        and ``program_duration_s``) plus ``move_timeout_s``, whatever the controller
        reports."""
        snap = self.state.read()
        planned = program_duration_s(program, vec_pose(snap.tcp_pose), snap.q)
        budget = max(planned, duration_s or 0.0) + self.hw.move_timeout_s
        self._send(program)
        t_sent = self._t_sent
        started = [False]

        def ended(s: URSnapshot) -> bool:
            if s.runtime_state == RUNTIME_PLAYING:
                started[0] = True
                return False
            if not started[0] and time.monotonic() - t_sent > min(START_TIMEOUT_S, budget):
                self._fault("never_started", "the program never started (the controller "
                                             "did not report PLAYING)",
                            "see the controller's log on the teach pendant; is it in Remote "
                            "Control?", "the program", t_sent)
            return started[0]

        s = self._watch("the program", budget, t_sent, ended)
        dp = float(np.linalg.norm(s.tcp_pose[:3] - expect_tcp[:3, 3]))
        if dp > max(self.hw.arrival_tol_m, 0.005):
            self._fault("ended_early", f"the program ended {dp * 1000:.1f} mm from its last "
                                       f"pose", "see the controller's log on the teach pendant",
                        "the program", t_sent)

    @contextmanager
    def session(self) -> Iterator["URArm"]:
        """While moving: SIGINT/SIGTERM send the stop program and end the command
        (``KeyboardInterrupt``); any failure after a motion was sent sends it too."""
        main = threading.current_thread() is threading.main_thread()
        old = {}

        def handler(signum, _frame):
            self.stop()
            raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")

        if main:
            for sig in (signal.SIGINT, signal.SIGTERM):
                old[sig] = signal.signal(sig, handler)
        try:
            yield self
        except BaseException:
            if self.sent and not self.sent[-1].startswith("def surfcli_stop"):
                self.stop()  # a motion was sent and no stop since
            raise
        finally:
            for sig, h in old.items():
                signal.signal(sig, h)

    def close(self) -> None:
        self.state.close()


def send_script(host: str, port: int, program: str, timeout_s: float) -> None:
    """Send a URScript program to the secondary interface (connect, send, close)."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as s:
            s.sendall(program.encode("utf-8"))
    except OSError as exc:
        raise SafetyError(f"cannot send the program to {host}:{port} ({exc.strerror or exc})",
                          hint=_check_hint(host, port)) from None


_MOTION = re.compile(r"\b(movel|movej)\(\s*(p?)\[([^\]]+)\]([^\n]*)")
_KWARG = re.compile(r"\b([av])\s*=\s*([0-9.eE+-]+)")


def move_duration_s(length: float, v: float, a: float) -> float:
    """Duration (s) of a move of ``length`` at top speed ``v`` and acceleration ``a``
    (trapezoidal profile; a triangle when the move is too short to reach ``v``)."""
    if length <= 0 or v <= 0 or a <= 0:
        return 0.0
    if length >= v * v / a:
        return length / v + v / a
    return 2.0 * math.sqrt(length / a)


def program_duration_s(program: str, start_tcp: np.ndarray, start_q: np.ndarray) -> float:
    """Planned duration of a URScript program: every ``movel(p[...], a=, v=)`` and
    ``movej([...], a=, v=)`` in order, from ``start_tcp`` (4, 4) / ``start_q`` (6,), each at its
    own speed and acceleration (URScript defaults a = 1.2 m/s^2, v = 0.25 m/s for movel,
    1.4 rad/s^2 and 1.05 rad/s for movej). Blends only shorten a program; force mode slows
    nothing but the probe's approach along its axis, which the margin covers."""
    pos = np.asarray(start_tcp, float)[:3, 3]
    q = np.asarray(start_q, float).reshape(6)
    total = 0.0
    for m in _MOTION.finditer(program):
        kw = dict(_KWARG.findall(m.group(4)))
        try:
            vals = np.array([float(x) for x in m.group(3).split(",")])
        except ValueError:
            continue
        if m.group(1) == "movel" and m.group(2) == "p" and vals.shape == (6,):
            total += move_duration_s(float(np.linalg.norm(vals[:3] - pos)),
                                     float(kw.get("v", 0.25)), float(kw.get("a", 1.2)))
            pos = vals[:3]
        elif m.group(1) == "movej" and vals.shape == (6,):
            total += move_duration_s(float(np.abs(vals - q).max()), float(kw.get("v", 1.05)),
                                     float(kw.get("a", 1.4)))
            q = vals
    return total


def _sample_path(start: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Poses along the straight TCP moves start -> targets[0] -> ... every ``SAMPLE_M``
    (rotation by slerp); returns the poses (m, 4, 4) and each one's move index (m,). Each
    move's samples exclude its start and include its end."""
    poses, seg = [], []
    prev = start
    for i, T in enumerate(targets):  # one batch per move
        length = float(np.linalg.norm(T[:3, 3] - prev[:3, 3]))
        k = max(1, int(np.ceil(length / SAMPLE_M)))
        s = np.arange(1, k + 1) / k
        rots = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([prev[:3, :3], T[:3, :3]])))(s)
        P = np.repeat(np.eye(4)[None], k, axis=0)
        P[:, :3, :3] = rots.as_matrix()
        P[:, :3, 3] = prev[:3, 3] + s[:, None] * (T[:3, 3] - prev[:3, 3])
        poses.append(P)
        seg.append(np.full(k, i))
        prev = T
    return np.concatenate(poses), np.concatenate(seg)

