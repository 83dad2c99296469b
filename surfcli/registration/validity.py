"""Is a pairwise alignment trustworthy? The evidence, and the rules that turn it into ok/failed.

Fitness and RMSE alone cannot tell a right alignment from a wrong one: a scan turned 12 deg
about the wrong axis can still have 89 % of its points within 5 mm of the other and an RMSE
of 2 mm. An alignment is therefore "ok" only when independent pieces of evidence agree:

``overlap``           the share of matched points, in both directions (source→target and
                      target→source), on the subject; the larger share must reach
                      ``min_fitness`` (a small cloud inside a large one matches fully one way
                      only) and at least ``min_correspondences`` points must be matched.
``rmse``              the inlier RMSE (point to point) is at most ``max_rmse_m``.
``noise``             the point-to-plane residual of the matches is at the noise floor of the
                      clouds themselves: each cloud's own residual (a point against the tangent
                      plane of its nearest neighbour in the same cloud) measures sensor noise
                      plus sampling; a misaligned pair has a larger cross residual.
``degenerate``        the point-to-plane normal equations constrain all six directions: the
                      smallest eigenvalue of the scaled 6×6 Hessian relative to the largest is
                      at least ``min_conditioning`` (a plane, a sphere, a long cylinder leave
                      directions free; ICP then keeps whatever error the start had there).
``agreement``         independent starts (the prior, and RANSAC with different seeds) refine
                      to the same pose; with a trusted prior the prior itself is that second
                      estimate when the answer lies within its bound.
``ambiguous``         no other, distinct pose scores nearly as well (a flipped cylinder, a slid
                      box): when two answers are both plausible, the alignment cannot tell.
``forward_backward``  aligning target to source from the answer's inverse returns to the same
                      pose.
``prior``             with a trusted prior: the correction is within its bound.

The rules live here; ``pairwise`` gathers the evidence.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from surfcli import cores
from surfcli.geometry.transforms import rotation_angle


@dataclass
class ValidityConfig:
    """Thresholds of the validity rules (paper silent on all of them; see docs/registration.md,
    "When an alignment is ok")."""

    min_correspondences: int = 100
    """Fewer matched fine points than this is no evidence at all (a 1-point overlap)."""
    noise_ratio: float = 2.0
    """The cross residual (median point-to-plane distance of the matches) may be at most this
    many times the clouds' own residual. A correct alignment of two samplings of one surface
    has a cross residual at or below the clouds' own (the nearest neighbour across is as near
    as within); a misalignment by more than the noise adds its offset to every match."""
    noise_floor_m: float = 0.0002
    """Added to the allowed cross residual: below 0.2 mm the residual of a 2 mm voxel cloud is
    sampling, not evidence (an exact copy has an own residual of a few micrometres on a plane)."""
    min_conditioning: float = 1e-4
    """Smallest over largest eigenvalue of the point-to-plane Hessian (rotations scaled by the
    RMS radius, so all six are metres). A plane or a sphere gives 0; the leg phantom alone
    1e-5 (docs/registration.md), real table-top scenes 1e-2 and more."""
    agree_m: float = 0.004
    """Two poses agree when they move the source by less than this (centroid displacement
    plus rotation angle times RMS radius, an upper bound of the RMS displacement). Two fine
    voxels: ICP converging from different starts into one minimum lands well inside it."""
    forward_backward_m: float = 0.002
    """Largest difference between the forward answer and the inverse of the backward one."""
    min_agreeing_starts: int = 2
    """Independent starts (prior, each RANSAC seed) that must reach the answer."""
    ambiguity_ratio: float = 0.9
    """A distinct pose whose score is at least this share of the best one makes the pair
    ambiguous."""


@dataclass
class Check:
    """One rule's outcome: ``name`` (machine-readable), ``passed``, the measured ``value``
    and the ``limit`` it was held against, and a human ``message`` when it failed."""

    name: str
    passed: bool
    value: float
    limit: float
    message: str = ""

    def as_dict(self) -> dict:
        return {"name": self.name, "passed": bool(self.passed), "value": _num(self.value),
                "limit": _num(self.limit),
                **({"message": self.message} if self.message and not self.passed else {})}


def _num(v):
    v = float(v)
    return v if np.isfinite(v) else None


def centre_and_radius(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Centroid (3,) and RMS distance from it of ``points`` (n, 3)."""
    c = points.mean(axis=0)
    return c, float(np.sqrt(np.mean(np.sum((points - c) ** 2, axis=1))))


