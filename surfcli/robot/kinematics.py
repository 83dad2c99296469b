"""Forward and inverse kinematics of UR arms, vectorised over many configurations and poses.

Frames (``docs/robot.md``): ``base`` is DH frame 0, the controller's base frame (z up, the
frame ur-rtde and the teach pendant report poses in; ROS ``base_link`` is it turned 180 deg
about z). ``flange`` is DH frame 6 (ROS ``tool0``). ``ur_analytic_ik`` uses the same two
frames: its ``forward_kinematics`` is this module's ``fk`` to rounding.

Inverse kinematics is the closed-form solution of Hawkins, "Analytic Inverse Kinematics for
the Universal Robots UR-5/UR-10 Arms" (Georgia Tech, 2013), written here in numpy so that a
batch of poses is solved in one pass. Why not call ``ur_analytic_ik`` directly (it is ~15 us a
pose but has no batch API): for poses aligned with the base axes (a camera looking straight
down, the home pose) it computes ``theta_2+3+4`` as ``atan2`` of two round-off-sized
numbers, loses the valid solutions and prints "Warning: Detected and filtered incorrect IK
solution" on the process's stdout from C++, which would corrupt ``--json`` output. This module
reads ``theta_2+3+4`` from the rotation ``1_T_4`` instead, which is well conditioned, and
checks every solution by forward kinematics. ``ik_ur_analytic`` wraps the package for
cross-checks (``tests/test_robot.py``) with its stdout diverted to stderr.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from surfcli.geometry.transforms import inv as inv_rigid
from surfcli.robot.models import RobotModel
from surfcli.stdio import native_stdout_to_stderr

TWO_PI = 2.0 * math.pi
_DOMAIN_TOL = 1e-9  # acos/asin arguments this far beyond +-1 are clipped (round-off)
_FK_TOL_M = 1e-6  # a solution whose FK misses the pose by more is dropped
_FK_TOL_ROT = 1e-6  # max abs difference of rotation-matrix elements


def _as_poses(T: np.ndarray, what: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.ndim == 2:
        T = T[None]
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"{what} must be (n, 4, 4) or (4, 4), got {T.shape}")
    return T


def _as_joints(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.ndim == 1:
        q = q[None]
    if q.ndim != 2 or q.shape[1] != 6:
        raise ValueError(f"q must be (n, 6) or (6,), got {q.shape}")
    return q


def dh_transforms(model: RobotModel, q: np.ndarray) -> np.ndarray:
    """The six DH link transforms ``A_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``.

    Parameters
    ----------
    q : (..., 6) float
        Joint angles, radians.

    Returns
    -------
    (..., 6, 4, 4) float64
    """
    q = np.asarray(q, dtype=np.float64)
    ct, st = np.cos(q), np.sin(q)
    ca, sa = np.cos(model.alpha), np.sin(model.alpha)
    a, d = model.a, model.d
    A = np.zeros(q.shape + (4, 4))
    A[..., 0, 0] = ct
    A[..., 0, 1] = -st * ca
    A[..., 0, 2] = st * sa
    A[..., 0, 3] = a * ct
    A[..., 1, 0] = st
    A[..., 1, 1] = ct * ca
    A[..., 1, 2] = -ct * sa
    A[..., 1, 3] = a * st
    A[..., 2, 1] = sa
    A[..., 2, 2] = ca
    A[..., 2, 3] = d
    A[..., 3, 3] = 1.0
    return A


def link_frames(model: RobotModel, q: np.ndarray) -> np.ndarray:
    """Every DH frame in the base frame: ``base_T_i`` for i = 0 (identity) ... 6 (flange).

    Parameters
    ----------
    q : (n, 6) or (6,) float
        Joint angles, radians.

    Returns
    -------
    (n, 7, 4, 4) float64
    """
    q = _as_joints(q)
    A = dh_transforms(model, q)
    out = np.empty((len(q), 7, 4, 4))
    out[:, 0] = np.eye(4)
    for i in range(6):  # six chained (n, 4, 4) products; n is the vectorised axis
        out[:, i + 1] = out[:, i] @ A[:, i]
    return out


def fk(model: RobotModel, q: np.ndarray) -> np.ndarray:
    """Forward kinematics ``base_T_flange``.

    Parameters
    ----------
    q : (n, 6) or (6,) float
        Joint angles, radians.

    Returns
    -------
    (n, 4, 4) float64
    """
    q = _as_joints(q)
    A = dh_transforms(model, q)
    T = A[:, 0]
    for i in range(1, 6):
        T = T @ A[:, i]
    return T


@dataclass
class IKSolutions:
    """All closed-form IK solutions of a batch of flange poses.

    Attributes
    ----------
    joints : (n, 8, 6) float64
        Branch ``k = 4*i1 + 2*i5 + i3`` (shoulder left/right, wrist flip, elbow up/down);
        each angle shifted by a multiple of 2 pi into the joint limits, as close as possible
        to the reference configuration. NaN where the branch does not exist.
    exists : (n, 8) bool
        The branch reaches the pose (before joint limits).
    valid : (n, 8) bool
        The branch exists and every joint fits its limits.
    """

    joints: np.ndarray
    exists: np.ndarray
    valid: np.ndarray


def _wrap_angle(x: np.ndarray) -> np.ndarray:
    return (x + math.pi) % TWO_PI - math.pi


def wrap_into_limits(q: np.ndarray, joint_limits: np.ndarray,
                     q_ref: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Shift each angle by a multiple of 2 pi into its limits, nearest to a reference.

    Parameters
    ----------
    q : (..., 6) float
        Joint angles (any range); NaN stays NaN.
    joint_limits : (6, 2) float
        Lower, upper per joint (``inf`` allowed).
    q_ref : (6,) or (..., 6) float, optional
        Preferred configuration (default zeros: the representative of smallest magnitude).

    Returns
    -------
    wrapped : (..., 6) float64
        NaN where no equivalent angle fits.
    ok : (..., 6) bool
    """
    q = np.asarray(q, dtype=np.float64)
    ref = np.zeros(6) if q_ref is None else np.asarray(q_ref, dtype=np.float64)
    ref = np.broadcast_to(ref, q.shape)
    lo, hi = joint_limits[:, 0], joint_limits[:, 1]
    k0 = np.round((ref - np.nan_to_num(q)) / TWO_PI)
    # three neighbouring representatives around the one nearest the reference: enough for
    # any limits at least 2 pi wide, and the only choices that can be nearest to it
    cand = q[..., None] + TWO_PI * (k0[..., None] + np.array([-1.0, 0.0, 1.0]))
    inside = (cand >= lo[:, None] - 1e-12) & (cand <= hi[:, None] + 1e-12)
    cost = np.where(inside, np.abs(cand - ref[..., None]), np.inf)
    pick = np.argmin(cost, axis=-1)
    wrapped = np.take_along_axis(cand, pick[..., None], axis=-1)[..., 0]
    ok = np.take_along_axis(inside, pick[..., None], axis=-1)[..., 0] & np.isfinite(q)
    return np.where(ok, wrapped, np.nan), ok


