"""What is known of the scene, for the visibility of Eq. 1 (Filko §5.5) and for rejecting
candidate views: the support surface, the collider's patient surface and the fused model.

Filko's visibility is the frustum and the normal only ("cos phi below a certain threshold").
On a cavity with overhanging walls that counts wall points as seen from views whose line of
sight runs through the skin flap or the table, and the planner then sends the arm to the side
or under the table top. Here a (pose, point) pair that passes the frustum and normal test is
also ray cast, camera centre to point, against:

- the support surface: the plane of the table top (scene z = ``support_z_m``), as a 4 m
  square, in the base frame;
- the fused model: every recording so far as a range-image mesh (neighbouring pixels joined
  where their depths differ by less than ``join_m`` + ``join_rel`` z) at its aligned pose;
- the collider's patient surface (``SceneCollider.patient``, scene frame), when the rig has
  one (the simulated rig; on hardware only what was recorded).

A hit closer than ``end_tolerance_m`` before the point does not count: the point lies on
the fused model itself, and its aligned position is off the collider's surface by up to the
arm's pose error (a few mm, ``ArmErrorModel``). All rays of a batch go to Open3D in one
call (``RaycastingScene.test_occlusions``, C++, all cores).

Candidate views are rejected before scoring (``ViewGuard``): camera centre less than
``min_height_m`` above the support plane, or inside the body (the collider's up-ray test).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np


@dataclass
class OcclusionConfig:
    """Occlusion-aware visibility and candidate-view rejection (not in the paper)."""

    enabled: bool = True
    """Ray cast the frustum-and-normal visible pairs against what is known; False: Filko's
    visibility only."""
    reject_views: bool = True
    """Reject candidate views below the support surface or inside the body before scoring
    (``ViewGuard``); False: only the arm's reach decides."""
    support_z_m: float = 0.0
    """Height of the support (table top) in the scene frame (scenes: table top z = 0)."""
    min_height_m: float = 0.05
    """Candidate camera centres lower than this above the support plane are rejected."""
    end_tolerance_m: float = 0.006
    """Hits this close to the point are ignored (the point's own surface; about twice the
    simulated arm's pose error at the flange)."""
    mesh_stride_px: int = 3
    """Pixel stride of the range-image meshes of the recordings."""
    join_m: float = 0.004
    join_rel: float = 0.01
    """Neighbouring pixels are joined when their depths differ by less than join_m +
    join_rel * z (no triangles across depth jumps: they would block views into a cavity)."""
    min_view_points: int = 500
    """A recording with fewer valid points in the volume of interest counts as empty: it is
    kept and recorded, but not aligned, classified or fused, and its pose is counted as
    visited."""


