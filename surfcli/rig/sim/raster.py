"""First hits of a pinhole camera's rays by projecting the triangles (compiled with numba).

A sensor's primary rays all leave one point through a pixel grid, so the triangle a ray
hits first is the nearest triangle whose image covers its pixel. Each triangle is projected
to the image; edge functions over its bounding box find the pixel centres inside it (with
10^-6 px of slack, so a ray through a shared edge finds a triangle), and 1/z, affine in the
image, keeps the nearest. On one core that takes a few milliseconds for an 848x480 frame of a
100k-triangle scene, where Open3D's Embree cast takes 35-50 ms (``bench/bench_sensors.py``).
The winner's depth, barycentrics and normal are then computed from the pixel's own ray
(Möller & Trumbore, "Fast, minimum storage ray-triangle intersection", 1997, in float64 on
the very float32 ray directions the Embree cast would get). ``tests/test_sensors.py``
compares both on phantoms and tilted views: the same triangles except for rays through a
shared edge (either triangle is a correct answer), depths within Embree's float32 rounding.

Triangles with a vertex behind the camera (or within 1 mm of its plane) project to no
bounded image; every pixel's ray is tested against them (rare: a large table seen at a
slant). Back faces of closed, consistently wound meshes are skipped while the camera is
outside the mesh's bounding box: from outside, a ray meets a front face first. The output
mimics ``RaycastingScene.cast_rays``: ``t_hit`` (inf on a miss), ``geometry_ids`` and
``primitive_ids`` (uint32, ``2**32 - 1`` on a miss), ``primitive_uvs`` and unit
``primitive_normals`` (zeros on a miss), Embree's geometric normal orientation included.
"""

from __future__ import annotations

import numpy as np

from surfcli.rig.sim.kernels import HAVE_NUMBA, njit

_JIT = dict(cache=True, nogil=True, error_model="numpy")

#: Pixels of margin around a triangle's projected bounding box, so that the pixels on its
#: edges are visited; the edge functions decide which are inside.
MARGIN_PX = 0.05

#: Triangles with a vertex nearer the camera plane than this (metres) are not projected
#: but tested ray by ray (their image is huge or unbounded).
_Z_PROJECT = 1e-3

#: A pixel centre this close outside a triangle's projected edge (pixels) still counts as
#: inside, so that a ray through a shared edge finds one of the two triangles.
EDGE_EPS_PX = 1e-6


@njit(**_JIT)
def _test_pixel(p, rays, nx, ny, nz, ax, ay, az, qx, qy, qz, tnum, f, best_iz, best_f):
    dx = np.float64(rays[p, 3])
    dy = np.float64(rays[p, 4])
    dz = np.float64(rays[p, 5])
    # Möller-Trumbore with the per-triangle terms hoisted: det = e1 . (d x e2) = -d . n,
    # u = s . (d x e2) / det = d . (e2 x s) / det, v = d . (s x e1) / det, t = e2 . q / det.
    # Written without branches (the pixels of a small triangle defeat branch prediction);
    # a zero det gives inf/nan, which every comparison below rejects.
    inv = -1.0 / (dx * nx + dy * ny + dz * nz)
    u = (dx * ax + dy * ay + dz * az) * inv
    v = (dx * qx + dy * qy + dz * qz) * inv
    iz = 1.0 / (tnum * inv)
    bi = best_iz[p]
    ok = (u >= 0.0) & (v >= 0.0) & (u + v <= 1.0) & (iz > bi)
    best_iz[p] = iz if ok else bi
    best_f[p] = f if ok else best_f[p]


