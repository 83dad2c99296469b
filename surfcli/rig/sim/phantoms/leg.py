"""``leg``: a lower torso with both thighs, supine on the table (RUS §III-A, §IV).

Stands in for the BPF1500-HP lower-torso femoral-access ultrasound training model the RUS
paper scans: lower abdomen and pelvis, both thighs, the inguinal folds where the scan
starts (§III-H: "start at the inguinal fold and scan along the inner regions of the leg
bifurcation along the left leg"), and the femoral vessels the ultrasound trajectory is meant
to follow (Fig. 11).

Frame (scene): table top z = 0, z up, metres. The body's long axis is x: the torso at -x,
the thighs toward +x (the feet), the body's x extent centred at 0. Supine, face up: the
patient's **left is +y** (right = anterior × superior = z × (-x) = -y), so medial is toward
y = 0 on both sides.

Body (an implicit surface, ``implicit.py``):

- Torso: a super-elliptic cross-section (exponent 2.6, flat sides like a supine abdomen)
  ``torso_size`` wide and half as high, domed along x and lower toward the pubis; its caudal
  border is the V of the two inguinal ligaments, from the anterior superior iliac spine
  (ASIS, lateral and cranial) to the pubic tubercle (medial and caudal), ~16 cm long.
- Thighs: elliptical cross-sections, 1.12 × 0.88 of ``thigh_radius`` (wider than high,
  as a relaxed supine thigh) with the centre at 0.78 of the half-height, so the bottom is
  cut by the table: flattened where it rests. They taper linearly to 0.72 of the proximal
  radius at the distal cut ``leg_length`` beyond the pubis and splay so the inner surfaces
  are ``leg_spread`` apart at the distal end; proximally they meet in the crotch.
- Smooth unions (3–3.5 cm blend) make the crotch and the inguinal fold; a 5 mm deep, ~2 cm
  wide groove along each inguinal ligament makes the fold a visible crease.

Ground truth: per-vertex labels ``torso``, ``leg_left``, ``leg_right``, ``inguinal_left``,
``inguinal_right`` (within 2.5 cm of the fold), ``contact`` (resting on the table); polylines
``inguinal_fold_{left,right}`` (on the skin along the ligament, ASIS to pubic tubercle) and
``femoral_artery_{side}`` / ``femoral_vein_{side}`` centrelines from just below the
ligament's midpoint (the mid-inguinal point, where the artery leaves the pelvis) down the
anteromedial thigh, turning medially toward the adductor canal, 1.8 → 3.2 cm under the
skin (artery) and 3 mm deeper (vein), the vein medial to the artery (the "NAVEL" order,
lateral to medial: nerve, artery, vein). These depths are typical of adult femoral vessels
in ultrasound-guided access (RUS ref. [6]); the phantom only needs them in 1.5–4 cm.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from surfcli import cores
from surfcli.errors import InputError
from surfcli.rig.sim.phantoms import occluders as occ
from surfcli.rig.sim.phantoms.implicit import (gradient, graded_axis, mesh_implicit, smax, smin,
                                               smoothstep)
from surfcli.rig.sim.phantoms.labels import LABELS, label_names
from surfcli.rig.sim.phantoms.noise import SmoothNoise3D
from surfcli.rig.sim.phantoms.skin import check_tone, skin_colors, skin_material, skin_rgb
from surfcli.rig.sim.phantoms.table import table_mesh
from surfcli.rig.sim.scene import Scene, SceneMesh


@dataclass(frozen=True)
class LegParams:
    """Shape of the lower-torso phantom (metres)."""

    thigh_radius: float = 0.085
    """Mean proximal thigh radius; an adult thigh root is ~55 cm around (r ≈ 8.5–9 cm)."""
    leg_length: float = 0.40
    """Thigh length from the pubis to the distal cut (the training model ends above the knee)."""
    leg_spread: float = 0.05
    """Gap between the thighs' inner surfaces at the distal end; 0 = touching."""
    torso_size: float = 0.36
    """Hip width; the torso is 0.75 of this long (umbilicus to pubis) and half of it high."""
    skin_tone: float = 0.25
    """0 light .. 1 dark; Fitzpatrick type n is (n - 1) / 5 (``skin.py``)."""
    occluders: tuple[str, ...] = ()
    """Any of ``occluders.OCCLUDERS`` (RUS Fig. 8): drape, hand, tube, blood."""
    voxel: float = 0.004
    """Meshing grid spacing: skin vertices ~4 mm apart (the RUS pipeline downsamples to
    5 mm voxels, §III-C, so finer skin adds nothing but triangles)."""

    def check(self) -> "LegParams":
        def positive(name, lo, hi):
            v = float(getattr(self, name))
            if not np.isfinite(v) or not lo <= v <= hi:
                raise InputError(f"{name.replace('_', '-')} must be in [{lo}, {hi}] m, got {v}")
        positive("thigh_radius", 0.03, 0.2)
        positive("leg_length", 0.15, 1.0)
        positive("torso_size", 0.2, 0.7)
        positive("voxel", 0.0015, 0.01)
        if not np.isfinite(self.leg_spread) or self.leg_spread < 0:
            raise InputError(f"leg-spread {self.leg_spread} m < 0: the legs would overlap",
                             hint="use 0 for touching thighs")
        if self.leg_spread > 0.5:
            raise InputError(f"leg-spread must be at most 0.5 m, got {self.leg_spread}")
        check_tone(self.skin_tone)
        occ.check_names(self.occluders)
        g = LegGeometry(self)
        if g.y_groin + g.a0 > 0.575 * self.torso_size:
            raise InputError(
                f"thighs of radius {self.thigh_radius} m are wider than a torso of size "
                f"{self.torso_size} m", hint="lower --thigh-radius or raise --torso-size")
        return self