def pose_distance(T1: np.ndarray, T2: np.ndarray, centre: np.ndarray, radius: float) -> float:
    """How far apart two poses put a cloud: displacement of its centroid plus the relative
    rotation angle times its RMS radius, metres (an upper bound of the RMS displacement)."""
    D = T1 @ np.linalg.inv(T2)
    moved = float(np.linalg.norm(D[:3, :3] @ centre + D[:3, 3] - centre))
    return moved + rotation_angle(np.eye(3), D[:3, :3]) * radius


def own_residual(points: np.ndarray, normals: np.ndarray, tree=None) -> float:
    """Median distance of each point from the tangent plane of its nearest other point in
    the same cloud, metres: the noise plus sampling floor of a cloud. ``tree``: a
    ``scipy.spatial.cKDTree`` of ``points`` already built (one tree serves every query of a
    cloud)."""
    from scipy.spatial import cKDTree

    if len(points) < 2:
        return float("nan")
    _, j = (tree or cKDTree(points)).query(points, k=2, workers=cores.scipy_workers())
    j = j[:, 1]
    return float(np.median(np.abs(np.einsum("ij,ij->i", points - points[j], normals[j]))))


def cross_residual(src_points: np.ndarray, tgt_points: np.ndarray, tgt_normals: np.ndarray,
                   T: np.ndarray, distance: float, tgt_tree=None
                   ) -> tuple[float, np.ndarray, np.ndarray]:
    """Median point-to-plane distance of the transformed source points that have a target
    point within ``distance``, and those matches (source points after ``T``, target normals).
    ``tgt_tree``: a ``cKDTree`` of ``tgt_points`` already built.
    """
    from scipy.spatial import cKDTree

    p = src_points @ T[:3, :3].T + T[:3, 3]
    d, j = (tgt_tree or cKDTree(tgt_points)).query(p, distance_upper_bound=distance,
                                                   workers=cores.scipy_workers())
    ok = np.isfinite(d)
    if not ok.any():
        return float("nan"), p[:0], tgt_normals[:0]
    p, j = p[ok], j[ok]
    r = np.abs(np.einsum("ij,ij->i", p - tgt_points[j], tgt_normals[j]))
    return float(np.median(r)), p, tgt_normals[j]


def conditioning(points: np.ndarray, normals: np.ndarray) -> tuple[float, np.ndarray]:
    """Eigenvalues of the point-to-plane Gauss-Newton Hessian of matched points.

    Rows ``J_i = [((p_i - c) × n_i) / r, n_i]`` with ``c`` the centroid and ``r`` the RMS
    radius of the matches (so a rotation's row is the displacement it causes at distance r,
    and all six columns are in metres); ``H = J^T J / n``. Returns the ratio of the smallest
    to the largest eigenvalue and the six eigenvalues (ascending). Open3D's
    ``get_information_matrix_from_point_clouds`` is the point-to-point matrix (three rows per
    match) and is full rank on a plane, so it cannot show the sliding that point-to-plane ICP
    leaves free; it is still the pose graph's weight.
    """
    if len(points) < 6:
        return 0.0, np.zeros(6)
    c, r = centre_and_radius(points)
    J = np.hstack([np.cross(points - c, normals) / max(r, 1e-12), normals])
    w = np.linalg.eigvalsh(J.T @ J / len(J))
    return float(w[0] / max(w[-1], 1e-300)), w