@njit(**_JIT)
def first_hits(V, F, R, tc, fx, fy, cx, cy, w, h, rays, margin, eps, E, cull):
    """Nearest triangle and hit distance per pixel.

    Parameters
    ----------
    V : (nv, 3) float64 vertices, scene frame. F : (nf, 3) int64 vertex indices.
    R, tc : (3, 3), (3,) float64, scene to camera (``cam_T_scene``).
    fx, fy, cx, cy : float, the pinhole intrinsics (OpenCV: pixel centres at integers).
    w, h : image size. rays : (h * w, 6) float32, the pixels' rays in the scene frame,
    row-major, one shared origin. margin : pixels added around each projected triangle.
    eps : pixels outside an edge that still count as inside. E : (nf, 12) float64, the
    ``triangle_frames`` rows (``v0``, ``e1``, ``e2``, the normal ``e1 x e2``). cull :
    (nf,) float64, +1 / -1 for a triangle of a closed mesh whose outside its normal faces
    / does not face, 0 for one that must not be culled; back faces (those whose outside
    faces away from the camera) are skipped: a ray from outside a closed mesh meets one of
    its front faces before any of its back faces.

    Returns ``best_iz`` (h * w,) float64, 1 / depth of the nearest hit (0 on a miss), and
    ``best_f`` (h * w,) int64, its triangle (-1 on a miss).
    """
    n = h * w
    best_iz = np.zeros(n)  # 1 / depth of the nearest hit so far; 0: none
    best_f = np.full(n, -1, np.int64)
    nv = V.shape[0]
    U = np.empty(nv)
    W = np.empty(nv)
    Z = np.empty(nv)
    IZ = np.empty(nv)
    for k in range(nv):
        x = R[0, 0] * V[k, 0] + R[0, 1] * V[k, 1] + R[0, 2] * V[k, 2] + tc[0]
        y = R[1, 0] * V[k, 0] + R[1, 1] * V[k, 1] + R[1, 2] * V[k, 2] + tc[1]
        z = R[2, 0] * V[k, 0] + R[2, 1] * V[k, 1] + R[2, 2] * V[k, 2] + tc[2]
        Z[k] = z
        if z > 0.0:
            iz = 1.0 / z
            IZ[k] = iz
            U[k] = fx * x * iz + cx
            W[k] = fy * y * iz + cy
        else:
            IZ[k] = 0.0
            U[k] = 0.0
            W[k] = 0.0
    ox = np.float64(rays[0, 0])
    oy = np.float64(rays[0, 1])
    oz = np.float64(rays[0, 2])
    for f in range(F.shape[0]):
        a, b, c = F[f, 0], F[f, 1], F[f, 2]
        za, zb, zc = Z[a], Z[b], Z[c]
        if za <= 0.0 and zb <= 0.0 and zc <= 0.0:
            continue  # wholly behind the camera
        k = cull[f]
        if k != 0.0:
            # Outward normal . (v0 - camera) > 0: the camera sees the triangle's inside.
            # The tolerance keeps triangles seen edge-on (silhouettes) whatever the rounding.
            gx, gy, gz = E[f, 0] - ox, E[f, 1] - oy, E[f, 2] - oz
            nx, ny, nz = E[f, 9], E[f, 10], E[f, 11]
            dot = k * (nx * gx + ny * gy + nz * gz)
            if dot > 1e-9 * np.sqrt((nx * nx + ny * ny + nz * nz)
                                    * (gx * gx + gy * gy + gz * gz)):
                continue
        if za > _Z_PROJECT and zb > _Z_PROJECT and zc > _Z_PROJECT:
            ua, ub, uc = U[a], U[b], U[c]
            va, vb, vc = W[a], W[b], W[c]
            r0 = max(0.0, np.ceil(min(va, vb, vc) - margin))
            r1 = min(h - 1.0, np.floor(max(va, vb, vc) + margin))
            c0 = max(0.0, np.ceil(min(ua, ub, uc) - margin))
            c1 = min(w - 1.0, np.floor(max(ua, ub, uc) + margin))
            if r0 > r1 or c0 > c1:
                continue
            # Edge functions e_k(x, y) = A_k x + B_k y + C_k, positive inside (the signs are
            # flipped for a triangle wound the other way in the image). The inside test
            # admits ``eps`` px outside, measured with |A| + |B| >= the edge's true scale,
            # so a ray through a shared edge finds a triangle; the depth test decides which.
            A0, B0 = vb - vc, uc - ub
            A1, B1 = vc - va, ua - uc
            A2, B2 = va - vb, ub - ua
            C0 = -(A0 * ub + B0 * vb)
            C1 = -(A1 * uc + B1 * vc)
            C2 = -(A2 * ua + B2 * va)
            area = A0 * ua + B0 * va + C0
            if area == 0.0:
                continue  # seen edge-on
            if area < 0.0:
                A0, B0, C0, A1, B1, C1 = -A0, -B0, -C0, -A1, -B1, -C1
                A2, B2, C2 = -A2, -B2, -C2
            t0 = -eps * (abs(A0) + abs(B0))
            t1 = -eps * (abs(A1) + abs(B1))
            t2 = -eps * (abs(A2) + abs(B2))
            # 1/z is affine in the image: the barycentric blend of the vertices' 1/z.
            inv_area = 1.0 / abs(area)
            ia, ib, ic = IZ[a] * inv_area, IZ[b] * inv_area, IZ[c] * inv_area
            P = A0 * ia + A1 * ib + A2 * ic
            Q = B0 * ia + B1 * ib + B2 * ic
            S = C0 * ia + C1 * ib + C2 * ic
            for i in range(int(r0), int(r1) + 1):
                y = np.float64(i)
                base = i * w
                for j in range(int(c0), int(c1) + 1):
                    x = np.float64(j)
                    e0 = A0 * x + B0 * y + C0
                    e1 = A1 * x + B1 * y + C1
                    e2 = A2 * x + B2 * y + C2
                    iz = P * x + Q * y + S
                    q = base + j
                    bi = best_iz[q]
                    ok = (e0 >= t0) & (e1 >= t1) & (e2 >= t2) & (iz > bi)
                    best_iz[q] = iz if ok else bi
                    best_f[q] = f if ok else best_f[q]
        else:
            # A vertex behind the camera (or within a millimetre of its plane): the image is
            # unbounded (or too large for the edge functions' precision), so every pixel's
            # ray is tested against the triangle itself.
            e1x, e1y, e1z = E[f, 3], E[f, 4], E[f, 5]
            e2x, e2y, e2z = E[f, 6], E[f, 7], E[f, 8]
            nx, ny, nz = E[f, 9], E[f, 10], E[f, 11]
            sx, sy, sz = ox - E[f, 0], oy - E[f, 1], oz - E[f, 2]
            ax, ay, az = e2y * sz - e2z * sy, e2z * sx - e2x * sz, e2x * sy - e2y * sx
            qx, qy, qz = sy * e1z - sz * e1y, sz * e1x - sx * e1z, sx * e1y - sy * e1x
            tnum = e2x * qx + e2y * qy + e2z * qz
            for p in range(n):
                _test_pixel(p, rays, nx, ny, nz, ax, ay, az, qx, qy, qz, tnum, f,
                            best_iz, best_f)
    return best_iz, best_f


