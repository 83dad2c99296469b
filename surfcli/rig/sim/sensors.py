"""Physically motivated depth-sensor models, rendered by ray casting (``docs/sensors.md``).

Both sensors of the two papers triangulate: a reference camera and a second viewpoint (the
D435i's right IR imager, the PhoXi M's projector) a baseline ``B`` apart along camera x.
One implementation, :class:`TriangulationSensor`, models both; the parameters (with their
sources) live in ``surfcli/data/sensors.json``.

What a frame gets, in order:

1. **Ideal depth** by casting one ray per pixel from the reference camera (OpenCV frame:
   x right, y down, z forward; pixel centres at integer coordinates, as
   ``Frame.points_cam`` assumes). Rays have camera z = 1, so the hit distance is the depth.
2. **Holes** where the second viewpoint cannot see (stereo occlusion) or light (projector
   shadow) the point, or where it is outside that viewpoint's field of view; outside the
   range ``[min_range, max_range]``; at grazing incidence; on dark (low IR albedo) and
   specular surfaces.
3. **Noise in disparity** ``d = f B / z``: ``d + sigma * n`` with ``n`` unit Gaussian noise
   blurred slightly (stereo matching windows correlate neighbours) and rescaled to keep the
   per-pixel sigma, then quantised to the disparity step. To first order the depth RMS is
   ``z^2 sigma / (f B)`` (Intel's formula, "Tuning depth cameras for best performance").
   Dark surfaces are noisier: ``sigma * sqrt(albedo_ref / albedo)``.
4. **Flying pixels**: pixels next to a depth discontinuity get, with probability
   ``flying_pixel_rate``, a depth between the two sides.
5. **Colour** rendered along the same rays from the vertex colours (Lambertian shading with
   ambient light and a light at the camera), with a per-frame exposure gain, per-pixel
   shot-like noise and a colour-to-depth registration offset.

Shadows: the exact test casts a ray from the second viewpoint to every hit (about as costly
as the first cast). ``shadow_mode="image"`` (the default) casts only for candidates found
in image space: with the baseline along camera x the epipolar lines are image rows, and the
segment from a point at column ``u`` to the second viewpoint projects onto columns right of
``u``. Along a row, ``key = (u - cx)/f - B/z`` is monotone in the angle at which the second
viewpoint sees a point; the point at ``u`` can only be hidden if some pixel to its right
has ``key <= key(u)`` (it lies in front of the segment, or behind something that does). The
reverse running minimum of ``key`` along each row finds those candidates in one pass, and
the ray cast confirms them, so the result equals the exact test (``tests/test_sensors.py``
compares the two) at a few per cent of its cost.

Speed: with numba installed, every per-pixel step after the Embree cast (and the ray set-up)
runs as one compiled loop from ``surfcli/rig/sim/kernels.py`` that repeats the numpy steps'
float32 operations in the same order and takes the same random draws, so the frames are
bit-identical (``use_kernels = False`` selects the numpy steps; the tests compare both).
That brings the physics of an 848x480 d435i frame from ~35-45 ms to ~15 ms on one core;
the cast itself (~35 ms for 407k rays, mostly Open3D's per-ray overhead: ~25 ms even against
a single plane) is the rest.
"""

from __future__ import annotations

import json
import math
from importlib import resources
from typing import Any, ClassVar

import numpy as np

from surfcli.errors import InputError
from surfcli.runs.frame import Frame
from surfcli.rig.sim import kernels
from surfcli.rig.sim.raycast import RayHits, SceneRaycaster

SENSORS_FILE = "sensors.json"
SHADOW_MODES = ("image", "raycast", "none")


# -- parameter data ---------------------------------------------------------------------------

_DATA: dict[str, Any] | None = None


def sensor_data() -> dict[str, Any]:
    """The parsed ``surfcli/data/sensors.json`` (cached)."""
    global _DATA
    if _DATA is None:
        text = resources.files("surfcli").joinpath("data", SENSORS_FILE).read_text()
        doc = json.loads(text)
        if doc.get("schema") != "surfcli/sensors@1":
            raise InputError(f"{SENSORS_FILE}: expected schema 'surfcli/sensors@1'")
        _DATA = doc
    return _DATA


# -- fast Gaussian noise -------------------------------------------------------------------------

_GAUSS_TABLES: dict[int, np.ndarray] = {}


def _gauss_table(bits: int) -> np.ndarray:
    """``2**bits`` standard-normal quantiles at the midpoints of equal-probability bins,
    rescaled to unit variance."""
    if bits not in _GAUSS_TABLES:
        from scipy.special import ndtri

        m = 1 << bits
        q = ndtri((np.arange(m) + 0.5) / m)
        _GAUSS_TABLES[bits] = (q / q.std()).astype(np.float32)
    return _GAUSS_TABLES[bits]


def standard_normal(rng: np.random.Generator, shape: tuple[int, ...],
                    bits: int = 16) -> np.ndarray:
    """Unit Gaussian float32 noise by inverse-CDF table lookup of uniform integers.

    ``rng.standard_normal`` takes ~5 ms for one 848x480 image, a tenth of the frame budget;
    a lookup in a 16-bit table (tails cut at ±4.4σ) takes ~1.5 ms, in an 8-bit table (±2.9σ,
    256 levels; enough for 8-bit colour noise) ~0.6 ms per image plane.
    """
    if bits == 8:
        size = int(np.prod(shape))
        idx = np.frombuffer(rng.bytes(size), dtype=np.uint8).reshape(shape)
    elif bits == 16:
        idx = rng.integers(0, 65536, size=shape, dtype=np.uint16)
    else:
        raise ValueError("bits must be 8 or 16")
    return np.take(_gauss_table(bits), idx)