def ik_raw(model: RobotModel, base_T_flange: np.ndarray,
           q6_singular: float | np.ndarray = 0.0) -> np.ndarray:
    """The eight closed-form IK branches in [-pi, pi], without joint limits.

    Parameters
    ----------
    base_T_flange : (n, 4, 4) or (4, 4) float
    q6_singular : float or (n,) float
        Wrist 3 angle to use where wrist 2 is singular (``sin q5 = 0``: wrist 1 and wrist 3
        aligned, only ``q4 + q6`` is determined).

    Returns
    -------
    (n, 8, 6) float64
        NaN for branches that do not exist or fail the forward-kinematics check.
    """
    T = _as_poses(base_T_flange, "base_T_flange")
    n = len(T)
    a2, a3, d4, d6 = model.a2, model.a3, model.d4, model.d6
    R, p = T[:, :3, :3], T[:, :3, 3]
    with np.errstate(invalid="ignore", divide="ignore"):
        # theta1: the wrist-2 centre p5 lies in the plane z1 . x = d4 (z1 horizontal)
        p5 = p - d6 * R[:, :, 2]
        r = np.hypot(p5[:, 0], p5[:, 1])
        ratio = d4 / r
        ratio = np.where(np.abs(ratio) <= 1 + _DOMAIN_TOL, np.clip(ratio, -1, 1), np.nan)
        phi = np.arctan2(p5[:, 1], p5[:, 0])
        asn = np.arcsin(ratio)
        t1 = np.stack([phi + asn, phi + math.pi - asn], axis=1)  # (n, 2)
        s1, c1 = np.sin(t1), np.cos(t1)
        # theta5: z1 . p6 = d4 + d6 cos(theta5)
        c5 = (p[:, None, 0] * s1 - p[:, None, 1] * c1 - d4) / d6
        c5 = np.where(np.abs(c5) <= 1 + _DOMAIN_TOL, np.clip(c5, -1, 1), np.nan)
        a5 = np.arccos(c5)
        t5 = np.stack([a5, -a5], axis=2)  # (n, 2, 2)
        s5 = np.sin(t5)
        # theta6: z1 in flange coordinates is (s5 c6, -s5 s6, c5)
        xz = R[:, None, 0, 0] * s1 - R[:, None, 1, 0] * c1  # x6 . z1, (n, 2)
        yz = R[:, None, 0, 1] * s1 - R[:, None, 1, 1] * c1  # y6 . z1
        sg = np.sign(s5)
        t6 = np.arctan2(-yz[:, :, None] * sg, xz[:, :, None] * sg)
        q6s = np.broadcast_to(np.asarray(q6_singular, np.float64).reshape(-1, 1, 1),
                              (n, 1, 1))
        # below ~sqrt(eps) x6.z1 and y6.z1 are pure round-off: treat as singular
        t6 = np.where(np.abs(s5) < 1e-7, q6s, t6)
        # theta2, theta3, theta4 from 1_T_4 = A1^-1 T A6^-1 A5^-1: a planar 2-link problem
        # plus theta234 read off a well-conditioned rotation column
        zeros = np.zeros((n, 2, 2))
        q_a1 = np.stack([np.broadcast_to(t1[:, :, None], (n, 2, 2))] + [zeros] * 5, axis=-1)
        q_a56 = np.stack([zeros] * 4 + [t5, t6], axis=-1)
        A1 = dh_transforms(model, q_a1)[..., 0, :, :]
        A56 = dh_transforms(model, q_a56)
        T14 = (inv_rigid(A1) @ T[:, None, None] @ inv_rigid(A56[..., 5, :, :])
               @ inv_rigid(A56[..., 4, :, :]))
        px = T14[..., 0, 3]
        py = T14[..., 1, 3]  # frame-3 origin = frame-4 origin - d4 along z (z3 = z1)
        c3 = (px ** 2 + py ** 2 - a2 ** 2 - a3 ** 2) / (2 * a2 * a3)
        c3 = np.where(np.abs(c3) <= 1 + _DOMAIN_TOL, np.clip(c3, -1, 1), np.nan)
        a3c = np.arccos(c3)
        t3 = np.stack([a3c, -a3c], axis=3)  # (n, 2, 2, 2)
        t2 = (np.arctan2(py, px)[..., None]
              - np.arctan2(a3 * np.sin(t3), a2 + a3 * np.cos(t3)))
        t234 = np.arctan2(T14[..., 1, 0], T14[..., 0, 0])
        t4 = t234[..., None] - t2 - t3
    b = (n, 2, 2, 2)
    q = np.stack([np.broadcast_to(t1[:, :, None, None], b),
                  t2, t3, t4,
                  np.broadcast_to(t5[..., None], b),
                  np.broadcast_to(t6[..., None], b)], axis=-1).reshape(n, 8, 6)
    q = _wrap_angle(q)
    # last line of defence, as in every analytic solver: keep only what FK confirms
    bad = ~np.all(np.isfinite(q), axis=-1)
    Tq = fk(model, np.nan_to_num(q).reshape(-1, 6)).reshape(n, 8, 4, 4)
    err_p = np.abs(Tq[..., :3, 3] - p[:, None]).max(axis=-1)
    err_r = np.abs(Tq[..., :3, :3] - R[:, None]).max(axis=(-1, -2))
    bad |= (err_p > _FK_TOL_M) | (err_r > _FK_TOL_ROT)
    q[bad] = np.nan
    return q


