"""Ray casting a scene: first hits with their surface attributes, and occlusion tests.

One ``open3d.t.geometry.RaycastingScene`` (Embree BVH) holds every mesh of a
:class:`~surfcli.rig.sim.scene.Scene`. A cast returns, per ray, the hit distance, the mesh
and triangle hit, the surface normal turned towards the ray origin, the vertex colour and
label interpolated at the hit, and the mesh's material. Transparent meshes
(``Material.transparency``) let a random share of rays through: those rays are cast again
from just beyond the hit, for a bounded number of layers.

Everything is vectorised over rays; the only Python loops are over transparent layers
and colour channels. Attributes other than the hit distance are computed when first read.
"""

from __future__ import annotations

import numpy as np

from surfcli.rig.sim import kernels, raster
from surfcli.rig.sim.scene import Scene

# Rays that pass a transparent surface restart this far (metres) beyond it, so the new cast
# does not hit the same triangle again (Embree's hits are float32: ~1e-7 relative).
_RESTART_OFFSET_M = 1e-5


class RayHits:
    """First hits of a batch of ``n`` rays.

    The attributes below the line are computed on first access (and cached), so a caller
    that needs only depths pays only for the cast.

    Attributes
    ----------
    t : (n,) float32
        Hit distance in units of the ray direction's length (metres for unit directions;
        depth along the optical axis for directions with camera z = 1); ``inf`` on a miss.
    mesh_index : (n,) int32
        Index into ``Scene.meshes``; -1 on a miss.
    triangle : (n,) int32
        Triangle index within the mesh; -1 on a miss.
    cos_incidence : (n,) float32
        Cosine of the angle between the ray and the surface normal (1 head-on, 0 grazing);
        0 on a miss.
    layers : (n,) int8
        Number of transparent surfaces the ray passed before this hit.
    ----
    normal : (n, 3) float32
        Unit face normal, turned to face the ray origin; 0 on a miss.
    color : (n, 3) float32
        sRGB vertex colour in 0..1, interpolated barycentrically; 0 on a miss. A view of
        ``color_planar`` (not C-contiguous).
    color_planar : (3, n) float32
        The same, one row per channel (fast to shade channel by channel).
    label : (n,) int32
        Label of the triangle's vertex with the largest barycentric weight (the nearest
        vertex); -1 on a miss or for meshes without labels.
    ir_albedo, transparency, specularity : (n,) float32
        Material of the mesh hit (``Material``); 0 on a miss.
    """

    def __init__(self, raycaster: "SceneRaycaster", t: np.ndarray, mesh_index: np.ndarray,
                 triangle: np.ndarray, uv: np.ndarray, raw_normal: np.ndarray,
                 ndotd: np.ndarray, cos_incidence: np.ndarray, layers: np.ndarray):
        self.t = t
        self.mesh_index = mesh_index
        self.triangle = triangle
        self.cos_incidence = cos_incidence
        self.layers = layers
        self._rc = raycaster
        self._uv = uv
        self._raw_normal = raw_normal
        self._ndotd = ndotd
        self._cache: dict[str, np.ndarray] = {}

    @property
    def uv(self) -> np.ndarray:
        """(n, 2) float32 Open3D barycentrics: hit = (1 - u - v) v0 + u v1 + v v2."""
        return self._uv

    @property
    def hit(self) -> np.ndarray:
        """(n,) bool: the ray hit something."""
        return self.mesh_index >= 0

    def __len__(self) -> int:
        return len(self.t)

    def _cached(self, key: str, make) -> np.ndarray:
        if key not in self._cache:
            self._cache[key] = make()
        return self._cache[key]

    @property
    def normal(self) -> np.ndarray:
        # Face normals follow the triangle winding; turn them towards the viewer so that
        # incidence angles and shading do not depend on how a mesh was wound. (Open3D
        # returns unit normals, and zeros on a miss.)
        return self._cached("normal", lambda: self._raw_normal * np.copysign(
            np.float32(1.0), -self._ndotd)[:, None])

    @property
    def color_planar(self) -> np.ndarray:
        return self._cached("color", lambda: self._rc._color_planar(self))

    @property
    def color(self) -> np.ndarray:
        return self.color_planar.T

    @property
    def label(self) -> np.ndarray:
        return self._cached("label", lambda: self._rc._label(self))

    @property
    def ir_albedo(self) -> np.ndarray:
        return self._cached("ir", lambda: np.take(self._rc._ir_albedo, self.mesh_index))

    @property
    def transparency(self) -> np.ndarray:
        return self._cached("tr", lambda: np.take(self._rc._transparency, self.mesh_index))

    @property
    def specularity(self) -> np.ndarray:
        return self._cached("sp", lambda: np.take(self._rc._specularity, self.mesh_index))

    def _barycentric(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Global triangle index (clipped on a miss) and the three barycentric weights."""
        def make():
            gtri = np.take(self._rc._tri_offset, self.mesh_index) + self.triangle
            # Open3D's barycentrics: hit = (1 - u - v) v0 + u v1 + v v2.
            w1 = self._uv[:, 0]
            w2 = self._uv[:, 1]
            return gtri, 1.0 - w1 - w2, w1, w2
        if "bary" not in self._cache:
            self._cache["bary"] = make()
        return self._cache["bary"]


class SceneRaycaster:
    """All meshes of a scene in one Embree scene, with their colours, labels and materials.

    Parameters
    ----------
    scene : Scene
        Meshes in the scene frame (metres). Casts take rays in the same frame.
    nthreads : int or None
        Threads for Embree; 0 lets Open3D decide (all cores). Benchmarks pass 1. None (the
        default): ``surfcli.cores.embree_threads()``, 0 unless ``SURFCLI_THREADS`` caps it.
    """

    #: Use the compiled loops of ``surfcli.rig.sim.kernels`` when numba is installed (same
    #: results; False selects the numpy steps, which tests compare against).
    use_kernels: bool = True

    #: How :meth:`cast_rays` finds a pinhole camera's first hits (when the caller says the
    #: rays are one): ``"raster"`` projects the triangles (``surfcli.rig.sim.raster``, needs
    #: numba; 5-10x faster on one core), ``"embree"`` casts them through Open3D's BVH. Both
    #: give the same hits up to float32 rounding; transparent layers and every other cast
    #: go through Embree.
    primary: str = "raster"

    def __init__(self, scene: Scene, nthreads: int | None = None):
        import open3d as o3d

        from surfcli import cores

        self._o3d = o3d
        self.scene = scene
        self.nthreads = cores.embree_threads() if nthreads is None else int(nthreads)
        self._rc = o3d.t.geometry.RaycastingScene()
        self._raster = None
        n_tri, n_vert = [], []
        gid_to_mesh = []
        for i, m in enumerate(scene.meshes):
            gid = self._rc.add_triangles(
                o3d.core.Tensor(np.ascontiguousarray(m.vertices, dtype=np.float32)),
                o3d.core.Tensor(np.ascontiguousarray(m.triangles, dtype=np.uint32)))
            gid_to_mesh.append((int(gid), i))
            n_tri.append(len(m.triangles))
            n_vert.append(len(m.vertices))
        # Embree numbers geometries 0, 1, 2, ... in insertion order; keep the map explicit
        # all the same, so a gap in the ids cannot shift materials onto the wrong mesh.
        max_gid = max(g for g, _ in gid_to_mesh)
        self._gid_to_mesh = np.full(max_gid + 2, -1, dtype=np.int32)  # last slot: a miss
        for g, i in gid_to_mesh:
            self._gid_to_mesh[g] = i
        self._mesh_gid = [g for g, _ in gid_to_mesh]  # in mesh order
        # Offsets of each mesh's triangles in the concatenated arrays; last entry: a miss.
        self._tri_offset = np.concatenate(([0], np.cumsum(n_tri)[:-1], [0])).astype(np.int32)
        vert_offset = np.concatenate(([0], np.cumsum(n_vert)))[:-1]
        # Triangles with global vertex ids, so colours and labels need one gather per hit.
        self._tris = np.concatenate([m.triangles.astype(np.int64) + o
                                     for m, o in zip(scene.meshes, vert_offset)])
        self._fc: np.ndarray | None = None
        self._fl: np.ndarray | None = None
        # Meshes of one colour (tables, simple phantoms) need no barycentric gather.
        uniform = [bool(np.all(m.vertex_colors == m.vertex_colors[0])) for m in scene.meshes]
        self._uniform_color = (np.array([m.vertex_colors[0] for m in scene.meshes]
                                        + [[0.0, 0.0, 0.0]], dtype=np.float32)
                               if all(uniform) else None)
        ulab = [m.labels is None or bool(np.all(m.labels == m.labels[0])) for m in scene.meshes]
        self._uniform_label = (np.array([-1 if m.labels is None else int(m.labels[0])
                                         for m in scene.meshes] + [-1], dtype=np.int32)
                               if all(ulab) else None)
        self._colors = np.concatenate([m.vertex_colors for m in scene.meshes]
                                      ).astype(np.float32)
        self._labels = np.concatenate([
            m.labels if m.labels is not None else np.full(len(m.vertices), -1, np.int32)
            for m in scene.meshes]).astype(np.int32)
        # Material tables with one extra row (index -1 → a miss → zeros).
        mats = [m.material for m in scene.meshes]
        self._ir_albedo = np.array([x.ir_albedo for x in mats] + [0.0], np.float32)
        self._transparency = np.array([x.transparency for x in mats] + [0.0], np.float32)
        self._specularity = np.array([x.specularity for x in mats] + [0.0], np.float32)
        self.has_transparency = bool(np.any(self._transparency > 0))

    @property
    def mesh_ir_albedo(self) -> np.ndarray:
        """(n_meshes + 1,) float32 IR albedo per mesh; the last entry (index -1) is a miss."""
        return self._ir_albedo

    @property
    def mesh_specularity(self) -> np.ndarray:
        """(n_meshes + 1,) float32 specularity per mesh; the last entry is a miss."""
        return self._specularity

    # -- casting ----------------------------------------------------------------------------

    def _raw_cast(self, rays: np.ndarray, pinhole: tuple | None = None
                  ) -> dict[str, np.ndarray]:
        if pinhole is not None and self.primary == "raster" and raster.HAVE_NUMBA:
            if self._raster is None:
                self._raster = raster.PinholeRaster(
                    [m.vertices for m in self.scene.meshes],
                    [m.triangles for m in self.scene.meshes],
                    self._mesh_gid)
            return self._raster.cast(rays, *pinhole)
        t = self._o3d.core.Tensor.from_numpy(rays)
        out = self._rc.cast_rays(t, nthreads=self.nthreads)
        return {k: v.numpy() for k, v in out.items()}

    @staticmethod
    def _rays(origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        directions = np.asarray(directions)
        if directions.ndim != 2 or directions.shape[1] != 3:
            raise ValueError("directions must be (n, 3)")
        origins = np.asarray(origins)
        if origins.shape not in ((3,), directions.shape):
            raise ValueError("origins must be (n, 3) like directions, or one (3,) origin")
        rays = np.empty((len(directions), 6), dtype=np.float32)
        rays[:, :3] = origins
        rays[:, 3:] = directions
        return rays

    def cast(self, origins: np.ndarray, directions: np.ndarray,
             rng: np.random.Generator | None = None, *, max_layers: int = 4) -> RayHits:
        """First hits of rays ``origins + t * directions``.

        Parameters
        ----------
        origins : (n, 3) or (3,) float
            Ray origins in the scene frame (one shared origin may be given as (3,)).
        directions : (n, 3) float
            Ray directions; need not be unit (``t`` is in units of their length).
        rng : numpy.random.Generator, optional
            Draws which rays pass transparent surfaces (a ray passes a surface of
            transparency ``a`` with probability ``a``). Without it transparent surfaces
            stop every ray, so the cast is deterministic.
        max_layers : int
            At most this many transparent surfaces are passed per ray; the ray then stops
            at the next surface whatever its transparency.

        Returns
        -------
        RayHits
        """
        return self.cast_rays(self._rays(origins, directions), rng, max_layers=max_layers)

    def cast_rays(self, rays: np.ndarray, rng: np.random.Generator | None = None, *,
                  max_layers: int = 4, direction_norm: np.ndarray | None = None,
                  pinhole: tuple | None = None) -> RayHits:
        """:meth:`cast` for rays already packed as Open3D wants them.

        Parameters
        ----------
        rays : (n, 6) float32, C-contiguous
            ``[ox, oy, oz, dx, dy, dz]`` per ray.
        direction_norm : (n,) float32, optional
            ``|d|`` per ray when the caller knows it (saves computing it).
        rng, max_layers
            As for :meth:`cast`.
        pinhole : (K, cam_T_scene, width, height), optional
            The rays are this pinhole camera's pixel rays (one origin, row-major, as
            ``TriangulationSensor._rays`` builds them): the first hits may then be found by
            projecting the triangles (see :attr:`primary`).
        """
        rays = np.ascontiguousarray(rays, dtype=np.float32)
        if rays.ndim != 2 or rays.shape[1] != 6:
            raise ValueError("rays must be (n, 6)")
        n = len(rays)
        r = self._raw_cast(rays, pinhole)
        t, gid, prim = r["t_hit"], r["geometry_ids"], r["primitive_ids"]
        uv, nrm = r["primitive_uvs"], r["primitive_normals"]
        layers = np.zeros(n, dtype=np.int8)

        if rng is not None and self.has_transparency and max_layers > 0:
            # Copies: the arrays Open3D returns are views of its own buffers.
            t, gid, prim, uv, nrm = t.copy(), gid.copy(), prim.copy(), uv.copy(), nrm.copy()
            active = np.arange(n)
            for _ in range(max_layers):
                a = self._transparency[self._mesh_of(gid[active])]
                passes = (a > 0) & (rng.random(len(active), dtype=np.float32) < a)
                active = active[passes]
                if active.size == 0:
                    break
                d = rays[active, 3:]
                # Restart just beyond the surface; t stays measured from the first origin.
                t0 = t[active] + _RESTART_OFFSET_M / np.linalg.norm(d, axis=1)
                sub = np.empty((active.size, 6), dtype=np.float32)
                sub[:, :3] = rays[active, :3] + t0[:, None] * d
                sub[:, 3:] = d
                r2 = self._raw_cast(sub)
                t[active] = t0 + r2["t_hit"]
                gid[active] = r2["geometry_ids"]
                prim[active] = r2["primitive_ids"]
                uv[active] = r2["primitive_uvs"]
                nrm[active] = r2["primitive_normals"]
                layers[active] += 1

        mesh_index = self._mesh_of(gid)
        # INVALID_ID (2^32 - 1) read as int32 is -1: the miss marker, without a copy.
        triangle = prim.view(np.int32)
        d = rays[:, 3:]
        dn = np.sqrt(np.einsum("ij,ij->i", d, d)) if direction_norm is None \
            else direction_norm
        if kernels.HAVE_NUMBA and self.use_kernels and nrm.dtype == np.float32:
            # One loop instead of four numpy passes; the same float32 operations.
            ndotd, cos_incidence = kernels.incidence(
                np.ascontiguousarray(nrm), rays, np.ascontiguousarray(dn, dtype=np.float32))
        else:
            ndotd = np.einsum("ij,ij->i", nrm, d)
            cos_incidence = np.abs(ndotd)
            cos_incidence /= dn  # a zero direction gives nan: such a ray is meaningless
            np.minimum(cos_incidence, np.float32(1.0), out=cos_incidence)
        return RayHits(self, t=t, mesh_index=mesh_index, triangle=triangle, uv=uv,
                       raw_normal=nrm, ndotd=ndotd, cos_incidence=cos_incidence,
                       layers=layers)

    def _color_planar(self, hits: RayHits) -> np.ndarray:
        """(3, n) float32 colour of ``hits`` (see ``RayHits.color_planar``)."""
        n = len(hits)
        out = np.empty((3, n), dtype=np.float32)
        if self._uniform_color is not None:
            # Meshes of one colour (tables, simple phantoms): a lookup per channel.
            for c in range(3):
                np.take(self._uniform_color[:, c], hits.mesh_index, out=out[c])
            return out
        gtri, w0, w1, w2 = hits._barycentric()
        fc = np.take(self._face_colors(), gtri, axis=0, mode="clip")  # (n, 9)
        hit = hits.hit
        for c in range(3):
            o = out[c]
            np.multiply(fc[:, c], w0, out=o)
            o += fc[:, 3 + c] * w1
            o += fc[:, 6 + c] * w2
            o *= hit
        return out

    def color_tables(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What ``_color_planar`` reads, for ``kernels.shade_color``: the per-mesh colours
        ((n_meshes + 1, 3) float32, last row a miss) when every mesh has one colour, else an
        empty (0, 3) array; the (m, 9) face colours (a (1, 9) dummy when unused); and the
        per-mesh triangle offsets."""
        if self._uniform_color is not None:
            return (self._uniform_color, np.zeros((1, 9), np.float32), self._tri_offset)
        return np.zeros((0, 3), np.float32), self._face_colors(), self._tri_offset

    def _label(self, hits: RayHits) -> np.ndarray:
        """(n,) int32 label of ``hits`` (see ``RayHits.label``)."""
        if self._uniform_label is not None:
            return np.take(self._uniform_label, hits.mesh_index)
        gtri, w0, w1, w2 = hits._barycentric()
        k = np.argmax(np.stack((w0, w1, w2), axis=1), axis=1)
        fl = np.take(self._face_labels(), gtri, axis=0, mode="clip")
        return np.where(hits.hit, fl[np.arange(len(hits)), k], -1).astype(np.int32)

    def _face_colors(self) -> np.ndarray:
        """(m, 9) float32: the three vertex colours of every triangle (built on first use:
        one gather per hit instead of two)."""
        if self._fc is None:
            self._fc = np.ascontiguousarray(
                self._colors[self._tris].reshape(len(self._tris), 9), dtype=np.float32)
        return self._fc

    def _face_labels(self) -> np.ndarray:
        """(m, 3) int32: the three vertex labels of every triangle."""
        if self._fl is None:
            self._fl = np.ascontiguousarray(self._labels[self._tris], dtype=np.int32)
        return self._fl

    def _mesh_of(self, gid: np.ndarray) -> np.ndarray:
        """(n,) int32 mesh index for Embree geometry ids; INVALID_ID (a miss) → -1.

        Read as int32, INVALID_ID is -1, which indexes the table's last entry (-1)."""
        return np.take(self._gid_to_mesh, gid.view(np.int32))

    # -- visibility ---------------------------------------------------------------------------

    def visible(self, points: np.ndarray, from_origin: np.ndarray, tol_m: float = 1e-3,
                rng: np.random.Generator | None = None) -> np.ndarray:
        """Whether each point can be seen from another viewpoint (a projector, a second
        imager): nothing lies on the segment from ``from_origin`` to the point, except within
        ``tol_m`` of the point itself (the surface the point lies on).

        Parameters
        ----------
        points : (n, 3) float
            Points in the scene frame, usually hits of an earlier cast.
        from_origin : (3,) float
            The other viewpoint, scene frame.
        tol_m : float
            Hits closer than this to the point (along the segment) do not count, so a point
            on a surface is not hidden by that surface.
        rng : numpy.random.Generator, optional
            With transparent meshes in the scene, draws which segments pass them (as in
            :meth:`cast`). Without it transparent meshes occlude like opaque ones.

        Returns
        -------
        (n,) bool
        """
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError("points must be (n, 3)")
        o = np.asarray(from_origin, dtype=np.float64).reshape(3)
        if len(points) == 0:
            return np.zeros(0, dtype=bool)
        d = points - o
        dist = np.linalg.norm(d, axis=1)
        # Segment parameter in [0, 1]; stop tol_m short of the point.
        tfar = np.clip(1.0 - tol_m / np.maximum(dist, 1e-12), 0.0, 1.0)
        if rng is not None and self.has_transparency:
            h = self.cast(o, d, rng)
            return h.t >= tfar
        # test_occlusions takes one tfar for all rays: scale each direction so that its
        # segment ends at t = 1 exactly where this point's own tolerance begins.
        rays = self._rays(o, d * tfar[:, None])
        occ = self._rc.test_occlusions(self._o3d.core.Tensor.from_numpy(rays), tnear=0.0,
                                       tfar=1.0, nthreads=self.nthreads).numpy()
        return ~occ.astype(bool)
