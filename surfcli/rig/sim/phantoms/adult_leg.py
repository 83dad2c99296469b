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

Bodies of other postures and habitus (all default to 0 / the shape above):

- ``hip_flexion_deg`` / ``hip_abduction_deg``: each thigh turned about its hip joint, the knee
  raised off the table (flexion) and moved away from the midline (abduction);
- ``panniculus_m``: an abdominal apron (a flattened ellipsoid joined smoothly to the abdomen,
  with a hard crease where it lies on the thighs) overhanging the inguinal fold by this much
  caudal of the pubis, hiding the fold from a camera above;
- ``vessel_course = "marking"``: the femoral vessels follow the body's own surface marking, the
  upper two thirds of the line from the mid-inguinal point (midway between the ASIS and the
  pubic symphysis, on the fold) to the adductor tubercle (the medial side of the distal femur,
  at the knee), displaced across the thigh by ``vessel_offset_m`` at the mid-inguinal point
  growing by ``vessel_drift_m`` per 20 cm along the line (+ lateral, - medial): an artery that
  does not lie under the marking, as on real patients. ``asis_y_m`` places the ASIS (default
  0.42 of the hip width off the midline).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from surfcli import cores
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
    hip_flexion_deg: float = 0.0
    """Each thigh raised about its hip joint (knee off the table), degrees."""
    hip_abduction_deg: float = 0.0
    """Each thigh turned about its hip joint away from the midline, degrees."""
    panniculus_m: float = 0.0
    """How far an abdominal apron overhangs the inguinal fold caudal of the pubis (0: none)."""
    asis_y_m: float | None = None
    """ASIS offset from the midline (default 0.42 of ``torso_width``)."""
    vessel_course: str = "thigh"
    """``thigh`` (15-45 deg medial about the thigh axis, see above) or ``marking`` (the
    surface marking, displaced by ``vessel_offset_m`` and ``vessel_drift_m``)."""
    vessel_offset_m: float = 0.0
    """``marking``: the artery's offset across the thigh from the marking at the mid-inguinal
    point (+ lateral, - medial)."""
    vessel_drift_m: float = 0.0
    """``marking``: the change of that offset per 20 cm along the marking."""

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
        within("vessel_offset_m", -0.04, 0.04)
        within("vessel_drift_m", -0.04, 0.04)
        within("panniculus_m", 0.0, 0.15)
        for name in ("hip_flexion_deg", "hip_abduction_deg"):
            v = float(getattr(self, name))
            if not np.isfinite(v) or not 0.0 <= v <= 35.0:
                raise InputError(f"{name.replace('_', '-')} must be in [0, 35] deg, got {v}")
        if self.asis_y_m is not None and not (self.thigh_radius <= float(self.asis_y_m)
                                              <= self.torso_width / 2):
            raise InputError(f"asis-y-m must lie between the thigh radius and half the hip "
                             f"width, got {self.asis_y_m}")
        if self.vessel_course not in ("thigh", "marking"):
            raise InputError(f"unknown vessel-course {self.vessel_course!r}",
                             hint="valid: thigh, marking")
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
        self.knee = lambda side: self._turned_knee(side)
        # the inguinal ligament: pubic tubercle 2.5 cm off the midline at the pubis, ASIS
        # lateral (0.42 of the hip width unless given) and 10 cm cranial
        self.y_pt, self.dx_asis = 0.025, -0.10
        self.y_asis = 0.42 * W if p.asis_y_m is None else float(p.asis_y_m)

    def _turned_knee(self, side: int) -> np.ndarray:
        """The knee centre: the straight thigh turned about the hip by the abduction (about
        z, away from the midline) and the flexion (about the hip's transverse axis, up)."""
        p = self.p
        hip = np.array([-0.03, side * self.hip_y, 0.8 * p.thigh_radius])
        knee = np.array([p.leg_length - p.knee_radius, side * self.knee_y, 0.8 * p.knee_radius])
        d = knee - hip
        a, f = np.radians(p.hip_abduction_deg), np.radians(p.hip_flexion_deg)
        if a == 0.0 and f == 0.0:
            return knee
        ca, sa = np.cos(a), np.sin(a)
        d = np.array([ca * d[0] - side * sa * d[1], side * sa * d[0] + ca * d[1], d[2]])
        horiz = np.hypot(d[0], d[1])
        h = horiz * np.cos(f) - d[2] * np.sin(f)
        d = np.array([d[0] / horiz * h, d[1] / horiz * h, horiz * np.sin(f) + d[2] * np.cos(f)])
        return hip + d

    def pannus(self, q: np.ndarray) -> np.ndarray:
        """The abdominal apron: a flattened ellipsoid (approximate distance) whose caudal
        edge reaches ``panniculus_m`` beyond the pubis at the height of the thighs' tops."""
        p = self.p
        ax, ay, az = 0.14 + 0.5 * p.panniculus_m, 0.42 * p.torso_width, 0.34 * self.torso_h
        c = np.array([p.panniculus_m - ax, 0.0, 0.55 * self.torso_h + 0.2 * p.thigh_radius])
        e = (q - c) / np.array([ax, ay, az])
        return (np.linalg.norm(e, axis=1) - 1.0) * min(ax, ay, az)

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

    def sdf(self, p: np.ndarray, pannus: bool = True) -> np.ndarray:
        """Signed distance (approximate); ``pannus=False``: the body without the apron (the
        skin of the groin and thighs under it)."""
        q = self.to_internal(np.asarray(p, float))
        legs = smin(self.thigh(q, 1), self.thigh(q, -1), 0.015)
        torso = self.torso(q)
        f = smin(torso, legs, 0.04)
        if pannus and self.p.panniculus_m > 0:
            # joined smoothly to the abdomen, but a hard union with the thighs: the crease
            # under the apron is not filled in
            f = np.minimum(f, smin(torso, self.pannus(q), 0.04))
        f = smax(f, -q[:, 0] - self.p.torso_length, 0.02)     # cranial cut (umbilicus)
        return smax(f, -q[:, 2], 0.006)                       # resting on the table

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        p = self.p
        k = self.knee(1)
        half_y = max(p.torso_width / 2, k[1] + p.knee_radius) + 0.03
        lo = np.array([-p.torso_length - 0.03, -half_y, -0.5 * p.voxel])
        hi = np.array([max(p.leg_length, k[0] + p.knee_radius) + 0.03, half_y,
                       max(self.torso_h, 2 * p.thigh_radius, k[2] + p.knee_radius) + 0.03])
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