@njit(**_JIT)
def triangle_frames(V, F):
    """(nf, 12) float64 per triangle: ``v0``, ``e1 = v1 - v0``, ``e2 = v2 - v0``, ``e1 x e2``;
    and (nf, 3)
    float32 unit geometric normals with Embree's orientation, ``e1 x e2`` (what Open3D's
    ``primitive_normals`` returns; zeros for a degenerate triangle)."""
    nf = F.shape[0]
    E = np.empty((nf, 12))
    N = np.zeros((nf, 3), np.float32)
    for f in range(nf):
        a, b, c = F[f, 0], F[f, 1], F[f, 2]
        for k in range(3):
            E[f, k] = V[a, k]
            E[f, 3 + k] = V[b, k] - V[a, k]
            E[f, 6 + k] = V[c, k] - V[a, k]
        e1x, e1y, e1z = E[f, 3], E[f, 4], E[f, 5]
        e2x, e2y, e2z = E[f, 6], E[f, 7], E[f, 8]
        nx, ny, nz = e1y * e2z - e1z * e2y, e1z * e2x - e1x * e2z, e1x * e2y - e1y * e2x
        E[f, 9] = nx
        E[f, 10] = ny
        E[f, 11] = nz
        ln = np.sqrt(nx * nx + ny * ny + nz * nz)
        if ln > 0.0:
            N[f, 0] = np.float32(nx / ln)
            N[f, 1] = np.float32(ny / ln)
            N[f, 2] = np.float32(nz / ln)
    return E, N