class LegGeometry:
    """Derived dimensions and the implicit body of a ``LegParams``.

    Internally x is measured from the pubis (``x_pub = 0``); ``shift`` moves the body so its
    x extent is centred at the scene origin. All public positions are in the scene frame.
    """

    def __init__(self, p: LegParams):
        self.p = p
        R, W, L = p.thigh_radius, p.torso_size, p.leg_length
        self.a0, self.b0 = 1.12 * R, 0.88 * R          # proximal semi-axes (y, z)
        self.taper_end = 0.72
        self.torso_len = 0.75 * W
        self.torso_h = 0.5 * W
        # thigh centres: proximal ones overlap by 40 % of a semi-axis (they meet in the crotch)
        self.y_groin = 0.8 * self.a0
        self.y_distal = p.leg_spread / 2 + self.taper_end * self.a0
        # the inguinal ligament: pubic tubercle 2.5 cm off the midline at the pubis, ASIS
        # lateral and 10 cm cranial
        self.y_pt, self.y_asis = 0.025, 0.42 * W
        self.dx_asis = -0.10
        self.shift = -(L - self.torso_len) / 2      # scene x = internal x + shift
        self.x_end = L

    # -- positions (internal x) ---------------------------------------------------------
    def taper(self, x):
        return 1.0 - (1.0 - self.taper_end) * np.clip(x / self.x_end, 0.0, 1.0)

    def thigh_center(self, x, side: int):
        """(y, z) of the thigh axis at internal x; side +1 left (+y), -1 right."""
        s = np.clip(x / self.x_end, 0.0, 1.0)
        y = self.y_groin + s * (self.y_distal - self.y_groin)
        return side * y, 0.78 * self.b0 * self.taper(x)

    def x_inguinal(self, y):
        """Internal x of the inguinal ligament (the torso's caudal border) at lateral y."""
        t = np.clip((np.abs(y) - self.y_pt) / (self.y_asis - self.y_pt), 0.0, 1.0)
        return self.dx_asis * t

    def ligament_xy(self, side: int, n: int = 40) -> np.ndarray:
        """(n, 2) internal (x, y) from the ASIS to the pubic tubercle."""
        y = np.linspace(self.y_asis, self.y_pt, n)
        return np.column_stack((self.x_inguinal(y), side * y))

    # -- the implicit body ------------------------------------------------------------
    def _torso(self, x, y, z):
        W, H = self.p.torso_size, self.torso_h
        # domed abdomen, lower toward the pubis (the mons is lower than the belly)
        h = H * (1.0 - 0.22 * smoothstep(x, -0.12, 0.0)) * (0.93 + 0.07 * np.cos(
            np.pi * np.clip((x + self.torso_len / 2) / self.torso_len, -1, 1)))
        zc, hz, hy = 0.35 * h, 0.65 * h, W / 2
        pexp = 2.6
        r = (np.abs(y / hy) ** pexp + np.abs((z - zc) / hz) ** pexp) ** (1 / pexp)
        f = (r - 1.0) * np.minimum(hy, hz)
        f = smax(f, -self.torso_len - x, 0.03)                 # cranial cut (umbilicus)
        ang = np.arctan2(-self.dx_asis, self.y_asis - self.y_pt)
        f = smax(f, (x - self.x_inguinal(y)) * np.sin(ang), 0.03)  # caudal: the ligaments
        return f

    def _thigh(self, x, y, z, side):
        yc, zc = self.thigh_center(x, side)
        tp = self.taper(x)
        a, b = self.a0 * tp, self.b0 * tp
        q = np.sqrt(((y - yc) / a) ** 2 + ((z - zc) / b) ** 2)
        f = (q - 1.0) * b
        f = smax(f, x - self.x_end, 0.012)                     # distal cut
        return smax(f, (self.dx_asis - 0.06) - x, 0.01)         # hidden inside the torso

    def groove(self, x, y, z):
        """Inguinal crease depth field: 5 mm along the ligament, Gaussian ~2 cm wide."""
        d = np.full(x.shape, np.inf)
        for side in (1, -1):
            seg = self.ligament_xy(side, 2)
            a, b = seg[0], seg[1]
            ab = b - a
            t = np.clip(((x - a[0]) * ab[0] + (y - a[1]) * ab[1]) / (ab @ ab), 0, 1)
            d = np.minimum(d, np.hypot(x - a[0] - t * ab[0], y - a[1] - t * ab[1]))
        return 0.005 * np.exp(-(d / 0.011) ** 2) * smoothstep(z, 0.03, 0.07)

    def sdf(self, p: np.ndarray) -> np.ndarray:
        """Body function at scene points (n, 3): negative inside."""
        x, y, z = p[:, 0] - self.shift, p[:, 1], p[:, 2]
        legs = smin(self._thigh(x, y, z, 1), self._thigh(x, y, z, -1), 0.03)
        f = smin(self._torso(x, y, z), legs, 0.035) + self.groove(x, y, z)
        return smax(f, -z, 0.008)                              # resting on the table

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        half_y = max(self.p.torso_size / 2, self.y_distal + self.taper_end * self.a0,
                     self.y_groin + self.a0) + 0.03
        lo = np.array([-self.torso_len + self.shift - 0.03, -half_y, -0.5 * self.p.voxel])
        hi = np.array([self.x_end + self.shift + 0.03, half_y,
                       max(self.torso_h, 2 * self.b0) + 0.03])
        return lo, hi