def _marking_vessels(b: AdultLegBody, side: int, n: int = 60) -> dict[str, np.ndarray]:
    """Femoral artery and vein centrelines (n, 3) along the surface marking (module doc).

    The marking runs in the table plane from the mid-inguinal point (midway between the
    ASIS and the pubic symphysis) to the adductor tubercle (the knee centre moved medially by
    0.9 of the knee radius); its upper two thirds, from 2 cm below the mid-inguinal point,
    carry the artery. At each point the artery lies ``depth`` under the skin of the body
    without the apron, on the ray from the thigh axis to the skin point above the marking
    displaced across the thigh by the offset; the vein 12 -> 6 mm medial of it (the femoral
    vein lies medial of the artery at the fold and turns behind it distally), 3 -> 8 mm
    deeper."""
    p = b.p
    mip = np.array([b.dx_asis / 2, side * b.y_asis / 2])
    k = b.knee(side)
    at = np.array([k[0], k[1] - side * 0.9 * p.knee_radius])
    span = np.linalg.norm(at - mip)
    along = (at - mip) / span
    across = side * np.array([-along[1], along[0]])     # + = lateral (away from the midline)
    d0 = 0.02 + np.linspace(0.0, 1.0, n) * (2 / 3 * span - 0.02)
    out = {}
    name = "left" if side > 0 else "right"
    a, kn = b.hip(side), b.knee(side)
    for vessel, dy, dz in (("artery", np.zeros(n), np.zeros(n)),
                           ("vein", -(0.012 - 0.006 * d0 / d0[-1]), 0.003 + 0.005 * d0 / d0[-1])):
        off = p.vessel_offset_m + p.vessel_drift_m * d0 / 0.2 + dy
        xy = mip + d0[:, None] * along + off[:, None] * across
        # the thigh axis point at the same distance along the thigh (clamped to its ends)
        t = np.clip((xy[:, 0] - a[0]) / (kn[0] - a[0]), 0.0, 1.0)
        axis = a + t[:, None] * (kn - a)
        top = np.column_stack((xy, np.full(n, axis[:, 2].max() + 0.3)))
        down = np.tile([0.0, 0.0, -1.0], (n, 1))
        sdf = lambda x: b.sdf(b.to_scene(x), pannus=False)
        t_top = _ray_to_skin(lambda x: -sdf(x), top, down, t_max=0.6)  # skin seen from above
        skin = top + t_top[:, None] * down
        d = skin - axis
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        depth = 0.020 + 0.010 * d0 / d0[-1] + dz
        out[f"femoral_{vessel}_{name}"] = b.to_scene(skin - depth[:, None] * d)
    return out


