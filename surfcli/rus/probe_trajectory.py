"""Probe poses along the RoI boundary, interpolated by SLERP (RUS §III-H, ref. [4]).

"We then find 7 points along the boundary of the RoI on the left leg using the principal
axis and use these points to define poses of the US trajectory ... hybrid force position
controller + SLERP ... The required surface normals ... are calculated by applying [25]
(Rusu: PCA of the neighbourhood) to the optimized reconstruction."

Choices where the paper is silent: the boundary is the RoI's outer edge on the leg (toward the
leg's crest) at stations evenly spaced along the principal axis: the mean of the RoI points of
the station's slab whose lateral offset is in the top ``boundary_quantile``. The contact point
is that point projected onto the PCA plane of the reconstruction within ``normal_radius_m``;
the normal is the plane's, turned up (away from the body: a surface seen by a camera above the
patient faces up). Pose: z = -normal (into the skin), x = direction of travel (projected into
the tangent plane), y = z x x.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation, Slerp

from surfcli import cores
from surfcli.errors import NoAnswerError
from surfcli.geometry.curvature import least_axes


def pca_normals(cloud_points: np.ndarray, query: np.ndarray, radius_m: float,
                up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """PCA normal (Rusu 2009) and the neighbourhood's foot point at each query point.

    Returns ``(foot (m, 3), normal (m, 3))``; normals turned to ``up``."""
    tree = cKDTree(cloud_points)
    nbrs = tree.query_ball_point(query, r=radius_m, workers=cores.scipy_workers())
    feet, normals = np.empty((len(query), 3)), np.empty((len(query), 3))
    for i, nb in enumerate(nbrs):  # a handful of key points, not the cloud
        if len(nb) < 10:
            raise NoAnswerError(f"too few reconstruction points ({len(nb)}) within "
                                f"{radius_m * 1000:g} mm of trajectory point {i} for a normal")
        P = cloud_points[nb]
        c = P.mean(axis=0)
        _, vec = np.linalg.eigh((P - c).T @ (P - c))
        n = vec[:, 0]
        n = n if n @ up >= 0 else -n
        feet[i] = query[i] - ((query[i] - c) @ n) * n
        normals[i] = n
    return feet, normals


def boundary_points(uvw_lat: np.ndarray, roi_mask: np.ndarray, u_start: float, u_stop: float,
                    n_points: int, slab_m: float, quantile: float,
                    allow_missing: bool = False) -> np.ndarray:
    """Indices-free key points (n_points, 3) in body coordinates (u, lat, w): the outer
    boundary of the RoI at evenly spaced stations along u. ``allow_missing``: a station
    without RoI points gets NaN offsets instead of raising."""
    P = uvw_lat[roi_mask]
    stations = np.linspace(u_start + slab_m / 2, u_stop - slab_m / 2, n_points)
    out = np.empty((n_points, 3))
    for i, s in enumerate(stations):  # seven stations
        sel = P[np.abs(P[:, 0] - s) <= slab_m / 2]
        if len(sel) < 3:
            if allow_missing:
                out[i] = (s, np.nan, np.nan)
                continue
            raise NoAnswerError(f"the RoI has no boundary at station {i} (u = {s:.3f} m): "
                                f"{len(sel)} RoI points in its slab")
        q = np.quantile(sel[:, 1], quantile)
        out[i] = sel[sel[:, 1] >= q].mean(axis=0)
        out[i, 0] = s
    return out


def frames_from_normals(positions: np.ndarray, normals: np.ndarray,
                        direction: np.ndarray | None = None) -> np.ndarray:
    """(n, 3, 3) rotations: z = -normal, x = travel direction in the tangent plane (or the
    fixed ``direction``, e.g. along the leg for passes travelled both ways)."""
    z = -normals / np.linalg.norm(normals, axis=1, keepdims=True)
    travel = (np.gradient(positions, axis=0) if direction is None
              else np.tile(np.asarray(direction, float), (len(positions), 1)))
    x = travel - np.sum(travel * z, axis=1, keepdims=True) * z
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=2)


def interpolate_poses(positions: np.ndarray, rotations: np.ndarray, step_m: float
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Poses every ``step_m`` of path length: positions linear, orientations by SLERP.

    Returns ``(poses (m, 4, 4), s (m,) path length at each pose)``; the key poses are kept."""
    seg = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    s_key = np.concatenate([[0.0], np.cumsum(seg)])
    n_each = np.maximum(1, np.ceil(seg / step_m).astype(int))
    s = np.concatenate([s_key[i] + np.arange(k) * seg[i] / k for i, k in enumerate(n_each)]
                       + [[s_key[-1]]])
    pos = np.stack([np.interp(s, s_key, positions[:, j]) for j in range(3)], axis=1)
    rot = Slerp(s_key, Rotation.from_matrix(rotations))(s).as_matrix()
    T = np.tile(np.eye(4), (len(s), 1, 1))
    T[:, :3, :3] = rot
    T[:, :3, 3] = pos
    return T, s


def batch_pca_normals(cloud_points: np.ndarray, query: np.ndarray, k: int,
                      up: np.ndarray) -> np.ndarray:
    """PCA normals (m, 3) of the ``k`` nearest reconstruction points of each query point
    (Rusu 2009, one batched KD-tree query and one batched eigen-solve), turned to ``up``."""
    tree = cKDTree(cloud_points)
    _, nb = tree.query(query, k=min(k, len(cloud_points)), workers=cores.scipy_workers())
    n = least_axes(cloud_points[nb])
    return np.where((n @ up)[:, None] >= 0, n, -n)