def _first_crossing(sdf, origin: np.ndarray, direction: np.ndarray, t_max: float,
                    step: float = 0.002) -> np.ndarray:
    """Distance along each ray (n,) from inside ``origin`` (n, 3) to the first zero of
    ``sdf``: march in ``step`` then bisect (vectorised over rays)."""
    ts = np.arange(0.0, t_max + step, step)
    pts = origin[:, None, :] + ts[None, :, None] * direction[:, None, :]
    f = sdf(pts.reshape(-1, 3)).reshape(len(origin), len(ts))
    first = np.argmax(f > 0, axis=1)
    if np.any(f[np.arange(len(origin)), first] <= 0) or np.any(first == 0):
        raise RuntimeError("ray found no skin crossing")
    lo, hi = ts[first - 1], ts[first]
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        inside = sdf(origin + mid[:, None] * direction) <= 0
        lo, hi = np.where(inside, mid, lo), np.where(inside, hi, mid)
    return 0.5 * (lo + hi)


def _vessels(g: LegGeometry, side: int, n: int = 60) -> dict[str, np.ndarray]:
    """Femoral artery and vein centrelines (n, 3) of one leg, scene frame."""
    y_mid = side * 0.5 * (g.y_pt + g.y_asis)          # mid-inguinal point
    x0 = g.x_inguinal(y_mid) + 0.02                   # just caudal of the ligament
    x1 = 0.8 * g.x_end                                # toward the adductor canal
    s = np.linspace(0.0, 1.0, n)
    x = x0 + s * (x1 - x0)
    yc, zc = g.thigh_center(x, side)
    out = {}
    # angle from straight up, toward medial: anterior at the groin, medial distally
    for name, phi_deg, extra in (("artery", 12 + 38 * s, 0.0), ("vein", 28 + 38 * s, 0.003)):
        phi = np.radians(phi_deg)
        d = np.column_stack((np.zeros(n), -side * np.sin(phi), np.cos(phi)))  # (y, z) plane
        origin = np.column_stack((x + g.shift, yc, zc))
        t = _first_crossing(g.sdf, origin, d, 0.3)
        skin = origin + t[:, None] * d
        _, grad = gradient(g.sdf, skin)
        normal = grad / np.linalg.norm(grad, axis=1, keepdims=True)
        depth = 0.018 + 0.014 * s + extra
        out[f"femoral_{name}_{'left' if side > 0 else 'right'}"] = skin - depth[:, None] * normal
    return out


