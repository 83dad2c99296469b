"""``adult-leg``: an adult-proportioned lower torso and thighs, built another way than ``leg``.

The RUS job must also work on bodies it was not tuned on: longer and slimmer thighs, a
wider pelvis, and a subject that does not lie where the robot's default placement expects
it. This phantom differs from ``leg`` in every construction step, so that a pipeline that
only works on ``leg``'s mesh shows it:

- **Shape from primitives**, not a super-elliptic torso with a cut V: the pelvis is a
  capsule across the body (hip to hip), the abdomen a rounded box, each thigh a tapered
  capsule (a "round cone": the radius runs linearly from the hip to the knee) from the hip
  joint to the knee; they are joined by polynomial smooth unions (``implicit.smin``: the
  crotch and the inguinal fold are the fillets between thigh and pelvis) and cut flat where
  they rest on the table.
- **Meshed by marching tetrahedra** (``marching_tets.py``, primal, no projection onto the
  surface) instead of surface nets with Newton projection.
- **Placed by offsets**: ``offset_x_m`` (along the table, +x toward the feet) and
  ``offset_y_m`` (across it) move the whole body from the centred position, as a patient who
  lies where they lie.

Frame (scene): table top z = 0, z up, metres; torso at -x, knees toward +x; supine, so the
patient's left is +y (as ``leg``). Without offsets the body's x extent is centred at 0.

``leg_length`` is the pelvis-to-knee length (the pubis to the knee's end, along x);
``torso_width`` the hip width. Ground truth: labels ``torso``, ``leg_left``, ``leg_right``,
``inguinal_left``, ``inguinal_right`` (within 2.5 cm of the fold line), ``contact``;
polylines ``inguinal_fold_{side}`` (the fold line, ASIS to pubic tubercle, on the skin) and
``femoral_artery_{side}`` / ``femoral_vein_{side}`` from 2 cm below the mid-inguinal point
to 0.7 of the thigh, down the anteromedial thigh, 2.0 -> 3.0 cm under the skin (artery) and
3 mm deeper and ~10 degrees medial about the thigh axis (vein): typical adult femoral vessel depths (RUS ref. [6]).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from surfcli.errors import InputError
from surfcli.rig.sim.phantoms.implicit import capsule, rounded_box, smax, smin
from surfcli.rig.sim.phantoms.labels import LABELS, label_names
from surfcli.rig.sim.phantoms.marching_tets import marching_tetrahedra, sample_grid
from surfcli.rig.sim.phantoms.noise import SmoothNoise3D
from surfcli.rig.sim.phantoms.skin import check_tone, skin_colors, skin_material, skin_rgb
from surfcli.rig.sim.phantoms.table import table_mesh
from surfcli.rig.sim.scene import Scene, SceneMesh


@dataclass(frozen=True)
class AdultLegParams:
    """Shape and placement of the adult lower-torso phantom (metres)."""

    leg_length: float = 0.55
    """Pelvis-to-knee length: from the pubis to the end of the knee, along the table."""
    torso_width: float = 0.44
    """Hip width (``leg``'s default torso is 0.36 m)."""
    torso_length: float = 0.30
    """Abdomen length from the pubis toward the umbilicus (the cranial cut)."""
    thigh_radius: float = 0.080
    """Thigh radius at the hip; it tapers linearly to ``knee_radius``."""
    knee_radius: float = 0.050
    """Thigh radius at the knee."""
    leg_gap: float = 0.04
    """Gap between the knees' inner surfaces."""
    offset_x_m: float = 0.0
    """Placement along the table (+x toward the feet) from the centred position."""
    offset_y_m: float = 0.0
    """Placement across the table (+y = the patient's left) from the centred position."""
    skin_tone: float = 0.25
    """0 light .. 1 dark; Fitzpatrick type n is (n - 1) / 5 (``skin.py``)."""
    voxel: float = 0.005
    """Sampling grid of the marching tetrahedra (the RUS pipeline's voxels are 5 mm)."""

    def check(self) -> "AdultLegParams":
        def within(name, lo, hi):
            v = float(getattr(self, name))
            if not np.isfinite(v) or not lo <= v <= hi:
                raise InputError(f"{name.replace('_', '-')} must be in [{lo}, {hi}] m, "
                                 f"got {v}")
        within("leg_length", 0.25, 0.9)
        within("torso_width", 0.25, 0.7)
        within("torso_length", 0.15, 0.5)
        within("thigh_radius", 0.04, 0.15)
        within("knee_radius", 0.03, 0.15)
        within("leg_gap", 0.0, 0.4)
        within("offset_x_m", -0.5, 0.5)
        within("offset_y_m", -0.5, 0.5)
        within("voxel", 0.002, 0.01)
        check_tone(self.skin_tone)
        if self.knee_radius > self.thigh_radius:
            raise InputError("knee-radius must not exceed thigh-radius (the thigh tapers)")
        if 2 * self.thigh_radius + 0.01 > self.torso_width:
            raise InputError(f"thighs of radius {self.thigh_radius} m do not fit a pelvis "
                             f"{self.torso_width} m wide", hint="raise --torso-width")
        return self


class AdultLegBody:
    """The implicit body of ``AdultLegParams`` (scene frame; negative inside)."""

    def __init__(self, p: AdultLegParams):
        self.p = p
        W, L, Lt = p.torso_width, p.leg_length, p.torso_length
        # internal x: the pubis at 0; the body spans [-Lt, L]; centred, then offset
        self.dx = -(L - Lt) / 2 + p.offset_x_m
        self.dy = p.offset_y_m
        self.torso_h = 0.42 * W                      # abdomen height above the table
        # thigh axes at the hip: the inner thighs touch and overlap in the crotch (soft
        # tissue pressed together), so the valley between them rises toward the pelvis
        self.hip_y = 0.75 * p.thigh_radius
        self.knee_y = p.leg_gap / 2 + p.knee_radius
        self.hip = lambda side: np.array([-0.03, side * self.hip_y, 0.8 * p.thigh_radius])
        self.knee = lambda side: np.array([L - p.knee_radius, side * self.knee_y,
                                           0.8 * p.knee_radius])
        # the inguinal ligament: pubic tubercle 2.5 cm off the midline at the pubis, ASIS
        # lateral (0.42 of the hip width) and 10 cm cranial
        self.y_pt, self.y_asis, self.dx_asis = 0.025, 0.42 * W, -0.10

    def to_internal(self, p: np.ndarray) -> np.ndarray:
        return p - np.array([self.dx, self.dy, 0.0])

    def to_scene(self, q: np.ndarray) -> np.ndarray:
        return q + np.array([self.dx, self.dy, 0.0])

    def thigh(self, q: np.ndarray, side: int) -> np.ndarray:
        """Tapered capsule hip -> knee (radius linear in the projection parameter)."""
        a, b = self.hip(side), self.knee(side)
        ab = b - a
        t = np.clip((q - a) @ ab / (ab @ ab), 0.0, 1.0)
        r = self.p.thigh_radius + t * (self.p.knee_radius - self.p.thigh_radius)
        return np.linalg.norm(q - a - t[:, None] * ab, axis=1) - r

    def torso(self, q: np.ndarray) -> np.ndarray:
        p = self.p
        W, H = p.torso_width, self.torso_h
        r_pelvis = 0.5 * H
        pelvis = capsule(q, (-0.07, -(W / 2 - r_pelvis), 0.45 * H),
                         (-0.07, W / 2 - r_pelvis, 0.45 * H), r_pelvis)
        abdomen = rounded_box(q, (-(p.torso_length + 0.07) / 2, 0.0, 0.5 * H),
                              ((p.torso_length - 0.07) / 2, W / 2, 0.5 * H), 0.07)
        return smin(pelvis, abdomen, 0.05)

    def sdf(self, p: np.ndarray) -> np.ndarray:
        q = self.to_internal(np.asarray(p, float))
        legs = smin(self.thigh(q, 1), self.thigh(q, -1), 0.015)
        f = smin(self.torso(q), legs, 0.04)
        f = smax(f, -q[:, 0] - self.p.torso_length, 0.02)     # cranial cut (umbilicus)
        return smax(f, -q[:, 2], 0.006)                       # resting on the table

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        p = self.p
        half_y = max(p.torso_width / 2, self.knee_y + p.knee_radius) + 0.03
        lo = np.array([-p.torso_length - 0.03, -half_y, -0.5 * p.voxel])
        hi = np.array([p.leg_length + 0.03, half_y, max(self.torso_h, 2 * p.thigh_radius)
                       + 0.03])
        return self.to_scene(lo), self.to_scene(hi)

    def ligament_xy(self, side: int, n: int = 40) -> np.ndarray:
        """(n, 2) scene (x, y) of the inguinal fold line, ASIS to pubic tubercle."""
        y = np.linspace(self.y_asis, self.y_pt, n)
        x = self.dx_asis * (y - self.y_pt) / (self.y_asis - self.y_pt)
        return np.column_stack((x + self.dx, side * y + self.dy))


def _ray_to_skin(sdf, origin: np.ndarray, d: np.ndarray, t_max: float = 0.3,
                 step: float = 0.002) -> np.ndarray:
    """Distance (n,) along unit rays ``d`` from inside points ``origin`` to the skin: the
    first sign change on a ``step`` grid, refined by bisection (vectorised over rays)."""
    ts = np.arange(0.0, t_max + step, step)
    f = sdf((origin[:, None] + ts[None, :, None] * d[:, None]).reshape(-1, 3))
    f = f.reshape(len(origin), len(ts))
    k = np.argmax(f > 0, axis=1)
    if np.any(k == 0) or np.any(f[np.arange(len(origin)), k] <= 0):
        raise RuntimeError("a vessel ray found no skin")
    lo, hi = ts[k - 1], ts[k]
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        inside = sdf(origin + mid[:, None] * d) <= 0
        lo, hi = np.where(inside, mid, lo), np.where(inside, hi, mid)
    return 0.5 * (lo + hi)


def _vessels(b: AdultLegBody, side: int, n: int = 60) -> dict[str, np.ndarray]:
    """Femoral artery and vein centrelines (n, 3) of one thigh, scene frame."""
    a, k = b.hip(side), b.knee(side)
    x0 = b.dx_asis / 2 + 0.02                         # 2 cm caudal of the mid-inguinal point
    x1 = 0.7 * b.p.leg_length
    s = np.linspace(0.0, 1.0, n)
    x = x0 + s * (x1 - x0)
    t = (x - a[0]) / (k[0] - a[0])
    axis = a + np.clip(t, 0, 1)[:, None] * (k - a)
    axis[:, 0] = x
    out = {}
    name = "left" if side > 0 else "right"
    for vessel, phi_deg, extra in (("artery", 15 + 30 * s, 0.0), ("vein", 25 + 30 * s, 0.003)):
        phi = np.radians(phi_deg)                      # from straight up toward medial
        d = np.column_stack((np.zeros(n), -side * np.sin(phi), np.cos(phi)))
        origin = b.to_scene(axis)
        depth = 0.020 + 0.010 * s + extra
        t_skin = _ray_to_skin(b.sdf, origin, d)
        out[f"femoral_{vessel}_{name}"] = origin + (t_skin - depth)[:, None] * d
    return out


def _labels(b: AdultLegBody, v: np.ndarray) -> np.ndarray:
    from scipy.spatial import cKDTree

    q = b.to_internal(v)
    lab = np.where(q[:, 1] > 0, LABELS["leg_left"], LABELS["leg_right"]).astype(np.int32)
    y = np.abs(q[:, 1])
    x_fold = b.dx_asis * np.clip((y - b.y_pt) / (b.y_asis - b.y_pt), 0.0, 1.0)
    lab[q[:, 0] < x_fold] = LABELS["torso"]
    for side, name in ((1, "inguinal_left"), (-1, "inguinal_right")):
        d, _ = cKDTree(b.ligament_xy(side, 200)).query(v[:, :2], workers=-1)
        lab[(d < 0.025) & (q[:, 2] > 0.02)] = LABELS[name]
    lab[q[:, 2] < 0.002] = LABELS["contact"]
    return lab


def make_adult_leg(seed: int = 0, **params) -> Scene:
    """The adult lower torso and thighs (module docstring).

    Parameters
    ----------
    seed : int
        Drives the skin-colour noise; the shape and placement are set by ``params`` alone.
    **params
        Fields of ``AdultLegParams``.
    """
    p = AdultLegParams(**params).check()
    rng = np.random.default_rng(seed)
    b = AdultLegBody(p)
    lo, hi = b.bounds()
    xs, ys, zs = (lo[i] + p.voxel * np.arange(int(np.ceil((hi[i] - lo[i]) / p.voxel)) + 1)
                  for i in range(3))
    v, t = marching_tetrahedra(sample_grid(b.sdf, xs, ys, zs), xs, ys, zs)
    labels = _labels(b, v)
    colors = skin_colors(skin_rgb(p.skin_tone), v, SmoothNoise3D(rng, (0.05, 0.30)),
                         SmoothNoise3D(rng, (0.04, 0.20)))
    skin = SceneMesh("skin", "subject", v, t, colors, labels, skin_material(p.skin_tone))
    from surfcli.rig.sim.phantoms.surface_query import TopHeight

    top = TopHeight([(v, t)])
    polylines: dict[str, np.ndarray] = {}
    for side, name in ((1, "left"), (-1, "right")):
        xy = b.ligament_xy(side)
        polylines[f"inguinal_fold_{name}"] = np.column_stack((xy, top(xy)))
        polylines.update(_vessels(b, side))
    gen = {"kind": "adult-leg", "seed": int(seed), "params": asdict(p),
           "frame_notes": "patient supine, torso at -x, knees toward +x, patient's left = +y",
           "ground_truth": {"vessel_depth_m": {"artery": [0.020, 0.030],
                                               "vein": [0.023, 0.033]},
                            "pubis_x_m": float(b.dx), "midline_y_m": float(b.dy)}}
    meshes = [table_mesh(v.min(axis=0), v.max(axis=0)), skin]
    return Scene(f"adult-leg-seed{seed}", meshes, label_names(*[m.labels for m in meshes]),
                 polylines, gen)