@njit(**_JIT)
def hit_attributes(E, N, rays, best_f, tri_gid, tri_prim):
    """``cast_rays``-style outputs from ``first_hits``' triangles: float32 ``t`` (the ray's
    intersection with the triangle's plane, float64 then rounded), uint32 geometry and
    primitive ids, float32 ``uv`` (n, 2) and unit normals (n, 3); misses as Open3D gives
    them (inf, ``2**32 - 1``, zeros)."""
    n = best_f.shape[0]
    t = np.empty(n, np.float32)
    gid = np.empty(n, np.uint32)
    prim = np.empty(n, np.uint32)
    uv = np.empty((n, 2), np.float32)
    nrm = np.empty((n, 3), np.float32)
    zero = np.float32(0.0)
    for p in range(n):
        f = best_f[p]
        if f < 0:
            t[p] = np.inf
            gid[p] = 0xFFFFFFFF
            prim[p] = 0xFFFFFFFF
            uv[p, 0] = zero
            uv[p, 1] = zero
            nrm[p, 0] = zero
            nrm[p, 1] = zero
            nrm[p, 2] = zero
            continue
        e1x, e1y, e1z = E[f, 3], E[f, 4], E[f, 5]
        e2x, e2y, e2z = E[f, 6], E[f, 7], E[f, 8]
        sx = np.float64(rays[p, 0]) - E[f, 0]
        sy = np.float64(rays[p, 1]) - E[f, 1]
        sz = np.float64(rays[p, 2]) - E[f, 2]
        dx, dy, dz = np.float64(rays[p, 3]), np.float64(rays[p, 4]), np.float64(rays[p, 5])
        # Möller-Trumbore: p = d x e2, q = s x e1; det = e1 . p; u = s . p, v = d . q,
        # t = e2 . q, each over det.
        px, py, pz = dy * e2z - dz * e2y, dz * e2x - dx * e2z, dx * e2y - dy * e2x
        qx, qy, qz = sy * e1z - sz * e1y, sz * e1x - sx * e1z, sx * e1y - sy * e1x
        inv = 1.0 / (e1x * px + e1y * py + e1z * pz)
        t[p] = np.float32((e2x * qx + e2y * qy + e2z * qz) * inv)
        uv[p, 0] = np.float32((sx * px + sy * py + sz * pz) * inv)
        uv[p, 1] = np.float32((dx * qx + dy * qy + dz * qz) * inv)
        gid[p] = tri_gid[f]
        prim[p] = tri_prim[f]
        nrm[p, 0] = N[f, 0]
        nrm[p, 1] = N[f, 1]
        nrm[p, 2] = N[f, 2]
    return t, gid, prim, uv, nrm


def _closed_orientation(F: np.ndarray, V: np.ndarray) -> float:
    """+1 if the mesh is closed and consistently wound with ``e1 x e2`` pointing out, -1 if
    pointing in, 0 if it is not closed (some edge not shared by exactly two triangles in
    opposite directions) or encloses no volume."""
    if len(F) < 4:
        return 0.0
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]).astype(np.int64)
    n = int(E.max()) + 1
    fwd = np.sort(E[:, 0] * n + E[:, 1])
    rev = np.sort(E[:, 1] * n + E[:, 0])
    if np.any(fwd[1:] == fwd[:-1]) or not np.array_equal(fwd, rev):
        return 0.0  # a directed edge twice, or one without its opposite
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    vol = float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum()) / 6.0
    scale = float(np.ptp(V, axis=0).max()) ** 3
    if abs(vol) <= 1e-9 * scale:
        return 0.0
    return 1.0 if vol > 0 else -1.0