def _gaussian_kernel(sigma_px: float) -> np.ndarray:
    r = max(1, int(math.ceil(2.0 * sigma_px)))
    x = np.arange(-r, r + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / sigma_px) ** 2)
    return (k / k.sum()).astype(np.float32)


def correlated_noise(rng: np.random.Generator, shape: tuple[int, int],
                     sigma_px: float) -> np.ndarray:
    """(h, w) float32 Gaussian noise of unit per-pixel variance, spatially correlated by a
    Gaussian blur of ``sigma_px`` (0: white). Blurring white noise with kernel ``k`` scales
    its variance by ``sum(k^2)``; dividing by its square root restores unit variance."""
    n = standard_normal(rng, shape)
    if sigma_px <= 0:
        return n
    from scipy.ndimage import correlate1d

    k = _gaussian_kernel(sigma_px)
    n = correlate1d(n, k, axis=1, mode="reflect")
    n = correlate1d(n, k, axis=0, mode="reflect")
    n *= np.float32(1.0 / float((k.astype(np.float64) ** 2).sum()))
    return n


# -- the model -----------------------------------------------------------------------------------

class TriangulationSensor:
    """A triangulating depth sensor (active stereo or structured light) with registered
    colour. Subclasses only name their entry in ``sensors.json``.

    Parameters
    ----------
    **overrides
        Any parameter of the sensor's entry in ``sensors.json`` (e.g.
        ``disparity_sigma_px=0``, ``flying_pixel_rate=0``, ``color_offset_px=0``,
        ``resolution="2064x1544"``). Unknown keys raise ``InputError`` listing the valid
        ones.

    Attributes
    ----------
    name : str
    width, height : int
        Depth image size, pixels.
    K : (3, 3) float64
        Depth intrinsics (square pixels, principal point at the image centre).
    depth_scale : float
        Metres per uint16 unit when frames are stored.
    min_range, max_range : float
        Depths outside ``[min_range, max_range]`` (metres) are not reported.
    f_px, baseline_m, disparity_sigma_px : float
        Focal length, baseline and disparity noise of the triangulation.
    params : dict
        Every resolved parameter (``describe()`` reports them).
    """

    name: ClassVar[str] = ""
    #: Run the per-pixel steps as the compiled loops of ``surfcli.rig.sim.kernels`` when
    #: numba is installed: bit-identical frames, several times faster. False (or no numba)
    #: selects the numpy steps, the reference the tests compare the loops against.
    use_kernels: bool = True

    def __init__(self, **overrides: Any):
        entry = sensor_data()["sensors"][self.name]
        defaults = {k: v["value"] for k, v in entry["params"].items()}
        unknown = sorted(set(overrides) - set(defaults))
        if unknown:
            raise InputError(f"sensor {self.name!r}: unknown parameter(s) "
                             f"{', '.join(unknown)}",
                             hint="valid parameters: " + ", ".join(sorted(defaults)))
        p = {**defaults, **overrides}
        self.kind = entry["kind"]
        self._sources = {k: v["source"] for k, v in entry["params"].items()}
        res = str(p["resolution"])
        if res not in entry["resolutions"]:
            raise InputError(f"sensor {self.name!r}: unknown resolution {res!r}",
                             hint="valid resolutions: " + ", ".join(entry["resolutions"]))
        w, h = (int(x) for x in res.split("x"))
        self.width, self.height = w, h
        if p["shadow_mode"] not in SHADOW_MODES:
            raise InputError(f"sensor {self.name!r}: unknown shadow_mode "
                             f"{p['shadow_mode']!r}", hint="valid: " + ", ".join(SHADOW_MODES))
        off = p["color_offset_px"]
        off = [float(off), 0.0] if np.isscalar(off) else [float(x) for x in off]
        if len(off) != 2:
            raise InputError(f"sensor {self.name!r}: color_offset_px must be one number "
                             "or [dx, dy]")
        p["color_offset_px"] = off

        # Intrinsics from the horizontal field of view (square pixels), principal point at
        # the centre: fx = (w / 2) / tan(hfov / 2), e.g. 424 / tan(43.5 deg) = 446.8 px.
        self.f_px = (w / 2.0) / math.tan(math.radians(float(p["hfov_deg"])) / 2.0)
        cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
        self.K = np.array([[self.f_px, 0.0, cx], [0.0, self.f_px, cy], [0.0, 0.0, 1.0]])
        self.baseline_m = float(p["baseline_m"])
        fB = self.f_px * self.baseline_m
        if p["disparity_sigma_px"] is None:
            # Structured light: the vendor gives depth noise at a reference distance;
            # sigma_z = z^2 sigma_d / (f B) inverts to sigma_d = sigma_ref f B / z_ref^2.
            p["disparity_sigma_px"] = (float(p["depth_sigma_ref_m"]) * fB
                                       / float(p["ref_distance_m"]) ** 2)
        self.disparity_sigma_px = float(p["disparity_sigma_px"])
        z_min = float(p["min_range_m"] or 0.0)
        if p["max_disparity_px"]:
            # Stereo: the matcher searches disparities up to max_disparity_px, so nothing
            # nearer than f B / d_max gets depth (Intel's MinZ; 0.177 m at 848x480).
            z_min = max(z_min, fB / float(p["max_disparity_px"]))
        self.min_range = z_min
        self.max_range = float(p["max_range_m"])
        if not 0 <= self.min_range < self.max_range:
            raise InputError(f"sensor {self.name!r}: needs 0 <= min range < max range")
        self.depth_scale = float(p["depth_scale"])
        for k in ("disparity_sigma_px", "flying_pixel_rate", "noise_corr_sigma_px",
                  "color_gain_sigma", "color_shot_noise", "color_read_noise",
                  "disparity_step_px", "calibration_error_m"):
            if float(p[k]) < 0:
                raise InputError(f"sensor {self.name!r}: {k} must be >= 0")
        if not 0 <= float(p["flying_pixel_rate"]) <= 1:
            raise InputError(f"sensor {self.name!r}: flying_pixel_rate must be in [0, 1]")
        self.params = p
        self._precompute()

    # -- set-up ---------------------------------------------------------------------------------

    def _precompute(self) -> None:
        p, w, h = self.params, self.width, self.height
        u = np.arange(w, dtype=np.float64)
        v = np.arange(h, dtype=np.float64)
        xn = ((u - self.K[0, 2]) / self.f_px)  # normalised image coordinates
        yn = ((v - self.K[1, 2]) / self.f_px)
        X, Y = np.meshgrid(xn, yn)
        self._xn = X.astype(np.float32).reshape(-1)
        self._yn = Y.astype(np.float32).reshape(-1)
        # Camera-frame ray directions with z = 1: the hit distance is the depth.
        self._dirs_cam = np.column_stack((self._xn, self._yn, np.ones(w * h, np.float32)))
        self._dir_norm = np.linalg.norm(self._dirs_cam, axis=1).astype(np.float32)
        # The second viewpoint (right imager or projector) at +B along x, optionally toed
        # in so that its axis crosses the optical axis at emitter_convergence_m.
        zc = p["emitter_convergence_m"]
        a = math.atan2(self.baseline_m, float(zc)) if zc else 0.0
        self._em_pos = np.array([self.baseline_m, 0.0, 0.0])
        self._em_axes = np.array([[math.cos(a), 0.0, math.sin(a)],   # emitter x in cam
                                  [0.0, 1.0, 0.0],                      # emitter y
                                  [-math.sin(a), 0.0, math.cos(a)]])    # emitter z (axis)
        self._em_tan = (math.tan(math.radians(float(p["emitter_hfov_deg"])) / 2.0),
                        math.tan(math.radians(float(p["emitter_vfov_deg"])) / 2.0))
        # Calibration error: a fixed, zero-mean radial depth deformation with the given RMS
        # (the vendor's "calibration accuracy" is the std of such a static error).
        ce = float(p["calibration_error_m"])
        if ce > 0:
            r2 = (self._xn ** 2 + self._yn ** 2).astype(np.float64)
            q = (r2 - r2.mean()) / r2.std()
            self._calib = (ce * q).astype(np.float32)
        else:
            self._calib = None
        self._cos_graze = (math.cos(math.radians(float(p["grazing_start_deg"]))),
                           math.cos(math.radians(float(p["grazing_max_deg"]))))
        self._cos_mirror = math.cos(math.radians(float(p["mirror_angle_deg"])))

    # -- the published API ----------------------------------------------------------------------

    def expected_depth_rms(self, z_m):
        """Modelled depth RMS (metres) at depth ``z_m`` (a float, or an array: one RMS per
        depth) on a surface at normal incidence of
        albedo ``albedo_ref``: disparity noise and quantisation mapped through
        ``sigma_z = z^2 sigma_d / (f B)``, combined with the calibration error."""
        fB = self.f_px * self.baseline_m
        step = float(self.params["disparity_step_px"])
        sd2 = self.disparity_sigma_px ** 2 + step ** 2 / 12.0
        z = np.asarray(z_m, dtype=np.float64)
        out = np.sqrt((z ** 2 / fB) ** 2 * sd2 + float(self.params["calibration_error_m"]) ** 2)
        return float(out) if out.ndim == 0 else out

    def describe(self) -> dict[str, Any]:
        """All parameters with their sources, plus the derived intrinsics and ranges."""
        return {"model": self.name, "kind": self.kind, "width": self.width,
                "height": self.height, "K": self.K.tolist(), "depth_scale": self.depth_scale,
                "f_px": self.f_px, "baseline_m": self.baseline_m,
                "min_range_m": self.min_range, "max_range_m": self.max_range,
                "disparity_sigma_px": self.disparity_sigma_px,
                "depth_rms_m": {f"{z:.2f}": self.expected_depth_rms(z)
                                for z in (0.3, 0.5, 0.65, 1.0) if z <= self.max_range},
                "params": dict(self.params), "sources": dict(self._sources)}

    def render(self, raycaster: SceneRaycaster, base_T_cam: np.ndarray,
               rng: np.random.Generator) -> Frame:
        """Render one frame with the camera at ``base_T_cam``.

        Parameters
        ----------
        raycaster : SceneRaycaster
            The scene, in the same frame as ``base_T_cam`` ("base").
        base_T_cam : (4, 4) float
            Camera (reference imager) pose, OpenCV camera frame.
        rng : numpy.random.Generator
            Source of every random draw (noise, dropouts, flying pixels, exposure).

        Returns
        -------
        Frame
            ``depth_m`` (h, w) float32 with 0 = no measurement, ``color`` (h, w, 3) uint8,
            ``K``, and ``base_T_cam = base_T_cam_true`` = the given pose.
        """
        T = np.asarray(base_T_cam, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError("base_T_cam must be (4, 4)")
        h, w = self.height, self.width
        rays = self._rays(T)
        hits = raycaster.cast_rays(rays, rng, direction_norm=self._dir_norm,
                                   pinhole=(self.K, np.linalg.inv(T), w, h))
        if self._fast():
            return self._render_fast(raycaster, T, hits, rng)
        z = hits.t  # (n,) depth along the optical axis (dirs have camera z = 1)
        hit = hits.mesh_index >= 0
        z = np.where(hit, z, np.float32(0.0))
        cos_i = hits.cos_incidence

        valid = hit & (z >= self.min_range) & (z <= self.max_range)
        valid &= self._seen_by_emitter(raycaster, T, z, hit, valid)
        valid &= self._survives_dropout(rng, cos_i, hits.mesh_index, raycaster)

        depth = self._noisy_depth(rng, z, hits.mesh_index, raycaster.mesh_ir_albedo)
        depth = self._flying_pixels(rng, depth, z, hit)
        depth = np.where(valid & (depth > 0), depth, np.float32(0.0)).reshape(h, w)
        color = self._color(rng, hits.color_planar, cos_i)
        return Frame(depth_m=depth.astype(np.float32, copy=False), color=color,
                     K=self.K.copy(), base_T_cam=T.copy(), base_T_cam_true=T.copy(),
                     sensor=self.name)

    def _render_fast(self, raycaster: SceneRaycaster, T: np.ndarray, hits: RayHits,
                     rng: np.random.Generator) -> Frame:
        """``render`` after the cast with the compiled loops: the same steps, the same
        random draws in the same order, the same frame bit for bit."""
        h, w = self.height, self.width
        z, hit, valid = kernels.depth_hits(hits.t, hits.mesh_index,
                                           np.float32(self.min_range),
                                           np.float32(self.max_range))
        cos_i = hits.cos_incidence
        ok = self._seen_by_emitter(raycaster, T, z, hit, valid)
        kept = self._survives_dropout(rng, cos_i, hits.mesh_index, raycaster)
        depth = self._noisy_depth(rng, z, hits.mesh_index, raycaster.mesh_ir_albedo)
        depth = self._flying_pixels(rng, depth, z, hit)
        depth = kernels.finish_depth(depth, valid, ok, kept, h, w)
        color = self._color(rng, None, cos_i, hits, raycaster)
        return Frame(depth_m=depth, color=color, K=self.K.copy(), base_T_cam=T.copy(),
                     base_T_cam_true=T.copy(), sensor=self.name)

    # -- the steps ------------------------------------------------------------------------------

    def _rays(self, base_T_cam: np.ndarray) -> np.ndarray:
        """(h * w, 6) float32 rays ``[origin, direction]`` in the base frame, row-major
        pixels, directions with camera z = 1 (so the hit distance is the depth).

        Open3D builds them in C++ (~3 ms at 848x480). A numpy ``(n, 3) @ (3, 6)`` product is
        faster in isolation, but it wakes OpenBLAS's thread pool, whose spinning threads
        then compete with Embree on a small machine (measured: 2-3x slower frames).
        Open3D samples pixel centres at ``u + 0.5``; shifting the principal point by half a
        pixel gives OpenCV's convention (centres at integer ``u``), as ``Frame`` assumes.
        """
        K = self.K.copy()
        K[0, 2] += 0.5
        K[1, 2] += 0.5
        cam_T_base = np.linalg.inv(base_T_cam)
        if self._fast():
            # Open3D's arithmetic, written out (tests check it bit for bit): M = R K^-1 in
            # float64 rounded to float32, direction = M [u + 0.5, v + 0.5, 1] in float32.
            RT = cam_T_base[:3, :3].T
            M = (RT @ np.linalg.inv(K)).astype(np.float32)
            origin = (-RT @ cam_T_base[:3, 3]).astype(np.float32)
            return kernels.rays_outer(M, origin, self.height, self.width)
        o3d = self._o3d()
        r = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
            o3d.core.Tensor(K), o3d.core.Tensor(cam_T_base), self.width, self.height)
        return r.numpy().reshape(-1, 6)

    def _fast(self) -> bool:
        return kernels.HAVE_NUMBA and self.use_kernels

    @staticmethod
    def _o3d():
        import open3d as o3d

        return o3d

    def _seen_by_emitter(self, raycaster: SceneRaycaster, T: np.ndarray, z: np.ndarray,
                         hit: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """(n,) bool: the second viewpoint has the point in its field of view and an
        unobstructed line of sight to it (stereo occlusion / projector shadow)."""
        B = np.float32(self.baseline_m)
        mode = self.params["shadow_mode"]
        ca, sa = np.float32(self._em_axes[0, 0]), np.float32(self._em_axes[0, 2])
        tx, ty = self._em_tan
        if mode == "image" and self._fast():
            ok, cand = kernels.emitter_image(
                z, hit, valid, self._xn, self._yn, self.height, self.width, B, ca, sa,
                np.float32(tx), np.float32(ty), np.float32(2.0 / self.f_px),
                np.float32(0.01 / self.f_px), np.float32(1e6), np.float32(0.005))
            return self._confirm_shadows(raycaster, T, z, ok, cand)
        invz = np.divide(np.float32(1.0), z, out=np.zeros_like(z), where=hit)
        # key = (x - B) / z: the tangent of the angle at which a viewpoint at +B (looking
        # along +z) sees the point in the epipolar plane. Everything below needs only it.
        key = self._xn - B * invz
        # Field of view of the emitter, toed in by angle a about camera y: in its frame a
        # point has x_e / z = key cos a + sin a and z_e / z = cos a - key sin a.
        ze = ca - key * sa
        ok = ((ze > 0) & (np.abs(key * ca + sa) <= np.float32(tx) * ze)
              & (np.abs(self._yn) <= np.float32(ty) * ze))
        if mode == "none":
            return ok
        h, w = self.height, self.width
        cand = valid & ok
        if mode == "image":
            # See the module docstring: a point can only be hidden from the second
            # viewpoint by something to its right in its row with key <= its own key.
            right = self._shadow_bound(np.where(hit, key, np.float32(np.inf)).reshape(h, w),
                                       z.reshape(h, w))
            # Margin (a hundredth of a pixel) keeps candidates conservative against float
            # rounding; the ray cast below decides.
            cand &= key >= right - np.float32(0.01 / self.f_px)
        return self._confirm_shadows(raycaster, T, z, ok, cand)

    def _confirm_shadows(self, raycaster: SceneRaycaster, T: np.ndarray, z: np.ndarray,
                         ok: np.ndarray, cand: np.ndarray) -> np.ndarray:
        """``ok`` with the candidates ``cand`` that the second viewpoint cannot see (a
        segment cast from it) turned False."""
        idx = np.flatnonzero(cand)
        if idx.size:
            zi = z[idx].astype(np.float64)
            R = T[:3, :3]
            # Written out rather than a matrix product: numpy's BLAS would wake its thread
            # pool, whose spinning threads slow Embree down on a small machine.
            pts = ((self._xn[idx] * zi)[:, None] * R[:, 0] + (self._yn[idx] * zi)[:, None]
                   * R[:, 1] + zi[:, None] * R[:, 2] + T[:3, 3])
            origin = T[:3, :3] @ self._em_pos + T[:3, 3]
            seen = raycaster.visible(pts, origin, tol_m=float(self.params["shadow_tol_m"]))
            ok[idx[~seen]] = False
        return ok

    def _shadow_bound(self, k: np.ndarray, Z: np.ndarray) -> np.ndarray:
        """(n,) float32: for each pixel, a lower bound of ``key`` over the surface strictly
        to its right in its row (inf where there is none).

        Pixel samples alone miss an occluder crossed between two pixel centres, so each
        interval between columns ``j`` and ``j + 1`` contributes a lower bound of the surface
        inside it: on a continuous surface the smaller end (``key`` is monotone between
        samples to first order); across a depth jump each side's surface may reach up to a
        pixel into the gap, so each end is extended by its own slope (the ``key`` step to
        its continuous neighbour). A pixel's own interval counts only across a jump.
        """
        h, w = k.shape
        big = np.float32(1e6)  # misses: a finite "no occluder" key keeps nan out
        k = np.minimum(k, big)
        dk = np.abs(k[:, 1:] - k[:, :-1])  # (h, w-1)
        # Continuous pairs: a relative depth step under 0.5 % (two misses count as
        # continuous, harmlessly: their bound stays ~big).
        cont = np.abs(Z[:, 1:] - Z[:, :-1]) <= np.float32(0.005) * Z[:, :-1]
        # A sample's slope: the larger of its continuous neighbour steps, or two pixels'
        # worth (2 / f) for an isolated sample.
        sl = np.where(cont, dk, np.float32(0.0))
        slope = np.empty((h, w), dtype=np.float32)
        slope[:, :-1] = sl
        slope[:, -1] = 0.0
        np.maximum(slope[:, 1:], sl, out=slope[:, 1:])
        slope[slope == 0] = np.float32(2.0 / self.f_px)
        ext = k - slope
        lo = np.where(cont, np.minimum(k[:, :-1], k[:, 1:]),
                      np.minimum(ext[:, :-1], ext[:, 1:]))  # interval j: columns j, j+1
        kr = lo[:, ::-1].copy()
        np.minimum.accumulate(kr, axis=1, out=kr)  # kr[:, i]: min over intervals >= w-2-i
        right = np.empty((h, w), dtype=np.float32)
        right[:, :-2] = kr[:, -2::-1]  # intervals starting right of u (j >= u + 1)
        right[:, -2:] = big
        # The pixel's own interval (u, u + 1) across a jump: the far side's extension.
        np.minimum(right[:, :-1], np.where(cont, big, ext[:, 1:]), out=right[:, :-1])
        return right.reshape(-1)

    def _survives_dropout(self, rng: np.random.Generator, cos_i: np.ndarray,
                          mesh_index: np.ndarray, raycaster: SceneRaycaster) -> np.ndarray:
        """(n,) bool: one uniform draw per pixel against the combined dropout probability
        of grazing incidence, low IR albedo and specularity."""
        p = self.params
        c0, c1 = self._cos_graze
        # The albedo and specular terms depend on the mesh only: per-mesh tables.
        lo, hi = float(p["albedo_dropout_lo"]), float(p["albedo_dropout_hi"])
        alb = raycaster.mesh_ir_albedo
        k_alb = (np.clip((alb - lo) / (hi - lo), 0.0, 1.0) if hi > lo
                 else (alb >= lo).astype(np.float32)).astype(np.float32)
        spec = raycaster.mesh_specularity
        # Away from the mirror direction a specular surface sends the pattern elsewhere;
        # near it (the light is at the camera) it saturates the imager.
        k_off = (k_alb * (1.0 - spec * float(p["specular_dropout"]))).astype(np.float32)
        k_on = (k_alb * (1.0 - spec)).astype(np.float32)
        use_off, use_on = not np.all(k_off[:-1] == 1.0), bool(np.any(spec > 0))
        if self._fast():
            u = rng.random(cos_i.shape, dtype=np.float32)
            return kernels.survives_dropout(u, cos_i, mesh_index, np.float32(c1),
                                            np.float32(c0 - c1), k_off, use_off, k_on,
                                            use_on, np.float32(self._cos_mirror))
        # Linear in cos(theta) from grazing_start (keep all) to grazing_max (keep none).
        keep = np.clip((cos_i - np.float32(c1)) / np.float32(c0 - c1), 0.0, 1.0)
        if use_off:
            keep *= np.take(k_off, mesh_index)
        if use_on:
            near = np.flatnonzero(cos_i >= np.float32(self._cos_mirror))
            mi = mesh_index[near]
            keep[near] *= np.take(k_on, mi) / np.maximum(np.take(k_off, mi), 1e-6)
        return rng.random(keep.shape, dtype=np.float32) < keep

    def _noisy_depth(self, rng: np.random.Generator, z: np.ndarray, mesh_index: np.ndarray,
                     mesh_albedo: np.ndarray) -> np.ndarray:
        """(n,) float32 depth with disparity noise, disparity quantisation and calibration
        error; 0 where there is no hit. ``mesh_albedo`` is the IR albedo per mesh plus one
        entry for a miss, indexed by ``mesh_index`` (-1 on a miss)."""
        p = self.params
        fB = np.float32(self.f_px * self.baseline_m)
        if self._fast():
            return self._noisy_depth_kernel(rng, z, mesh_index, mesh_albedo)
        zs = np.where(z > 0, z, np.float32(1.0))
        d = fB / zs
        sigma = self.disparity_sigma_px
        if sigma > 0:
            n = correlated_noise(rng, (self.height, self.width),
                                 float(p["noise_corr_sigma_px"])).reshape(-1)
            # Shot-noise-limited matching: the sigma grows as 1/sqrt(returned light). The
            # factor depends on the mesh only, so it is a table lookup per pixel.
            ref = float(p["albedo_ref"])
            scale = np.sqrt(ref / np.maximum(mesh_albedo, 0.02)).astype(np.float32)
            if np.all(scale == 1.0):
                n *= np.float32(sigma)
            else:
                n *= np.float32(sigma) * np.take(scale, mesh_index)
            d = d + n
        step = float(p["disparity_step_px"])
        if step > 0:
            d = np.round(d * np.float32(1.0 / step)) * np.float32(step)
        out = fB / np.maximum(d, np.float32(1e-6))
        if self._calib is not None:
            out += self._calib
        return np.where(z > 0, out, np.float32(0.0)).astype(np.float32, copy=False)

    def _noisy_depth_kernel(self, rng: np.random.Generator, z: np.ndarray,
                            mesh_index: np.ndarray, mesh_albedo: np.ndarray) -> np.ndarray:
        """``_noisy_depth`` as one compiled loop, drawing the same random numbers."""
        p, h, w = self.params, self.height, self.width
        sigma = self.disparity_sigma_px
        empty = np.zeros(0, np.float32)
        wt, inv_sumsq, scale = np.zeros(0, np.float64), np.float32(1.0), empty
        if sigma > 0:
            # correlated_noise: standard_normal(rng, (h, w)) draws these 16-bit indices.
            idx16 = rng.integers(0, 65536, size=(h, w), dtype=np.uint16).reshape(-1)
            cs = float(p["noise_corr_sigma_px"])
            if cs > 0:
                k = _gaussian_kernel(cs)
                wt = k.astype(np.float64)
                inv_sumsq = np.float32(1.0 / float((k.astype(np.float64) ** 2).sum()))
            ref = float(p["albedo_ref"])
            sc = np.sqrt(ref / np.maximum(mesh_albedo, 0.02)).astype(np.float32)
            if not np.all(sc == 1.0):
                scale = sc
        else:
            idx16 = np.zeros(0, np.uint16)
        step = float(p["disparity_step_px"])
        return kernels.noisy_depth(
            z, idx16, _gauss_table(16), wt, inv_sumsq, h, w, np.float32(sigma), scale,
            mesh_index, np.float32(self.f_px * self.baseline_m), np.float32(step),
            np.float32(1.0 / step) if step > 0 else np.float32(0.0),
            self._calib if self._calib is not None else empty)

    def _flying_pixels(self, rng: np.random.Generator, depth: np.ndarray, z: np.ndarray,
                       hit: np.ndarray) -> np.ndarray:
        """Give some pixels next to a depth discontinuity of the ideal depth ``z`` a depth
        between the two sides (the matching window straddles the edge)."""
        rate = float(self.params["flying_pixel_rate"])
        if rate <= 0:
            return depth
        h, w = self.height, self.width
        rel = np.float32(self.params["flying_pixel_jump_rel"])
        if self._fast():
            idx = np.flatnonzero(kernels.depth_edges(z, hit, h, w, rel))
        else:
            idx = self._depth_edges(z, hit, rel)
        if idx.size == 0:
            return depth
        idx = idx[rng.random(idx.size) < rate]
        if idx.size == 0:
            return depth
        # The other side: the 4-neighbour whose depth differs most from this pixel's.
        r, c = np.divmod(idx, w)
        nb = np.stack((r * w + np.maximum(c - 1, 0), r * w + np.minimum(c + 1, w - 1),
                       np.maximum(r - 1, 0) * w + c, np.minimum(r + 1, h - 1) * w + c))
        zn = np.where(hit[nb], z[nb], z[idx])
        other = zn[np.argmax(np.abs(zn - z[idx]), axis=0), np.arange(idx.size)]
        alpha = rng.random(idx.size).astype(np.float32)
        out = depth.copy()
        out[idx] = z[idx] + alpha * (other - z[idx])
        return out

    def _depth_edges(self, z: np.ndarray, hit: np.ndarray, rel: np.float32) -> np.ndarray:
        """Flat indices of pixels next to a jump of the ideal depth (numpy steps)."""
        h, w = self.height, self.width
        Z = z.reshape(h, w)
        H = hit.reshape(h, w)
        # Jumps between horizontal and vertical neighbours that both have a surface.
        jh = H[:, 1:] & H[:, :-1] & (np.abs(Z[:, 1:] - Z[:, :-1])
                                     > rel * np.minimum(Z[:, 1:], Z[:, :-1]))
        jv = H[1:] & H[:-1] & (np.abs(Z[1:] - Z[:-1]) > rel * np.minimum(Z[1:], Z[:-1]))
        edge = np.zeros((h, w), dtype=bool)
        edge[:, 1:] |= jh
        edge[:, :-1] |= jh
        edge[1:] |= jv
        edge[:-1] |= jv
        return np.flatnonzero(edge)

    def _color(self, rng: np.random.Generator, albedo_rgb: np.ndarray | None,
               cos_i: np.ndarray, hits: RayHits | None = None,
               raycaster: SceneRaycaster | None = None) -> np.ndarray:
        """(h, w, 3) uint8 sRGB colour registered to depth (up to the registration offset),
        from the (3, n) sRGB albedo of the hits.

        Lambertian shading with the light at the camera: linear radiance ~ albedo *
        (ambient + (1 - ambient) cos i) * gain. With sRGB ~ linear^(1/2.2) this is the
        factor shade^(1/2.2) on the sRGB vertex colour, computed once per pixel rather than
        per channel. Per-pixel noise sigma = sqrt(read^2 + shot^2 * shade) (shot noise
        grows as the square root of the light), on 0..1 intensity. Channels are processed
        as rows of a (3, n) array: contiguous loops, ~3x faster than (n, 3) broadcasting.

        With ``albedo_rgb`` None, ``kernels.shade_color`` reads the colour from ``hits`` and
        ``raycaster`` and does everything after the shading factor in one loop.
        """
        p, h, w = self.params, self.height, self.width
        amb = np.float32(p["color_ambient"])
        gain = np.float32(max(0.0, 1.0 + float(p["color_gain_sigma"]) * rng.standard_normal()))
        shade = np.power(gain * (amb + (1 - amb) * cos_i), np.float32(1 / 2.2))
        sr, ss = float(p["color_read_noise"]), float(p["color_shot_noise"])
        dx, dy = p["color_offset_px"]
        if albedo_rgb is None:  # the compiled loop, from the hits and the scene's colours
            if dx != int(dx) or dy != int(dy):
                albedo_rgb = hits.color_planar
            else:
                noisy = sr > 0 or ss > 0
                nb = (np.frombuffer(rng.bytes(3 * h * w), dtype=np.uint8) if noisy
                      else np.zeros(0, np.uint8))
                uniform, fc, off = raycaster.color_tables()
                return kernels.shade_color(
                    shade, hits.mesh_index, hits.triangle, hits.uv, uniform, fc, off, nb,
                    _gauss_table(8), np.float32(sr * sr), np.float32(ss * ss), noisy, h, w,
                    int(dx), int(dy))
        col = albedo_rgb * (np.float32(255.0) * shade)  # (3, n)
        if sr > 0 or ss > 0:
            sig = np.float32(255.0) * np.sqrt(np.float32(sr * sr) + np.float32(ss * ss) * shade)
            noise = standard_normal(rng, col.shape, bits=8)
            noise *= sig
            col += noise
        fractional = dx != int(dx) or dy != int(dy)
        if fractional:  # blend before quantising; integer shifts are exact on uint8
            col = _shift_image(col.reshape(3, h, w).transpose(1, 2, 0), dx, dy)
        col += np.float32(0.5)
        np.clip(col, 0.0, 255.0, out=col)
        if fractional:
            return col.astype(np.uint8)
        u8 = col.astype(np.uint8).reshape(3, h, w)
        out = np.dstack((u8[0], u8[1], u8[2]))  # interleave: 4x faster than a transpose copy
        return out if dx == 0 and dy == 0 else _shift_image(out, dx, dy)


def _shift_image(img: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """``out[v, u] = img[v + dy, u + dx]`` (edges clamped): a colour image registered
    ``(dx, dy)`` pixels off the depth image. Integer offsets are plain slice copies;
    fractional ones add a linear blend along that axis (about 2 ms per axis at 848x480)."""
    out = img
    for axis, s in ((1, float(dx)), (0, float(dy))):
        if s == 0:
            continue
        i0 = int(math.floor(s))
        a = np.float32(s - i0)
        out = _shift_int(out, i0, axis)
        if a > 0:  # float images only (the caller shifts uint8 by whole pixels)
            nxt = _shift_int(out, 1, axis)
            nxt -= out
            nxt *= a
            out = out + nxt
    return out if out is not img else out.copy()


def _shift_int(img: np.ndarray, k: int, axis: int) -> np.ndarray:
    """``out[i] = img[clip(i + k)]`` along ``axis`` (0 or 1)."""
    n = img.shape[axis]
    k = max(-n, min(n, k))
    out = np.empty_like(img)
    src = np.moveaxis(img, axis, 0)
    dst = np.moveaxis(out, axis, 0)
    if k >= 0:
        dst[:n - k] = src[k:]
        dst[n - k:] = src[n - 1]
    else:
        dst[-k:] = src[:n + k]
        dst[:-k] = src[0]
    return out


class D435i(TriangulationSensor):
    """Intel RealSense D435i active stereo (the robotic-ultrasound paper's camera)."""

    name = "d435i"


class PhoXiM(TriangulationSensor):
    """Photoneo PhoXi 3D Scanner M structured light (the wound paper's scanner), with the
    colour of an external RGB camera registered to it."""

    name = "phoxi-m"


SENSORS: dict[str, type[TriangulationSensor]] = {"d435i": D435i, "phoxi-m": PhoXiM}


def get_sensor(name: str, **overrides: Any) -> TriangulationSensor:
    """The sensor model ``name`` with parameters overridden by ``overrides``.

    Raises
    ------
    InputError
        Unknown sensor name (the message lists the valid ones) or unknown parameter.
    """
    try:
        cls = SENSORS[name]
    except KeyError:
        raise InputError(f"unknown sensor {name!r}",
                         hint="valid sensors: " + ", ".join(SENSORS)) from None
    return cls(**overrides)


class SimCamera:
    """A simulated camera: a sensor model rendering a scene (``surfcli.rig.protocols.Camera``).

    Parameters
    ----------
    sensor : TriangulationSensor or str
        A sensor model, or a name for ``get_sensor``.
    raycaster : SceneRaycaster
        The scene, in the robot base frame.
    seed : int
        Seeds the generator of every capture: the same seed and poses give the same frames.
    """

    def __init__(self, sensor: TriangulationSensor | str, raycaster: SceneRaycaster,
                 seed: int = 0):
        self.sensor = get_sensor(sensor) if isinstance(sensor, str) else sensor
        self.raycaster = raycaster
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)
        self.name = self.sensor.name
        self.width, self.height = self.sensor.width, self.sensor.height
        self.K = self.sensor.K
        self.depth_scale = self.sensor.depth_scale

    def capture(self, base_T_cam_true: np.ndarray) -> Frame:
        """Render a frame at the true pose (the rig overwrites ``base_T_cam`` with the
        robot's reported pose)."""
        return self.sensor.render(self.raycaster, base_T_cam_true, self.rng)

    def describe(self) -> dict[str, Any]:
        return {"backend": "sim", "seed": self.seed, **self.sensor.describe()}


#: Switches that turn off one height-dependent effect of a triangulation sensor each
#: (``docs/sensors.md``, "Which effects make the sweep height matter"): parameter overrides,
#: so the defaults (no switch) are the model as it is. Effects that are geometry rather than
#: a sensor parameter (the footprint of the field of view, the curvature seen at a height,
#: occlusion from the reference camera itself) have no switch: the ray cast is them.
ABLATIONS: dict[str, dict[str, Any]] = {
    # the matcher's disparity search range sets MinZ (Intel: f B / 126 = 0.177 m)
    "min_range": {"max_disparity_px": None, "min_range_m": 0.0},
    # depth RMS = z^2 sigma_d / (f B): no disparity noise and no 1/32 px quantisation
    "depth_noise": {"disparity_sigma_px": 0.0, "disparity_step_px": 0.0},
    # dropout rising from 65 to 80 deg incidence: pushed to 90 deg (never)
    "grazing_dropout": {"grazing_start_deg": 89.9, "grazing_max_deg": 90.0},
    # the right imager must see the point (stereo occlusion in folds): not tested
    "occlusion": {"shadow_mode": "none"},
    # mixed depths at discontinuities
    "flying_pixels": {"flying_pixel_rate": 0.0},
}


def ablation_overrides(off: tuple[str, ...] | list[str]) -> dict[str, Any]:
    """The sensor parameter overrides that switch off the effects named in ``off``
    (``ABLATIONS``; ``"all"`` for every one)."""
    names = list(ABLATIONS) if "all" in off else list(off)
    unknown = sorted(set(names) - set(ABLATIONS))
    if unknown:
        raise InputError(f"unknown sensor effect(s) {', '.join(unknown)}",
                         hint="valid: " + ", ".join([*ABLATIONS, "all"]))
    out: dict[str, Any] = {}
    for n in names:
        out.update(ABLATIONS[n])
    return out
