"""The subject's model ("digital twin") built from what the rig recorded, and the optimiser
that searches it in simulation and spends the robot's sweeps on confirming its best candidates
(``--optimizer twin``; beyond the paper).

**The model.** Input: the subject's points (the first real sweep's subject cluster, or the
top-view capture's ``localize`` subject) and the points around it (the table). The table is a
plane fitted to the points outside the subject's hull (least squares, trimmed at 3 robust
standard deviations, twice). The subject is cut into slices across the sweep path (``slice_m``
wide, every ``step_m``); in each slice the points are split into lateral components where the
lateral gap between neighbouring points exceeds ``gap_m`` (a leg phantom's two thighs), and
every component gets an ellipse cross-section *standing on the fitted table plane*: lateral
centre v0, half-width a, half-height b, its centre b above the table (least squares on the
normalised radial residual, ``scipy.optimize.least_squares``). One side's points do not show
the flanks below the silhouette; the ellipse standing on the table is the shape prior that
supplies them. The slices' cross-sections are blended linearly along the path into an implicit
field (negative inside, the union of a slice's components), cut flat at the first and last
slice and just below the table, and triangulated by surface nets
(``rig.sim.phantoms.implicit.mesh_implicit``). Vertex colours are the nearest recorded subject
point's; the table is a flat grid on the fitted plane in the recorded table colour. Materials
are the scene format's defaults (the rig records no reflectance). The model is a scene folder
(``docs/scenes.md``) the simulated sensor renders like any other.

**The search.** A CEM (``agents`` × ``epochs``) over the coefficient box, each candidate swept
*on the model* by the same simulated sensor and scored by the same path as a real sweep
(``optimize.evaluate_agent``, its own noise seed per evaluation): CPU seconds, no robot time.
One evaluation on the model is as noisy as a real sweep, so the candidates are ranked by a GP
posterior mean over all the model's evaluations (``optimizer_bo.GP``), and the ``candidates``
best distinct ones (at least ``min_distance`` apart in the unit box) go to the robot.

**The real sweeps** (``budget`` in total, the model's own first sweep included with
``source = sweep``): the candidates are swept in turn, round-robin, until the budget is spent;
the trajectory kept is the swept one with the highest GP posterior mean over the real sweeps
(``BayesOpt.recommend``, as ``bo`` and ``replay``). The model sweep is a constant height at the
middle of the range.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable

import numpy as np

from surfcli.errors import InputError, NoAnswerError
from surfcli.rus.cem import CEM, CEMConfig
from surfcli.rus.optimizer_bo import GP, BayesOpt, BOConfig, RealSweeps

SOURCES = ("sweep", "top")
CALIBRATION_GRID = tuple((a, sp) for a in (0.5, 0.65, 0.8, 0.95) for sp in (0.0, 0.1, 0.2))
"""(IR albedo, specularity) pairs the calibration chooses the subject's material from."""