def _vessels(b: AdultLegBody, side: int, n: int = 60) -> dict[str, np.ndarray]:
    """Femoral artery and vein centrelines (n, 3) of one thigh, scene frame."""
    if b.p.vessel_course == "marking":
        return _marking_vessels(b, side, n)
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
        d, _ = cKDTree(b.ligament_xy(side, 200)).query(v[:, :2], workers=cores.scipy_workers())
        lab[(d < 0.025) & (q[:, 2] > 0.02)] = LABELS[name]
    if b.p.panniculus_m > 0:  # the apron is abdomen, also where it lies over the fold
        lab[b.sdf(v, pannus=False) > 0.002] = LABELS["torso"]
    lab[q[:, 2] < 0.002] = LABELS["contact"]
    return lab


BODIES: dict[str, dict] = {
    "adult-leg-stocky": dict(leg_length=0.48, torso_width=0.50, thigh_radius=0.10,
                             knee_radius=0.055, leg_gap=0.02, asis_y_m=0.145,
                             vessel_course="marking", vessel_offset_m=-0.006,
                             vessel_drift_m=-0.008),
    "adult-leg-slim": dict(leg_length=0.62, torso_width=0.38, thigh_radius=0.065,
                           knee_radius=0.045, leg_gap=0.06, asis_y_m=0.11,
                           vessel_course="marking", vessel_offset_m=0.004,
                           vessel_drift_m=0.008),
    "adult-leg-flexed": dict(hip_flexion_deg=15.0, hip_abduction_deg=15.0, asis_y_m=0.12,
                             vessel_course="marking", vessel_offset_m=0.004,
                             vessel_drift_m=0.010),
    "adult-leg-pannus": dict(panniculus_m=0.06, torso_width=0.50, thigh_radius=0.095,
                             knee_radius=0.055, asis_y_m=0.13, vessel_course="marking",
                             vessel_offset_m=-0.006, vessel_drift_m=0.010),
}
"""Named adult-leg bodies for the suite (``PHANTOMS``): other thigh proportions (stocky,
slim), a flexed and abducted hip, an abdominal apron over the fold; each with vessels off
its surface marking (``vessel_offset_m`` at the fold, ``vessel_drift_m`` per 20 cm)."""


def body_maker(kind: str):
    """The generator of the named body ``kind``: ``make_adult_leg`` with its parameters
    (any of which a caller may still override)."""
    preset = BODIES[kind]

    def make(seed: int = 0, **params) -> Scene:
        scene = make_adult_leg(seed, **{**preset, **params})
        scene.name = f"{kind}-seed{seed}"
        scene.generator["kind"] = kind
        return scene

    make.__name__ = "make_" + kind.replace("-", "_")
    make.__doc__ = f"The ``{kind}`` body: ``make_adult_leg`` with {preset}."
    return make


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
        if p.panniculus_m > 0:  # the fold lies under the apron: on the body without it
            start = np.column_stack((xy, np.full(len(xy), hi[2] + 0.05)))
            down = np.tile([0.0, 0.0, -1.0], (len(xy), 1))
            t_top = _ray_to_skin(lambda x: -b.sdf(x, pannus=False), start, down, t_max=0.6)
            polylines[f"inguinal_fold_{name}"] = start + t_top[:, None] * down
        else:
            polylines[f"inguinal_fold_{name}"] = np.column_stack((xy, top(xy)))
        polylines.update(_vessels(b, side))
    gen = {"kind": "adult-leg", "seed": int(seed), "params": asdict(p),
           "frame_notes": "patient supine, torso at -x, knees toward +x, patient's left = +y",
           "ground_truth": {"vessel_depth_m": ({"artery": [0.020, 0.030],
                                                "vein": [0.023, 0.038]}
                                               if p.vessel_course == "marking" else
                                               {"artery": [0.020, 0.030],
                                                "vein": [0.023, 0.033]}),
                            "pubis_x_m": float(b.dx), "midline_y_m": float(b.dy)}}
    meshes = [table_mesh(v.min(axis=0), v.max(axis=0)), skin]
    return Scene(f"adult-leg-seed{seed}", meshes, label_names(*[m.labels for m in meshes]),
                 polylines, gen)