def ik(model: RobotModel, base_T_flange: np.ndarray, q_ref: np.ndarray | None = None,
       joint_limits: np.ndarray | None = None) -> IKSolutions:
    """Inverse kinematics of a batch of flange poses: all eight branches, within limits.

    Parameters
    ----------
    model : RobotModel
    base_T_flange : (n, 4, 4) or (4, 4) float
        Flange poses in the base frame.
    q_ref : (6,) or (n, 6) float, optional
        Reference configuration (e.g. the current joints): each angle is shifted by
        multiples of 2 pi to lie nearest to it, and the singular wrist-3 angle copies it.
        Default ``model.home_joints``.
    joint_limits : (6, 2) float, optional
        Default ``model.joint_limits``.

    Returns
    -------
    IKSolutions
        ``joints (n, 8, 6)``, ``exists (n, 8)``, ``valid (n, 8)``.
    """
    T = _as_poses(base_T_flange, "base_T_flange")
    lim = model.joint_limits if joint_limits is None else np.asarray(joint_limits, float)
    ref = model.home_joints if q_ref is None else np.asarray(q_ref, np.float64)
    ref_n = np.broadcast_to(ref, (len(T), 6))
    raw = ik_raw(model, T, q6_singular=ref_n[:, 5])
    exists = np.all(np.isfinite(raw), axis=-1)
    wrapped, ok = wrap_into_limits(raw, lim, ref_n[:, None, :])
    valid = exists & np.all(ok, axis=-1)
    return IKSolutions(joints=np.where(exists[..., None], wrapped, np.nan), exists=exists,
                       valid=valid)