@dataclass
class TwinConfig:
    """Twin-optimiser settings (not in the paper; module docstring)."""

    budget: int = 10
    """Robot sweeps in total (the model's first sweep included with ``source = sweep``)."""
    source: str = "sweep"
    """What the model is built from: ``sweep`` (the first real sweep's composite, a constant
    height at the middle of the range) or ``top`` (the top-view capture's localize subject;
    every real sweep then confirms candidates)."""
    slice_m: float = 0.02
    """Width of a cross-section slice along the path, m."""
    step_m: float = 0.01
    """Spacing of the slices along the path, m."""
    gap_m: float = 0.015
    """A lateral gap wider than this between a slice's points splits it into components."""
    valley_m: float = 0.015
    """A slice's upper profile dipping deeper than this between two peaks splits it there
    (two bodies touching)."""
    min_points: int = 12
    """Fewest points of a component that gets a cross-section."""
    grid_m: float = 0.003
    """Grid spacing of the model's triangulation, m."""
    agents: int = 16
    """Candidates per epoch of the search on the model."""
    epochs: int = 6
    """Epochs of the search on the model."""
    candidates: int = 3
    """Distinct best candidates of the model swept by the robot."""
    min_distance: float = 0.1
    """Two candidates are distinct when at least this far apart in the unit coefficient box."""
    calibrate: bool = False
    """``source = sweep``: choose the model's subject material (IR albedo, specularity) from
    ``CALIBRATION_GRID`` so that the model's render of the model sweep matches the real one in
    the samples on the subject's surface per sweep (dropouts) and their spread about it (depth
    noise); False: the scene format's default material."""

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise InputError(f"twin optimiser: unknown source {self.source!r}",
                             hint="valid: " + ", ".join(SOURCES))
        first = 1 if self.source == "sweep" else 0
        ok = (isinstance(self.budget, int) and first + 1 <= self.budget <= 10
              and self.agents >= 2 and self.epochs >= 1 and self.candidates >= 1
              and self.slice_m > 0 and self.step_m > 0 and self.gap_m > 0 and self.valley_m > 0
              and self.min_points >= 5 and 0.0005 <= self.grid_m <= 0.02
              and 0 <= self.min_distance < 1)
        if self.calibrate and self.source != "sweep":
            raise InputError("twin optimiser: calibrate needs source 'sweep' (the model "
                             "sweep's frames)")
        if not ok:
            raise InputError("twin optimiser: need budget in 1 + (source sweep) .. 10, agents "
                             ">= 2, epochs >= 1, candidates >= 1, positive slice/step/gap/valley, "
                             "min_points >= 5, grid 0.5-20 mm, 0 <= min_distance < 1")

    def to_dict(self) -> dict:
        return asdict(self)


# -- the model ---------------------------------------------------------------------------

