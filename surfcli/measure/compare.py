"""Two visits of one wound: the second registered to the first on the periwound skin (the
wound itself changes between visits, the skin around it does not), every measure's change
with its uncertainty, and the bed's signed difference.

Registration: point-to-plane ICP (Open3D) of the second visit's skin (points 5-60 mm outside
its rim, wound points excluded) onto the first's, started from the two rims' frames
(centroid and skin normal matched) at 12 turns about the normal (a rigid motion between
visits can turn the patient); the start with the lowest RMS residual among those that
overlap wins. The measures themselves are intrinsic (lengths, areas, volumes do not change
under a rigid motion), so their changes do not depend on the registration; the
registration places the difference map and is reported with its checks.
"""

from __future__ import annotations

import numpy as np

from surfcli import cores


def skin_and_bed(points: np.ndarray, rim: np.ndarray, frame: dict, inner: float, outer: float):
    """Masks (n,) of the periwound skin (inner..outer outside the rim, in the plane) and
    the bed (inside the rim)."""
    from matplotlib.path import Path as MplPath
    from scipy.spatial import cKDTree

    o, e1, e2 = (np.asarray(frame[k], float) for k in ("origin", "e1", "e2"))
    uv = np.column_stack(((points - o) @ e1, (points - o) @ e2))
    ruv = np.column_stack(((rim - o) @ e1, (rim - o) @ e2))
    inside = MplPath(ruv).contains_points(uv)
    d, _ = cKDTree(ruv).query(uv, distance_upper_bound=outer + 1e-3, workers=cores.scipy_workers())
    return (~inside) & (d >= inner) & (d <= outer), inside


def register_skin(src: np.ndarray, dst: np.ndarray, src_frame: dict, dst_frame: dict,
                  max_dist: float = 0.004, starts: int = 12) -> dict:
    """``dst_T_src`` (4, 4) aligning skin points ``src`` (n, 3) to ``dst`` (m, 3) by
    point-to-plane ICP from ``starts`` turns about the matched frames' normals."""
    import open3d as o3d

    def frame_T(f):
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2] = f["e1"], f["e2"], f["normal"]
        T[:3, 3] = f["origin"]
        return T

    A, B = frame_T(dst_frame), frame_T(src_frame)
    ps = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    pd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(dst))
    pd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.005, max_nn=30))
    best = None
    est = o3d.pipelines.registration.TransformationEstimationPointToPlane()
    crit = o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=30)
    for k in range(starts):
        a = 2 * np.pi * k / starts
        Rz = np.eye(4)
        Rz[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
        init = A @ Rz @ np.linalg.inv(B)
        r = o3d.pipelines.registration.registration_icp(ps, pd, 4 * max_dist, init, est, crit)
        r = o3d.pipelines.registration.registration_icp(ps, pd, max_dist, r.transformation,
                                                        est, crit)
        if r.fitness < 0.5:
            continue
        if best is None or r.inlier_rmse < best[1].inlier_rmse:
            best = (k, r)
    if best is None:
        return {"ok": False, "why": "no start overlapped half of the skin within "
                                    f"{max_dist * 1000:.0f} mm"}
    k, r = best
    T = np.asarray(r.transformation)
    ang = float(np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1))))
    return {"ok": True, "dst_T_src": T, "rmse_m": float(r.inlier_rmse),
            "fitness": float(r.fitness), "start_turn_deg": 360.0 * k / starts,
            "rotation_deg": ang, "translation_m": float(np.linalg.norm(T[:3, 3]))}