def _labels(g: LegGeometry, v: np.ndarray) -> np.ndarray:
    x, y, z = v[:, 0] - g.shift, v[:, 1], v[:, 2]
    lab = np.where(y > 0, LABELS["leg_left"], LABELS["leg_right"]).astype(np.int32)
    lab[x < g.x_inguinal(y)] = LABELS["torso"]
    for side, name in ((1, "inguinal_left"), (-1, "inguinal_right")):
        seg = g.ligament_xy(side, 200)
        d = _dist_to_polyline_xy(np.column_stack((x, y)), seg)
        lab[(d < 0.025) & (z > 0.02)] = LABELS[name]
    lab[z < 0.002] = LABELS["contact"]
    return lab


def _dist_to_polyline_xy(q: np.ndarray, poly: np.ndarray) -> np.ndarray:
    from scipy.spatial import cKDTree

    d, _ = cKDTree(poly).query(q, workers=cores.scipy_workers())
    return d


def make_leg(seed: int = 0, **params) -> Scene:
    """Lower torso with two thighs, supine (see the module docstring).

    Parameters
    ----------
    seed : int
        Drives the skin-colour noise and the occluders' placement and shape; the body shape
        is set by ``params`` alone.
    **params
        Fields of ``LegParams``.

    Returns
    -------
    Scene
        Meshes ``table``, ``skin`` (subject) and one per occluder; labels; polylines
        ``inguinal_fold_*``, ``femoral_artery_*``, ``femoral_vein_*``.
    """
    if "occluders" in params and params["occluders"] is not None:
        params["occluders"] = tuple(params["occluders"])
    p = LegParams(**params).check()
    rng = np.random.default_rng(seed)
    g = LegGeometry(p)
    lo, hi = g.bounds()
    xs, ys, zs = (graded_axis(lo[i], hi[i], p.voxel) for i in range(3))
    v, t = mesh_implicit(g.sdf, xs, ys, zs)
    labels = _labels(g, v)
    # colour: smooth brightness/redness variation; the groin and the crease a little darker
    # and redder (as on the moulded phantom and on real skin)
    noise_l = SmoothNoise3D(rng, (0.05, 0.30))
    noise_r = SmoothNoise3D(rng, (0.04, 0.20))
    colors = skin_colors(skin_rgb(p.skin_tone), v, noise_l, noise_r)
    crease = g.groove(v[:, 0] - g.shift, v[:, 1], v[:, 2]) / 0.005
    colors *= (1.0 - 0.12 * crease)[:, None].astype(np.float32)
    skin = SceneMesh("skin", "subject", v, t, colors, labels, skin_material(p.skin_tone))

    polylines: dict[str, np.ndarray] = {}
    from surfcli.rig.sim.phantoms.surface_query import TopHeight

    top = TopHeight([(v, t)])
    for side, name in ((1, "left"), (-1, "right")):
        xy = g.ligament_xy(side) + [g.shift, 0.0]
        polylines[f"inguinal_fold_{name}"] = np.column_stack((xy, top(xy)))
        polylines.update(_vessels(g, side))

    meshes = [skin]
    meshes += occ.make_occluders(p.occluders, g, top, rng)
    lo_s, hi_s = v.min(axis=0), v.max(axis=0)
    meshes.insert(0, table_mesh(lo_s, hi_s))
    gen = {"kind": "leg", "seed": int(seed),
           "params": {k: (list(val) if isinstance(val, tuple) else val)
                      for k, val in asdict(p).items()},
           "frame_notes": "patient supine, torso at -x, feet toward +x, patient's left = +y",
           "ground_truth": {"vessel_depth_m": {"artery": [0.018, 0.032],
                                               "vein": [0.021, 0.035]}}}
    return Scene(f"leg-seed{seed}", meshes, label_names(*[m.labels for m in meshes]),
                 polylines, gen)
