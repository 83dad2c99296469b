"""Discontinuity planes (Filko §5.5, Algorithms 4 and 5).

Edge pixels of the current depth image are clustered by k-means on their image coordinates;
each cluster's 3D points that are not degenerate (no eigenvalue ``e_thr`` times the others)
get a RANSAC plane: a DPlane with its edge points E. A DPlane is dropped when at least
``o_thr`` of its edge points are "overlapped" (Alg. 5): for a new DPlane, points of earlier
recordings lie within r of them (it lies on surface seen before); for an old one, points of
the new recording do (the surface behind it has now been seen). The flags persist, so an old
DPlane's overlap accumulates over cycles. The normal is turned toward the camera that saw
it, or the DPlane is duplicated with both orientations when the view is within 80-90 deg of
its plane.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from surfcli import cores
from surfcli.nbv.hypotheses import Hypothesis, kmeans, n_clusters, points_near
from surfcli.nbv.voi import camera_looking_along


@dataclass
class DPlaneConfig:
    """Algorithm 4 and 5 parameters (Filko §5.5)."""

    min_clusters: int = 1
    """min_c of the edge-pixel k-means (the paper gives no value)."""
    step_clusters: int = 150
    """step_c: one more cluster per this many edge pixels (the paper gives no value)."""
    degeneracy_ratio: float = 10.0
    """e_thr: a cluster whose largest eigenvalue exceeds this times each of the other two is
    a line, not a plane (§5.5: "more than 10 times")."""
    overlap_ratio: float = 0.95
    """o_thr: invalid when this share of the edge points is overlapped (§5.5: 0.95)."""
    overlap_radius_m: float = 0.002
    """r of Alg. 5 (the density radius of §5.4)."""
    perpendicular_deg: float = 80.0
    """v_thr: a view within [80, 90] deg of the plane normal cannot orient it: duplicate."""
    min_points: int = 15
    """Clusters with fewer edge points make no DPlane (a choice: a plane from a handful of
    noisy points has no meaningful normal)."""
    ransac_threshold_m: float = 0.002
    """RANSAC inlier distance (the paper gives none; about the fine voxel)."""
    ransac_iterations: int = 200
    seed: int = 0
    max_kmeans_points: int | None = 2048
    """The edge-pixel k-means fits its centres on a seeded subset of at most this many
    pixels (at least 8 per cluster), then assigns all (``hypotheses.kmeans``); None: all."""
    retire_viewed_deg: float = 45.0
    """An active DPlane is retired once some recording has looked at it from within this
    angle of its normal (inside that view's frustum and range) and Alg. 5 still has not
    invalidated it: the view it asks for has been taken and what lies behind it (a tunnel,
    an undermined wall, a dropout hole) stays unseen, so asking again adds nothing. Not in
    the paper, whose Alg. 5 alone at o_thr = 0.95 leaves such DPlanes active for ever
    (edge points at a silhouette never reach 95 % overlap); Filko's pressure ulcer stopped
    only because the orifice views were unreachable. 45 deg = ``PlannerConfig.sphere_max_deg``:
    the view taken may be the planner's sphere-slice stand-in for the DPlane's own pose, and
    that is the best view of it the arm offers. 0 disables it."""


@dataclass
class DPlane:
    """A discontinuity plane.

    Attributes
    ----------
    id : int
    centre : (3,) float64
    normal : (3,) float64
        Unit; hypotheses lie along it.
    edges : (k, 3) float64
        The edge points E (RANSAC inliers).
    overlap_flag : (k,) bool
    cycle : int
        Recording in which it was found.
    duplicate_of : int
        The id of the DPlane it duplicates with the opposite normal, or -1.
    """

    id: int
    centre: np.ndarray
    normal: np.ndarray
    edges: np.ndarray
    overlap_flag: np.ndarray
    cycle: int
    duplicate_of: int = -1
    status: str = "active"

    @property
    def overlap(self) -> int:
        return int(self.overlap_flag.sum())

    def to_dict(self) -> dict:
        return {"id": self.id, "centre": self.centre.tolist(), "normal": self.normal.tolist(),
                "n_edges": int(len(self.edges)), "overlap": self.overlap,
                "cycle": self.cycle, "duplicate_of": self.duplicate_of, "status": self.status}


def ransac_plane(pts: np.ndarray, threshold_m: float, iterations: int, seed: int = 0
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plane by RANSAC, refined by least squares on the inliers.

    Returns ``(centre (3,), unit normal (3,), inlier mask (n,))``.
    """
    rng = np.random.default_rng(seed)
    n = len(pts)
    tri = rng.integers(0, n, size=(iterations, 3))
    a, b, c = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    N = np.cross(b - a, c - a)
    ln = np.linalg.norm(N, axis=1)
    ok = ln > 1e-12
    best = np.ones(n, bool)
    if ok.any():
        N = N[ok] / ln[ok, None]
        dist = np.abs(np.einsum("knj,kj->kn", pts[None] - a[ok][:, None], N))
        inl = dist < threshold_m
        best = inl[int(np.argmax(inl.sum(axis=1)))]
    q = pts[best]
    mu = q.mean(axis=0)
    _, vec = np.linalg.eigh(np.cov((q - mu).T)) if len(q) >= 3 else (None, np.eye(3))
    return mu, vec[:, 0], best


def find_dplanes(edge_uv: np.ndarray, edge_points: np.ndarray, camera_position: np.ndarray,
                 old_points_tree, cycle: int, first_id: int,
                 config: DPlaneConfig | None = None) -> tuple[list[DPlane], list[dict]]:
    """Algorithm 4's first half for the current recording: cluster, degeneracy test, RANSAC,
    Alg. 5 overlap against the earlier recordings' points, orientation and duplication.

    Parameters
    ----------
    edge_uv : (n, 2) float
        Edge pixel coordinates of the current depth image (DE(x, y)).
    edge_points : (n, 3) float
        Their 3D points (aligned, base frame).
    camera_position : (3,) float
        The current recording position V.
    old_points_tree : scipy cKDTree or None
        Points of the earlier recordings (None for the first).

    Returns
    -------
    planes : list of DPlane
        The new valid DPlanes (duplicates included).
    rejected : list of dict
        Why each other cluster made no DPlane (degenerate, small, overlapped).
    """
    cfg = config or DPlaneConfig()
    n = len(edge_uv)
    planes: list[DPlane] = []
    rejected: list[dict] = []
    if n < cfg.min_points:
        return planes, rejected
    _, lab = kmeans(np.asarray(edge_uv, float), n_clusters(n, cfg.min_clusters,
                                                           cfg.step_clusters), cfg.seed,
                    max_points=cfg.max_kmeans_points)
    cos_perp = np.cos(np.radians(cfg.perpendicular_deg))
    nid = first_id
    for j in range(lab.max() + 1):
        pts = edge_points[lab == j]
        if len(pts) < cfg.min_points:
            rejected.append({"cluster": j, "points": len(pts), "reason": "too few points"})
            continue
        e = np.sort(np.linalg.eigvalsh(np.cov((pts - pts.mean(0)).T)))[::-1]
        if e[0] > cfg.degeneracy_ratio * max(e[1], 1e-18):
            rejected.append({"cluster": j, "points": len(pts), "reason": "degenerate (line)",
                             "eigenvalues": e.tolist()})
            continue
        centre, N, inl = ransac_plane(pts, cfg.ransac_threshold_m, cfg.ransac_iterations,
                                      cfg.seed + j)
        E = pts[inl]
        if len(E) < cfg.min_points:
            rejected.append({"cluster": j, "points": len(pts), "reason": "few plane inliers"})
            continue
        p = DPlane(nid, centre, N, E, np.zeros(len(E), bool), cycle)
        if old_points_tree is not None:
            update_overlap(p, old_points_tree, cfg.overlap_radius_m)
            if p.overlap / len(E) >= cfg.overlap_ratio:
                rejected.append({"cluster": j, "points": len(pts),
                                 "reason": "on surface seen before (Alg. 5)"})
                continue
        V = centre - np.asarray(camera_position, float)
        V /= np.linalg.norm(V)
        dot = float(V @ N)
        if abs(dot) > cos_perp:
            if dot > 0:  # turn the normal toward the camera that saw the discontinuity
                p.normal = -N
            planes.append(p)
            nid += 1
        else:
            planes.append(p)
            d = DPlane(nid + 1, centre.copy(), -N, E.copy(), p.overlap_flag.copy(), cycle,
                       duplicate_of=nid)
            planes.append(d)
            nid += 2
    return planes, rejected


def near_tree(points: np.ndarray, queries: np.ndarray, radius_m: float,
              max_cells: int = 1 << 22):
    """A cKDTree of only those ``points`` that can lie within ``radius_m`` of some of the
    ``queries`` (Alg. 5 asks "a point within r of this edge point?" for a few thousand edge
    points against all earlier recordings): points in the queries' cells of a coarse grid
    (cells >= r) or the 26 around them. Any radius query of ``queries`` gives the same
    answer as on the full tree; building it costs O(n) masks instead of an O(n log n) tree
    over every point. None when no point is near (``update_overlap`` then flags nothing,
    as with an empty tree)."""
    from scipy.spatial import cKDTree

    P = np.asarray(points, float).reshape(-1, 3)
    sel = points_near(P, queries, radius_m, max_cells)
    return cKDTree(P[sel]) if len(sel) else None


def update_overlap(plane: DPlane, tree, radius_m: float) -> None:
    """Algorithm 5: flag each not yet flagged edge point that has a point of ``tree`` within
    ``radius_m`` (CheckIdx = "belongs to the other recordings", encoded by which points the
    tree holds)."""
    todo = ~plane.overlap_flag
    if not todo.any() or tree is None:
        return
    q = plane.edges[todo]
    # a DPlane has tens to hundreds of edge points: one thread (a pool per call costs more)
    d, _ = tree.query(q, k=1, distance_upper_bound=radius_m,
                      workers=cores.scipy_workers() if len(q) > 20_000 else 1)
    idx = np.flatnonzero(todo)
    plane.overlap_flag[idx[np.isfinite(d)]] = True


def invalidate_old(planes: list[DPlane], new_tree, config: DPlaneConfig | None = None
                   ) -> list[DPlane]:
    """Alg. 4/5 at the start of a cycle: old DPlanes whose edge points now have the new
    recording's samples around them (>= o_thr) are invalidated; returns those still active."""
    cfg = config or DPlaneConfig()
    keep = []
    for p in planes:
        update_overlap(p, new_tree, cfg.overlap_radius_m)
        if p.overlap / len(p.edges) >= cfg.overlap_ratio:
            p.status = "invalidated"
        else:
            keep.append(p)
    return keep


def retire_viewed(planes: list[DPlane], base_T_cam: np.ndarray, cam,
                  config: DPlaneConfig | None = None) -> tuple[list[DPlane], list[DPlane]]:
    """Split ``planes`` into (active, retired): retired are those some recording in
    ``base_T_cam`` (k, 4, 4) saw within ``retire_viewed_deg`` of their normal (frustum,
    range and angle by ``scoring.visible``). See ``DPlaneConfig.retire_viewed_deg``."""
    from surfcli.nbv.scoring import visible

    cfg = config or DPlaneConfig()
    if not planes or cfg.retire_viewed_deg <= 0 or len(base_T_cam) == 0:
        return list(planes), []
    C = np.array([p.centre for p in planes])
    N = np.array([p.normal for p in planes])
    seen = visible(base_T_cam, C, N, cam, cfg.retire_viewed_deg).any(axis=0)
    keep, gone = [], []
    for p, s in zip(planes, seen):
        if s:
            p.status = "retired (viewed within %g deg of its normal, still open)" \
                % cfg.retire_viewed_deg
            gone.append(p)
        else:
            keep.append(p)
    return keep, gone


def dplane_hypotheses(planes: list[DPlane], d_rec: float) -> list[Hypothesis]:
    """Algorithm 4's last loop: a pose ``d_rec`` from each DPlane's centre along its normal,
    looking at the centre; N_h = its edge points."""
    out = []
    for p in planes:
        T = camera_looking_along(p.centre + d_rec * p.normal, -p.normal)
        out.append(Hypothesis(T, "dplane", len(p.edges), p.centre.copy(), dplane=p.id))
    return out