class PinholeRaster:
    """The triangles of a scene, ready to give a pinhole camera's first hits.

    Parameters
    ----------
    vertices : list of (nv_i, 3) arrays, one per mesh (scene frame, metres).
    triangles : list of (nf_i, 3) int arrays, one per mesh.
    geometry_ids : the Embree geometry id of each mesh (what ``cast_rays`` would report).
    """

    available = HAVE_NUMBA

    def __init__(self, vertices, triangles, geometry_ids):
        offs = np.concatenate(([0], np.cumsum([len(v) for v in vertices])))[:-1]
        self.V = np.ascontiguousarray(np.concatenate(vertices), dtype=np.float64)
        self.F = np.ascontiguousarray(np.concatenate(
            [np.asarray(t, np.int64) + o for t, o in zip(triangles, offs)]), dtype=np.int64)
        self.tri_gid = np.concatenate([np.full(len(t), g, np.uint32)
                                       for t, g in zip(triangles, geometry_ids)])
        self.tri_prim = np.concatenate([np.arange(len(t), dtype=np.uint32) for t in triangles])
        self.E, self.N = triangle_frames(self.V, self.F)
        # Back faces of a closed, consistently wound mesh can never be a first hit from a
        # camera outside it. Outside is checked per frame against the mesh's bounding box.
        orient = [_closed_orientation(np.asarray(t), np.asarray(v, np.float64))
                  for v, t in zip(vertices, triangles)]
        self._cull = np.concatenate([np.full(len(t), o) for t, o in zip(triangles, orient)])
        self._closed = [(i, np.min(v, axis=0), np.max(v, axis=0))
                        for i, (v, o) in enumerate(zip(vertices, orient)) if o]
        self._tri_range = np.concatenate(([0], np.cumsum([len(t) for t in triangles])))

    def cast(self, rays: np.ndarray, K: np.ndarray, cam_T_scene: np.ndarray, width: int,
             height: int) -> dict[str, np.ndarray]:
        """``RaycastingScene.cast_rays``' dictionary for the pixel rays ``rays`` of a pinhole
        camera with intrinsics ``K`` (OpenCV, pixel centres at integers) at ``cam_T_scene``.

        ``rays`` must be the camera's rays, one shared origin, row-major pixels (as
        ``TriangulationSensor._rays`` builds them)."""
        T = np.asarray(cam_T_scene, dtype=np.float64)
        rays = np.ascontiguousarray(rays, dtype=np.float32)
        if rays.shape != (width * height, 6):
            raise ValueError(f"rays must be ({width * height}, 6) for a {width}x{height} image")
        eye = -T[:3, :3].T @ T[:3, 3]
        inside = [i for i, lo, hi in self._closed if np.all((eye >= lo) & (eye <= hi))]
        cull = self._cull
        if inside:  # the camera may be inside these closed meshes: cull none of theirs
            cull = cull.copy()
            for i in inside:
                cull[self._tri_range[i]:self._tri_range[i + 1]] = 0.0
        _, best_f = first_hits(self.V, self.F, np.ascontiguousarray(T[:3, :3]),
                                    np.ascontiguousarray(T[:3, 3]), float(K[0, 0]),
                                    float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                                    int(width), int(height), rays, MARGIN_PX, EDGE_EPS_PX, self.E, cull)
        t, gid, prim, uv, nrm = hit_attributes(self.E, self.N, rays, best_f,
                                               self.tri_gid, self.tri_prim)
        return {"t_hit": t, "geometry_ids": gid, "primitive_ids": prim,
                "primitive_uvs": uv, "primitive_normals": nrm}