def medial_face_points(uvw_lat: np.ndarray, cloud_points: np.ndarray, leg_mask: np.ndarray,
                       boundary: np.ndarray, body_axes: np.ndarray, tilt_deg: float,
                       slab_m: float, normal_k: int, bin_m: float = 0.005,
                       max_lat_m: float = 0.15) -> np.ndarray:
    """Key points (s, 3) in body coordinates (u, lat, w) on the anteromedial face of the
    chosen thigh, one per station of ``boundary`` (the RoI boundary points, (s, 3) body
    coordinates).

    Across a station's slab the outward normal's tilt toward the split (from the vertical)
    rises from the crease, peaks on the thigh's medial flank and falls to 0 at the thigh's
    crest. The key point is where, lateral of that peak and of the RoI boundary, the tilt
    has fallen to ``tilt_deg`` (linear interpolation between ``bin_m`` bins of the median
    tilt).

    Parameters
    ----------
    uvw_lat : (n, 3) float
        Subject points in body coordinates (u, lateral offset from the split > 0 on the
        chosen leg, up).
    cloud_points : (n, 3) float
        The same points in the cloud frame (for the normals).
    leg_mask : (n,) bool
        Points of the chosen leg (lateral offset > 0, distal of the bifurcation).
    body_axes : (3, 3) float
        Rows: cloud-frame directions of u, +lat (the chosen leg's lateral), w.
    """
    near = np.abs(uvw_lat[:, 0][:, None] - boundary[:, 0][None]) <= slab_m / 2  # (n, s)
    near &= (leg_mask & (uvw_lat[:, 1] <= max_lat_m))[:, None]
    sel = np.flatnonzero(near.any(axis=1))
    if len(sel) == 0:
        raise NoAnswerError("the chosen leg has no points at the RoI's stations")
    near = near[sel]
    n = batch_pca_normals(cloud_points, cloud_points[sel], normal_k, body_axes[2])
    tilt = np.degrees(np.arctan2(-(n @ body_axes[1]), n @ body_axes[2]))
    lat, w = uvw_lat[sel, 1], uvw_lat[sel, 2]
    nb = int(np.ceil(max_lat_m / bin_m)) + 1
    ib = np.clip(np.floor(lat / bin_m).astype(np.int64), 0, nb - 1)
    centres = (np.arange(nb) + 0.5) * bin_m
    found = np.full(len(boundary), np.nan)
    for i in range(len(boundary)):  # seven stations
        m = near[:, i]
        cnt = np.bincount(ib[m], minlength=nb)
        med = np.full(nb, np.nan)
        order = np.lexsort((tilt[m], ib[m]))  # per-bin medians of the sorted tilts
        t_sorted, b_sorted = tilt[m][order], ib[m][order]
        first = np.searchsorted(b_sorted, np.arange(nb))
        full = cnt >= 3
        med[full] = t_sorted[first[full] + cnt[full] // 2]
        if not full.any():
            continue
        j_peak = int(np.nanargmax(np.where(full, med, -np.inf)))
        j_lo = j_peak
        cand = [j for j in range(j_lo + 1, nb) if full[j] and med[j] <= tilt_deg]
        if med[j_peak] < tilt_deg or not cand:
            continue
        j = cand[0]
        prev = [jj for jj in range(j_lo, j) if full[jj]]
        k = prev[-1] if prev else j
        if k != j and med[k] != med[j]:
            f = np.clip((med[k] - tilt_deg) / (med[k] - med[j]), 0.0, 1.0)
            found[i] = centres[k] + f * (centres[j] - centres[k])
        else:
            found[i] = centres[j]
    ok = np.isfinite(found)
    if ok.sum() < max(2, (len(boundary) + 1) // 2):
        bad = ", ".join(f"{boundary[i, 0]:.3f}" for i in np.flatnonzero(~ok))
        raise NoAnswerError(
            f"no anteromedial thigh face at {int((~ok).sum())} of {len(boundary)} stations "
            f"(u = {bad} m): the skin normal never tilts back to {tilt_deg:g} deg lateral of "
            "the split", hint="is the chosen thigh reconstructed up to its crest?")
    # the vessels run smoothly down the thigh: a robust line lat(u) through the stations
    # found (least squares, again without > 1 cm outliers) gives every station's offset
    A = np.stack([np.ones(ok.sum()), boundary[ok, 0]], axis=1)
    coef = np.linalg.lstsq(A, found[ok], rcond=None)[0]
    inl = np.abs(A @ coef - found[ok]) <= 0.01
    if inl.sum() >= 2:
        coef = np.linalg.lstsq(A[inl], found[ok][inl], rcond=None)[0]
    out = np.empty((len(boundary), 3))
    out[:, 0] = boundary[:, 0]
    out[:, 1] = coef[0] + coef[1] * boundary[:, 0]
    for i in range(len(boundary)):
        m = np.flatnonzero(near[:, i])
        dl = np.abs(lat[m] - out[i, 1])
        if len(m) < 3 or np.sort(dl)[2] > 0.01:
            raise NoAnswerError(f"no reconstruction at the medial thigh point of station {i} "
                                f"(u = {boundary[i, 0]:.3f} m)")
        band = m[dl <= max(bin_m, np.sort(dl)[min(9, len(m) - 1)])]
        out[i, 2] = np.median(w[band])
    return out