def ik_ur_analytic(model: RobotModel, base_T_flange: np.ndarray) -> np.ndarray:
    """The ``ur_analytic_ik`` package's solutions, padded to (n, 8, 6) with NaN.

    A cross-check of ``ik_raw`` (an independent implementation of the same closed form).
    The package has no batch function, so this loops over poses (~15 us each). Its rows are
    not branch-labelled and duplicates are removed, so compare as sets.

    Raises
    ------
    ValueError
        The model's DH table differs from the package's (e.g. after ``with_dh_errors``).
    """
    import ur_analytic_ik

    T = np.ascontiguousarray(_as_poses(base_T_flange, "base_T_flange"))
    mod = getattr(ur_analytic_ik, model.name, None)
    q_test = np.array([0.3, -1.1, 1.2, -0.7, 0.9, 0.4])
    if mod is None or not np.allclose(mod.forward_kinematics(*q_test), fk(model, q_test)[0],
                                      atol=1e-12):
        raise ValueError(f"ur_analytic_ik has no arm with the DH table of {model.name!r}")
    out = np.full((len(T), 8, 6), np.nan)
    with native_stdout_to_stderr():  # ur_analytic_ik's C++ std::cout
        for i, Ti in enumerate(T):
            sols = mod.inverse_kinematics(Ti)
            if sols:
                out[i, :len(sols)] = np.asarray(sols)
    return out