def range_image_mesh(depth_m: np.ndarray, K: np.ndarray, base_T_cam: np.ndarray,
                     stride: int = 3, join_m: float = 0.004, join_rel: float = 0.01
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Triangles over a depth image (base frame): pixels on a ``stride`` grid, each grid
    square split in two where all three corners are valid and their depths agree.

    Returns vertices (n, 3) float32, triangles (m, 3) uint32."""
    d = np.asarray(depth_m, float)[::stride, ::stride]
    h, w = d.shape
    if h < 2 or w < 2:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32)
    v, u = np.mgrid[0:h, 0:w]
    z = d
    x = (u * stride - K[0, 2]) * z / K[0, 0]
    y = (v * stride - K[1, 2]) * z / K[1, 1]
    P = np.stack((x, y, z), axis=-1).reshape(-1, 3)
    P = P @ np.asarray(base_T_cam)[:3, :3].T + np.asarray(base_T_cam)[:3, 3]
    idx = np.arange(h * w).reshape(h, w)
    a, b, c, e = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    zf = z.ravel()
    tris = []
    for t in (np.stack((a, c, b), -1), np.stack((b, c, e), -1)):
        t = t.reshape(-1, 3)
        zt = zf[t]
        ok = np.all(zt > 0, axis=1)
        ok &= (zt.max(axis=1) - zt.min(axis=1)) < join_m + join_rel * zt.max(axis=1)
        tris.append(t[ok])
    T = np.concatenate(tris)
    return P.astype(np.float32), T.astype(np.uint32)


class KnownScene:
    """Ray-cast occlusion against the support plane, the fused model and the collider.

    Parameters
    ----------
    base_T_scene : (4, 4) float
    collider : ``surfcli.robot.collision.SceneCollider`` or None (scene frame)
    config : OcclusionConfig
    """

    def __init__(self, base_T_scene: np.ndarray, collider=None,
                 config: OcclusionConfig | None = None):
        self.cfg = config or OcclusionConfig()
        self.base_T_scene = np.asarray(base_T_scene, float)
        self.scene_T_base = np.linalg.inv(self.base_T_scene)
        self.patient = getattr(collider, "patient", None)
        self._meshes: list[tuple[np.ndarray, np.ndarray]] = []
        self._rc = None

    def support_quad(self) -> tuple[np.ndarray, np.ndarray]:
        z = self.cfg.support_z_m
        q = np.array([[-2, -2, z], [2, -2, z], [2, 2, z], [-2, 2, z]], float)
        q = q @ self.base_T_scene[:3, :3].T + self.base_T_scene[:3, 3]
        return q.astype(np.float32), np.array([[0, 1, 2], [0, 2, 3]], np.uint32)

    def set_recordings(self, frames_and_poses) -> None:
        """The fused model: (frame, base_T_cam) of each recording (rebuilds the scene)."""
        c = self.cfg
        self._meshes = [range_image_mesh(f.depth_m, f.K, T, c.mesh_stride_px, c.join_m,
                                         c.join_rel) for f, T in frames_and_poses]
        self._rc = None

    def add_meshes(self, meshes) -> None:
        """More occluders: (vertices (n, 3), triangles (m, 3)) pairs in the base frame, kept
        until the next ``set_recordings``."""
        self._meshes = self._meshes + [(np.asarray(v, np.float32), np.asarray(t, np.uint32))
                                       for v, t in meshes]
        self._rc = None

    def _scene(self):
        import open3d as o3d

        if self._rc is None:
            rc = o3d.t.geometry.RaycastingScene()
            for v, t in [self.support_quad(), *self._meshes]:
                if len(t):
                    rc.add_triangles(o3d.core.Tensor(np.ascontiguousarray(v)),
                                     o3d.core.Tensor(np.ascontiguousarray(t)))
            self._rc = rc
        return self._rc

    def occluded(self, origins: np.ndarray, points: np.ndarray,
                 end_tolerance_m: float | None = None) -> np.ndarray:
        """(k,) bool: something known lies on the segment origin -> point (base frame),
        farther than ``end_tolerance_m`` (default: the config's) from the point."""
        import open3d as o3d

        o = np.asarray(origins, float).reshape(-1, 3)
        p = np.asarray(points, float).reshape(-1, 3)
        if len(p) == 0:
            return np.zeros(0, bool)
        d = p - o
        L = np.linalg.norm(d, axis=1)
        tol = self.cfg.end_tolerance_m if end_tolerance_m is None else float(end_tolerance_m)
        tfar = np.clip(1.0 - tol / np.maximum(L, 1e-9), 0.0, 1.0)
        rays = o3d.core.Tensor(np.column_stack((o, d)).astype(np.float32))
        # test_occlusions takes one scalar tfar for all rays: compare the first hit instead
        hit = self._scene().cast_rays(rays)["t_hit"].numpy() < tfar
        if self.patient is not None:
            S = self.scene_T_base
            os_ = o @ S[:3, :3].T + S[:3, 3]
            ds = d @ S[:3, :3].T
            r2 = o3d.core.Tensor(np.column_stack((os_, ds)).astype(np.float32))
            hit |= self.patient.scene.cast_rays(r2)["t_hit"].numpy() < tfar
        return hit

    def filter_visible(self, base_T_cam: np.ndarray, points: np.ndarray,
                       vis: np.ndarray, end_tolerance_m: float | None = None) -> np.ndarray:
        """``vis`` (h, n) with the occluded pairs cleared."""
        if not self.cfg.enabled or not vis.any():
            return vis
        i, j = np.nonzero(vis)
        T = np.asarray(base_T_cam).reshape(-1, 4, 4)
        occ = self.occluded(T[i, :3, 3], np.asarray(points)[j], end_tolerance_m)
        out = vis.copy()
        out[i[occ], j[occ]] = False
        return out


class ViewGuard:
    """Rejects candidate camera poses below the support surface or inside the body, and
    counts why (``counts``, reset by the loop each cycle)."""

    def __init__(self, known: KnownScene):
        self.known = known
        self.counts: Counter = Counter()

    def check(self, base_T_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(ok (h,) bool, reason (h,) str) for camera poses (h, 4, 4) in the base frame."""
        T = np.asarray(base_T_cam, float).reshape(-1, 4, 4)
        S = self.known.scene_T_base
        c = T[:, :3, 3] @ S[:3, :3].T + S[:3, 3]
        cfg = self.known.cfg
        reason = np.full(len(T), "", object)
        if not cfg.reject_views:
            return np.ones(len(T), bool), reason
        low = c[:, 2] < cfg.support_z_m + cfg.min_height_m
        reason[low] = "below the support surface"
        p = self.known.patient
        if p is not None and (~low).any():
            idx = np.flatnonzero(~low)
            inside = p.inside_from_above(c[idx])
            reason[idx[inside]] = "inside the body"
        ok = reason == ""
        for r, n in zip(*np.unique(reason[~ok], return_counts=True)):
            self.counts[str(r)] += int(n)
        return ok, reason

    def wrap(self, reach):
        """A ``planner.Reach`` whose check rejects guarded poses first."""
        from surfcli.nbv.planner import Reach

        def check(T):
            ok, why = self.check(T)
            out_ok = np.zeros(len(ok), bool)
            out_why = why.astype(object)
            if ok.any():
                r_ok, r_why = reach.check(np.asarray(T).reshape(-1, 4, 4)[ok])
                out_ok[ok] = r_ok
                out_why[np.flatnonzero(ok)] = r_why
            return out_ok, out_why

        return Reach(check)