@dataclass
class SubjectModel:
    """The fitted model: the table plane ``z = c0 + c1 x + c2 y`` (scene frame), the path
    frame (origin, unit u along the path, unit v across it) and per slice its centre u and
    components (v0, a, b)."""

    plane: np.ndarray
    origin: np.ndarray
    u_dir: np.ndarray
    slices_u: np.ndarray
    sections: list[list[tuple[float, float, float]]]
    rms_m: float
    n_points: int
    subject_color: np.ndarray
    table_color: np.ndarray
    vertices: np.ndarray | None = None
    triangles: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None
    u_ends: tuple[float, float] | None = None
    """The subject's extent along the path (its flat ends); None: half a step beyond the
    first and last slice."""

    @property
    def v_dir(self) -> np.ndarray:
        return np.array([-self.u_dir[1], self.u_dir[0]])

    def table_z(self, xy: np.ndarray) -> np.ndarray:
        return self.plane[0] + xy[:, 0] * self.plane[1] + xy[:, 1] * self.plane[2]

    def to_path(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(u, v, height above the table) of scene points ``p`` (n, 3)."""
        d = p[:, :2] - self.origin
        return d @ self.u_dir, d @ self.v_dir, p[:, 2] - self.table_z(p[:, :2])

    def sdf(self, p: np.ndarray) -> np.ndarray:
        """The model's implicit field at ``p`` (n, 3): negative inside (module docstring)."""
        u, v, h = self.to_path(p)
        us = self.slices_u
        f = np.full(len(p), np.inf)
        if len(us) == 1:
            f = _section_field(self.sections[0], v, h)
        else:
            t = np.clip((u - us[0]) / (us[-1] - us[0]) * (len(us) - 1), 0, len(us) - 1 - 1e-9)
            j = np.floor(t).astype(int)
            w = t - j
            acc = np.zeros(len(p))
            for k in range(len(us)):
                lo_side, hi_side = j == k, j == k - 1  # k is the lower / upper neighbour
                sel = lo_side | hi_side
                if not sel.any():
                    continue
                fk = _section_field(self.sections[k], v[sel], h[sel])
                acc[sel] += np.where(lo_side[sel], 1 - w[sel], w[sel]) * fk
            f = acc
        if self.u_ends is not None:
            lo, hi = self.u_ends
        else:
            du = us[1] - us[0] if len(us) > 1 else 0.01
            lo, hi = us[0] - du / 2, us[-1] + du / 2
        f = np.maximum(f, np.abs(u - 0.5 * (lo + hi)) - 0.5 * (hi - lo))  # flat ends
        return np.maximum(f, -(h + 0.003))  # closed just below the table

    def summary(self) -> dict[str, Any]:
        a = [c[1] for s in self.sections for c in s]
        b = [c[2] for s in self.sections for c in s]
        return {"slices": len(self.slices_u), "components": len(a),
                "length_m": float(self.slices_u[-1] - self.slices_u[0]) if len(a) else 0.0,
                "half_width_m_median": float(np.median(a)) if a else None,
                "half_height_m_median": float(np.median(b)) if b else None,
                "fit_rms_m": self.rms_m, "points": self.n_points,
                "table_plane": [float(c) for c in self.plane],
                "triangles": None if self.triangles is None else int(len(self.triangles))}


def _section_field(comps, v: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Union of a slice's ellipses (v0, a, b; centre b above the table) at (v, h): the
    normalised radial distance minus 1, scaled by the smaller semi-axis."""
    f = np.full(len(v), 1.0)
    for v0, a, b in comps:
        r = np.sqrt(((v - v0) / a) ** 2 + ((h - b) / b) ** 2)
        f = np.minimum(f, (r - 1.0) * min(a, b))
    return f


def fit_table_plane(points: np.ndarray) -> np.ndarray:
    """(c0, c1, c2) of ``z = c0 + c1 x + c2 y`` through ``points`` (least squares from the
    lower half of the points, then the points within 3 robust standard deviations (at least
    3 mm) of the plane, three times): the table under flank points the subject cluster
    missed."""
    if len(points) < 10:
        raise NoAnswerError(f"twin model: {len(points)} table points around the subject")
    keep = points[:, 2] <= np.median(points[:, 2])
    for _ in range(3):
        A = np.c_[np.ones(keep.sum()), points[keep, :2]]
        c, *_ = np.linalg.lstsq(A, points[keep, 2], rcond=None)
        res = points[:, 2] - np.c_[np.ones(len(points)), points[:, :2]] @ c
        s = 1.4826 * np.median(np.abs(res[keep] - np.median(res[keep]))) + 1e-4
        keep = np.abs(res) <= max(3 * s, 0.003)
    return c


def _split_valleys(v: np.ndarray, h: np.ndarray, depth_m: float, bin_m: float = 0.004,
                   levels: int = 2) -> list[tuple[np.ndarray, np.ndarray]]:
    """One component's points (sorted by v) cut where the upper envelope (the highest point
    per ``bin_m`` of v) has a valley deeper than ``depth_m`` below the peaks on both sides
    (two bodies touching: the thighs at the crotch), recursively ``levels`` deep."""
    if levels <= 0 or len(v) < 20:
        return [(v, h)]
    edges = np.arange(v[0], v[-1] + bin_m, bin_m)
    if len(edges) < 8:
        return [(v, h)]
    b = np.minimum(np.searchsorted(edges, v, side="right") - 1, len(edges) - 2)
    env = np.full(len(edges) - 1, -np.inf)
    np.maximum.at(env, b, h)
    filled = np.isfinite(env)
    env = np.interp(np.arange(len(env)), np.flatnonzero(filled), env[filled])
    n = len(env)
    inner = np.arange(max(1, n // 6), n - max(1, n // 6))
    if not len(inner):
        return [(v, h)]
    k = int(inner[np.argmin(env[inner])])
    if env[k] > min(env[:k].max(), env[k + 1:].max()) - depth_m:
        return [(v, h)]
    cut = int(np.searchsorted(v, edges[k] + bin_m / 2))
    return (_split_valleys(v[:cut], h[:cut], depth_m, bin_m, levels - 1)
            + _split_valleys(v[cut:], h[cut:], depth_m, bin_m, levels - 1))


def _fit_ellipse(v: np.ndarray, h: np.ndarray) -> tuple[float, float, float, float]:
    """(v0, a, b, rms) of the ellipse standing on the table (centre b above it) nearest the
    points (v, h) of one component."""
    from scipy.optimize import least_squares

    top = float(np.percentile(h, 98))
    b0 = max(top / 2, 0.005)
    v0 = float(np.median(v))
    a0 = max(float(np.percentile(v, 99) - np.percentile(v, 1)) / 2, 0.005)

    def res(q):
        c, a, b = q
        r = np.sqrt(((v - c) / a) ** 2 + ((h - b) / b) ** 2)
        return (r - 1.0) * min(a, b)

    # the centre within the component's lateral extent, the half-width at most that extent
    # (a component seen on one flank only is not extrapolated into a wide ellipse)
    vlo, vhi = float(v.min()), float(v.max())
    span = max(vhi - vlo, 0.006)
    lo, hi = [vlo, 0.003, 0.003], [vhi + 1e-6, span, max(0.4, b0 + 1e-3)]
    x0 = np.clip([v0, a0, b0], np.array(lo) + 1e-7, np.array(hi) - 1e-7)
    q = least_squares(res, x0, bounds=(lo, hi), loss="soft_l1", f_scale=0.003).x
    return float(q[0]), float(q[1]), float(q[2]), float(np.sqrt(np.mean(res(q) ** 2)))


def _colors01(c: np.ndarray | None, n: int) -> np.ndarray:
    if c is None or len(c) != n:
        return np.full((n, 3), 0.6, np.float32)
    c = np.asarray(c, np.float32)
    return c / 255.0 if c.max(initial=0) > 1.5 else c


def build_model(subject: np.ndarray, subject_colors, around: np.ndarray, around_colors,
                hull_xy, start_xy, end_xy, config: TwinConfig) -> SubjectModel:
    """The subject model (module docstring) from the subject's points and colours, the
    points around it (``around``: anything the rig saw; the table is fitted to those outside
    the subject's hull ``hull_xy`` + 2 cm and within 20 cm of it), all in the scene frame."""
    from surfcli.geometry.hull import in_hull_xy

    subject = np.asarray(subject, float)
    around = np.asarray(around, float)
    if len(subject) < 50:
        raise NoAnswerError(f"twin model: {len(subject)} subject points")
    hull = np.asarray(hull_xy, float) if hull_xy is not None else None
    if hull is None or len(hull) < 3:
        from scipy.spatial import ConvexHull

        hv = ConvexHull(subject[:, :2]).vertices
        hull = subject[hv, :2]
    near = in_hull_xy(around[:, :2], hull, 0.20) & ~in_hull_xy(around[:, :2], hull, 0.02)
    # and not under or beside a subject point (flanks outside the initial hull)
    from scipy.spatial import cKDTree

    idx = np.flatnonzero(near)
    if len(idx):
        d, _ = cKDTree(subject[:, :2]).query(around[idx, :2], distance_upper_bound=0.015)
        near[idx[np.isfinite(d)]] = False
    plane = fit_table_plane(around[near])
    tcol = _colors01(around_colors, len(around))[near]
    table_color = np.median(tcol, axis=0) if len(tcol) else np.full(3, 0.6, np.float32)
    origin = np.asarray(start_xy, float)
    d = np.asarray(end_xy, float) - origin
    if np.linalg.norm(d) < 1e-6:
        raise InputError("twin model: the sweep's start and end coincide")
    m = SubjectModel(plane, origin, d / np.linalg.norm(d), np.zeros(0), [], 0.0, len(subject),
                     np.zeros(3), table_color)
    u, v, h = m.to_path(subject)
    ok = h > 0.004  # the subject's own points, not its contact line with the table
    u, v, h = u[ok], v[ok], h[ok]
    scol = _colors01(subject_colors, len(subject))[ok]
    m.subject_color = np.median(scol, axis=0)
    lo, hi = np.percentile(u, 0.1), np.percentile(u, 99.9)  # the ends, past stray samples
    centres = np.arange(lo + config.slice_m / 2, hi - config.slice_m / 2 + 1e-9, config.step_m)
    if len(centres) == 0:
        centres = np.array([(lo + hi) / 2])
    order = np.argsort(u, kind="stable")
    us, vs, hs = u[order], v[order], h[order]
    slices, sections, sq, nres = [], [], 0.0, 0
    for c in centres:
        a_, b_ = np.searchsorted(us, [c - config.slice_m / 2, c + config.slice_m / 2])
        vv, hh = vs[a_:b_], hs[a_:b_]
        if len(vv) < config.min_points:
            continue
        o = np.argsort(vv, kind="stable")
        vv, hh = vv[o], hh[o]
        cuts = np.flatnonzero(np.diff(vv) > config.gap_m) + 1
        parts = []
        for seg_v, seg_h in zip(np.split(vv, cuts), np.split(hh, cuts)):
            parts += _split_valleys(seg_v, seg_h, config.valley_m)
        comps = []
        for seg_v, seg_h in parts:
            if len(seg_v) < config.min_points:
                continue
            v0, a, b, rms = _fit_ellipse(seg_v, seg_h)
            comps.append((v0, a, b))
            sq += rms ** 2 * len(seg_v)
            nres += len(seg_v)
        if comps:
            slices.append(float(c))
            sections.append(comps)
    if not slices:
        raise NoAnswerError("twin model: no slice of the subject has enough points")
    m.slices_u, m.sections = np.array(slices), sections
    m.u_ends = (float(min(lo, slices[0])), float(max(hi, slices[-1])))
    m.rms_m = float(np.sqrt(sq / max(nres, 1)))
    _mesh(m, subject[ok], scol, config.grid_m)
    return m


def _mesh(m: SubjectModel, pts: np.ndarray, cols: np.ndarray, grid: float) -> None:
    """Triangulate the model's field over its bounding box; colours from the nearest
    recorded subject point."""
    from scipy.spatial import cKDTree

    from surfcli.rig.sim.phantoms.implicit import mesh_implicit

    vmin = min(v0 - a for s in m.sections for (v0, a, _) in s) - 3 * grid
    vmax = max(v0 + a for s in m.sections for (v0, a, _) in s) + 3 * grid
    hmax = max(2 * b for s in m.sections for (_, _, b) in s) + 3 * grid
    ulo, uhi = m.u_ends[0] - 3 * grid, m.u_ends[1] + 3 * grid
    corners_uv = np.array([[ulo, vmin], [ulo, vmax], [uhi, vmin], [uhi, vmax]])
    xy = m.origin + corners_uv[:, :1] * m.u_dir + corners_uv[:, 1:] * m.v_dir
    zt = m.table_z(xy)
    xs = np.arange(xy[:, 0].min() - 2 * grid, xy[:, 0].max() + 2 * grid, grid)
    ys = np.arange(xy[:, 1].min() - 2 * grid, xy[:, 1].max() + 2 * grid, grid)
    zs = np.arange(zt.min() - 0.01, zt.max() + hmax + 2 * grid, grid)
    v, t = mesh_implicit(m.sdf, xs, ys, zs)
    if len(t) == 0:
        raise NoAnswerError("twin model: the fitted cross-sections give no surface")
    _, idx = cKDTree(pts).query(v, k=1)
    m.vertices, m.triangles, m.vertex_colors = v, t, cols[idx]


def surface_samples(m: SubjectModel, points: np.ndarray, band_m: float = 0.01
                    ) -> tuple[int, float]:
    """(count, spread) of a sweep's back-projected ``points`` (n, 3) on the model's subject
    surface: those within ``band_m`` of it and 5 mm above the table, and the robust standard
    deviation (1.4826 MAD, m) of their distance to it."""
    _, _, h = m.to_path(points)
    f = m.sdf(points)
    on = (np.abs(f) < band_m) & (h > 0.005)
    if on.sum() < 10:
        return int(on.sum()), float("nan")
    d = f[on]
    return int(on.sum()), float(1.4826 * np.median(np.abs(d - np.median(d))))


def model_scene(m: SubjectModel, margin_m: float = 0.3, material=None):
    """The model as a ``Scene``: the subject mesh and a flat table grid on the fitted plane
    (``margin_m`` beyond the subject's footprint)."""
    from surfcli.rig.sim.primitives import grid_mesh
    from surfcli.rig.sim.scene import Material, Scene, SceneMesh

    lo, hi = m.vertices[:, :2].min(0) - margin_m, m.vertices[:, :2].max(0) + margin_m
    tv, tt = grid_mesh(hi[0] - lo[0], hi[1] - lo[1], 0.05, center=tuple((lo + hi) / 2))
    tv[:, 2] = m.table_z(tv[:, :2])
    table = SceneMesh("table", "table", tv, tt, np.tile(m.table_color, (len(tv), 1)),
                      np.zeros(len(tv), np.int32), Material())
    skin = SceneMesh("subject", "subject", m.vertices, m.triangles, m.vertex_colors,
                     np.ones(len(m.vertices), np.int32), material or Material())
    return Scene("twin", [table, skin], {0: "table", 1: "subject"},
                 generator={"kind": "twin", "seed": 0, "params": m.summary()})


# -- the optimiser -----------------------------------------------------------------------

class TwinOpt(RealSweeps):
    """Ask/tell over the coefficient box ``lo`` .. ``hi`` (both (5,)), the model searched in
    simulation (module docstring).

    The caller sets ``task`` (the real sweep's ``SweepTask``) and ``evaluate(jobs)`` (scores
    ``(task, coeffs, seed)`` jobs on the simulated rig: ``optimize._evaluate_star``), and hands
    each real sweep's subject points and back-projected frames to ``add_sweep`` before
    ``tell``; with ``source = top`` it sets ``top_view`` = (subject points, subject colours,
    all points, all colours) of the top-view capture in the scene frame first."""

    name = "twin"
    wants_frames = False
    wants_sweeps = True

    def __init__(self, lo, hi, config: TwinConfig = TwinConfig(), seed: int = 0,
                 save_dir: str | None = None):
        self.lo, self.hi = np.asarray(lo, float), np.asarray(hi, float)
        self.config = config
        self.seed = int(seed)
        self.save_dir = save_dir
        self.X: list[np.ndarray] = []
        self.y: list[float] = []
        self.round = 0
        self.task = None
        self.evaluate: Callable[[list], list[dict]] | None = None
        self.forget_scene: Callable[[str], None] = lambda scene_dir: None
        """Drops a model scene folder from the evaluating process's rig cache (set by
        ``optimize``, whose cache it is)."""
        self.top_view: tuple | None = None
        self.first_sweep: tuple | None = None
        self.model: SubjectModel | None = None
        self.cands: list[np.ndarray] = []
        self.record: dict[str, Any] = {}
        self.twin_evals: list[dict[str, Any]] = []
        self.converged_at = None
        self._bo = BayesOpt(lo, hi, BOConfig(budget=config.budget, n_init=1, confirm=0),
                            seed=seed)

    def model_sweep(self) -> np.ndarray:
        """The model's own sweep: a constant height at the middle of the range."""
        return np.array([(self.lo[0] + self.hi[0]) / 2, 0, 0, 0, 0])

    def add_sweep(self, x, subject_points, subject_colors, frames) -> None:
        if self.first_sweep is None and subject_points is not None and frames:
            allp = np.concatenate([p for p, _ in frames])
            allc = (np.concatenate([c for _, c in frames]) if all(c is not None
                                                                for _, c in frames) else None)
            self.first_sweep = (np.asarray(subject_points, float), subject_colors, allp, allc)

    # -- the model and its search ----------------------------------------------------------

    def _build(self) -> None:
        from surfcli.rig.sim.scene import save_scene

        c = self.config
        src = self.top_view if c.source == "top" else self.first_sweep
        if src is None:
            raise NoAnswerError(f"twin optimiser: no {c.source} points to build the model from")
        t0, cpu0 = time.perf_counter(), time.process_time()
        m = build_model(src[0], src[1], src[2], src[3], self.task.crop_hull_xy,
                        self.task.start_xy, self.task.end_xy, c)
        folder = self.save_dir or tempfile.mkdtemp(prefix="surfcli-twin-")
        self._tmp = None if self.save_dir else folder
        self.model = m
        material = self._calibrate(folder) if c.calibrate else None
        save_scene(model_scene(m, material=material), folder)
        self.scene_dir = str(folder)
        self.record["model"] = m.summary() | {"source": c.source,
                                              "build_s": time.perf_counter() - t0,
                                              "build_cpu_s": time.process_time() - cpu0,
                                              "scene": self.save_dir}

    def _calibrate(self, folder):
        """The subject material of ``CALIBRATION_GRID`` whose render of the model sweep is
        nearest the real model sweep in (samples on the surface, their spread), each as a
        relative difference (``TwinConfig.calibrate``)."""
        import dataclasses
        from pathlib import Path

        from surfcli.rig.sim.scene import Material, save_scene

        real = surface_samples(self.model, self.first_sweep[2])
        x = self.model_sweep()
        jobs, dirs = [], []
        for i, (alb, spec) in enumerate(CALIBRATION_GRID):
            d = Path(folder) / f".calibration_{i}"
            save_scene(model_scene(self.model, material=Material(alb, 0.0, spec)), d)
            dirs.append(d)
            jobs.append((dataclasses.replace(self.task, scene_dir=str(d), rig="sim",
                                             keep_points=0), x,
                         int(np.random.SeedSequence([self.seed, 555, i]).generate_state(1)[0]),
                         True))
        try:
            res = self.evaluate(jobs)
        finally:
            for d in dirs:
                self.forget_scene(str(d))
                shutil.rmtree(d, ignore_errors=True)
        rows = []
        for (alb, spec), r in zip(CALIBRATION_GRID, res):
            fp = r.get("frame_points") or []
            n, sd = surface_samples(self.model, np.concatenate([p for p, _ in fp])) if fp \
                else (0, float("nan"))
            cost = ((n - real[0]) / max(real[0], 1)) ** 2 + ((sd - real[1]) / real[1]) ** 2
            rows.append({"ir_albedo": alb, "specularity": spec, "samples": n, "spread_m": sd,
                         "cost": float(cost) if np.isfinite(cost) else None})
        ok = [r for r in rows if r["cost"] is not None]
        best = min(ok, key=lambda r: r["cost"]) if ok else {"ir_albedo": 0.8, "specularity": 0.0}
        self.record["calibration"] = {"real_samples": real[0], "real_spread_m": real[1],
                                      "grid": rows, "chosen": [best["ir_albedo"],
                                                               best["specularity"]]}
        return Material(best["ir_albedo"], 0.0, best["specularity"])

    def _search(self) -> None:
        """CEM on the model, then the ``candidates`` best distinct evaluated points by GP
        posterior mean over every evaluation on the model."""
        import dataclasses

        c = self.config
        w = self.hi[0] - self.lo[0]
        ttask = dataclasses.replace(self.task, scene_dir=self.scene_dir, rig="sim",
                                    keep_points=0)
        cem = CEM(self.model_sweep(), np.full(5, 0.25 * w),
                  CEMConfig(n_agents=c.agents, n_best=max(2, c.agents // 5),
                            n_epochs=c.epochs), seed=self.seed * 7919 + 17,
                  std_floor=0.01 * w)
        t0, cpu0 = time.perf_counter(), time.process_time()
        X, S, cpu = [], [], 0.0
        k = 0
        while not cem.done:
            Xc = np.clip(cem.ask(), self.lo, self.hi)
            seeds = [int(np.random.SeedSequence([self.seed, 777, k + i]).generate_state(1)[0])
                     for i in range(len(Xc))]
            k += len(Xc)
            res = self.evaluate([(ttask, x, s) for x, s in zip(Xc, seeds)])
            sc = np.array([r.get("score", np.nan) if r.get("status") == "ok" else np.nan
                           for r in res], float)
            cpu += sum(r.get("capture_s", 0.0) + r.get("process_s", 0.0) for r in res)
            cem.tell(Xc, np.where(np.isfinite(sc), sc, -np.inf))
            for x, s, sd in zip(Xc, sc, seeds):
                self.twin_evals.append({"epoch": cem.epoch - 1, "coeffs": x.tolist(),
                                        "seed": sd, "score": float(s)})
            X += list(Xc)
            S += list(sc)
        X, S = np.array(X), np.array(S)
        ok = np.isfinite(S)
        self.record["search"] = {"evaluations": len(S), "scored": int(ok.sum()),
                                 "wall_s": time.perf_counter() - t0,
                                 "process_cpu_s": time.process_time() - cpu0,
                                 "evaluation_s": cpu, "agents": c.agents, "epochs": c.epochs}
        if ok.sum() < 2:  # the model cannot be scored: spread constants instead
            self.cands = [np.array([self.lo[0] + (i + 0.5) / c.candidates * w, 0, 0, 0, 0])
                          for i in range(c.candidates)]
            self.record["candidates"] = [{"coeffs": v.tolist(), "twin_mean": None}
                                         for v in self.cands]
            return
        U = (X[ok] - self.lo) / (self.hi - self.lo)
        gp = GP(U, S[ok])
        pm = gp.mu + gp.sd * gp.predict(U)[0]
        order = np.argsort(-pm, kind="stable")
        picks: list[int] = []
        for i in order:
            if all(np.linalg.norm(U[i] - U[j]) >= c.min_distance for j in picks):
                picks.append(int(i))
            if len(picks) >= c.candidates:
                break
        Xo = X[ok]
        self.cands = [Xo[i] for i in picks]
        self.record["candidates"] = [{"coeffs": Xo[i].tolist(), "twin_mean": float(pm[i]),
                                      "twin_score": float(S[ok][i])} for i in picks]
        self.record["twin_gp"] = {"length_scales": gp.ls.tolist(), "noise_sd":
                                  float(np.sqrt(gp.noise) * gp.sd)}

    def close(self) -> None:
        """Drop the model scene from the process's rig cache; remove a temporary folder."""
        if getattr(self, "scene_dir", None) is not None:
            self.forget_scene(self.scene_dir)
        tmp = getattr(self, "_tmp", None)
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
            self._tmp = None

    # -- ask / tell --------------------------------------------------------------------

    def ask(self) -> np.ndarray:
        c = self.config
        left = c.budget - self.n_told
        if c.source == "sweep" and self.n_told == 0:
            return self.model_sweep()[None]
        if self.model is None:
            if self.task is None or self.evaluate is None:
                raise NoAnswerError("twin optimiser: no task or evaluator set")
            try:
                self._build()
                self._search()
            finally:
                self.close()
        done_conf = self.n_told - (1 if c.source == "sweep" else 0)
        q = min(len(self.cands), left)
        return np.array([self.cands[(done_conf + i) % len(self.cands)] for i in range(q)])


    def summary(self) -> dict[str, Any]:
        """The optimize.json ``twin`` block: the model, the search, the candidates with the
        mean of their real sweeps."""
        out = dict(self.record)
        y = np.asarray(self.y, float)
        for cand in out.get("candidates", []):
            same = [i for i, v in enumerate(self.X) if np.allclose(v, cand["coeffs"])]
            vals = y[same][np.isfinite(y[same])] if same else np.zeros(0)
            cand["real_sweeps"] = len(same)
            cand["real_mean"] = float(vals.mean()) if len(vals) else None
        out["robot_sweeps"] = len(self.y)
        out["evaluations"] = self.twin_evals  # every sweep of the model: coeffs, seed, score
        return out


def surface_error(model_vertices: np.ndarray, truth_vertices: np.ndarray,
                  truth_normals: np.ndarray | None = None, table_z: float = 0.0,
                  above_m: float = 0.01) -> dict[str, float]:
    """The model's geometric error against a ground-truth mesh (the study only, never the
    method): distances from the ground-truth vertices more than ``above_m`` above the table
    (and, with normals, facing up: n_z > -0.2) within the model's extent to the nearest model
    vertex, and from the model's vertices above the table to the nearest ground-truth vertex;
    mean and 95th percentile, m."""
    from scipy.spatial import cKDTree

    t = np.asarray(truth_vertices, float)
    mv = np.asarray(model_vertices, float)
    keep = t[:, 2] > table_z + above_m
    if truth_normals is not None:
        keep &= np.asarray(truth_normals)[:, 2] > -0.2
    lo, hi = mv.min(0), mv.max(0)
    keep &= np.all((t[:, :2] >= lo[:2]) & (t[:, :2] <= hi[:2]), axis=1)
    d1 = cKDTree(mv).query(t[keep])[0]
    d2 = cKDTree(t).query(mv[mv[:, 2] > table_z + above_m])[0]
    return {"truth_to_model_mean_m": float(d1.mean()), "truth_to_model_p95_m":
            float(np.percentile(d1, 95)), "model_to_truth_mean_m": float(d2.mean()),
            "model_to_truth_p95_m": float(np.percentile(d2, 95)), "truth_points": int(keep.sum())}
