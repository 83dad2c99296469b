"""Recording position estimation (Filko §5.6): from the sorted hypotheses to the next view.

For each hypothesis, best score first: (1) the proximity check drops poses near an earlier
recording position (the paper: "to avoid a recording system getting caught in a loop");
(2) reachability on the robot model: analytic IK of the UR arm, joint limits, and collision of
arm and scanner with the patient, the table and itself (``surfcli.robot.reachability``, the
paper's Bullet + Robotics Toolbox check); (3) if unreachable, poses on a sphere slice around
it (same radius about the point it looks at, within ``sphere_max_deg`` of its direction),
aimed at that point, scored by Eq. 1 without N_h, and checked in score order; the first
reachable one is taken. The paper checks them in parallel processes; here the whole slice is
one vectorised batch (``check_poses`` does ~10^4 poses/s), which gives the same answer: the
best-scored reachable pose. Nothing reachable for any hypothesis: the recording stops.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from surfcli.nbv.hypotheses import Hypothesis
from surfcli.nbv.scoring import Camera, ScoreConfig, score_poses
from surfcli.nbv.voi import camera_looking_along


@dataclass
class PlannerConfig:
    """§5.6."""

    proximity_m: float = 0.08
    """A hypothesis closer than this to an earlier recording position is dropped (the paper
    gives no value; at 650 mm 80 mm is a 7 deg change of view)."""
    sphere_max_deg: float = 45.0
    """Half-angle of the sphere slice of nearby poses (the paper gives no value)."""
    sphere_step_deg: float = 5.0
    """Polar step of the slice rings (deg)."""
    sphere_azimuths: int = 24
    """Poses per ring."""
    max_hypotheses: int = 200
    """Hypotheses tried, best first (bounds the work when nothing is reachable)."""
    min_visible: int = 1
    """A hypothesis (or sphere-slice pose) that sees fewer deficient points (N_v: frontier
    points and DPlane edge points that pass the frustum, incidence and occlusion tests)
    than this is not taken; the loop raises it from ``NbvConfig.min_gain_ratio``. With 0
    (the paper) a view predicted to see nothing is still taken for Eq. 1's distance and
    cluster-size terms alone: over the 30 runs of the wound phantoms at the defaults
    (docs/nbv.md, "Stopping"), 39 such views were taken and 20 of them came back empty."""


@dataclass
class Reach:
    """What the planner needs of the robot: ``check(base_T_cam (n, 4, 4)) -> (ok (n,) bool,
    reason (n,) str)``."""

    check: object


def arm_reach(model, tool_T_cam, collider, base_T_scene, sensor, q_ref=None) -> Reach:
    """A ``Reach`` over ``surfcli.robot.reachability.check_poses`` (arm spheres built once)."""
    from surfcli.robot.collision import ArmSpheres
    from surfcli.robot.reachability import check_poses

    spheres = ArmSpheres.from_model(model, sensor, tool_T_cam)

    def check(T):
        r = check_poses(model, T, tool_T_cam, collider, base_T_scene, spheres=spheres,
                        q_ref=q_ref() if callable(q_ref) else q_ref)
        return r.ok, r.reason

    return Reach(check)


def _axes_about(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors that make (a, b, w) a right-handed orthonormal frame about the unit
    direction ``w`` (3,) (the rings of candidate directions are built in it)."""
    a = np.cross(w, [1.0, 0, 0]) if abs(w[0]) < 0.9 else np.cross(w, [0, 1.0, 0])
    a /= np.linalg.norm(a)
    return a, np.cross(w, a)


def sphere_slice(h: Hypothesis, config: PlannerConfig | None = None) -> np.ndarray:
    """(k, 4, 4) poses on the sphere about ``h.target`` through ``h``'s position, within
    ``sphere_max_deg`` of its direction (the pose itself excluded), aimed at the target."""
    c = config or PlannerConfig()
    d = h.base_T_cam[:3, 3] - h.target
    r = float(np.linalg.norm(d))
    w = d / r
    a, b = _axes_about(w)
    pol = np.radians(np.arange(c.sphere_step_deg, c.sphere_max_deg + 1e-9, c.sphere_step_deg))
    az = np.linspace(0, 2 * np.pi, c.sphere_azimuths, endpoint=False)
    P, A = np.meshgrid(pol, az, indexing="ij")
    P, A = P.ravel(), A.ravel()
    dirs = (np.cos(P)[:, None] * w + np.sin(P)[:, None] * (np.cos(A)[:, None] * a
                                                          + np.sin(A)[:, None] * b))
    return camera_looking_along(h.target + r * dirs, -dirs)


@dataclass
class PlanResult:
    """The chosen view, or none."""

    base_T_cam: np.ndarray | None
    chosen: int
    """Index into the hypothesis list of the one chosen (or stood in for), -1 if none."""
    via_sphere: bool
    why: str
    tried: int
    sphere_candidates: int
    counts: dict
    stop: str | None = None
    """Why no view was chosen, when ``base_T_cam`` is None and the planner says (the gain
    planner, ``gain.GainPlanner.plan``): ``"complete"`` (the best predicted gain is below
    the stop threshold), ``"no estimate"`` (no surface estimate to plan on) or
    ``"no candidate"`` (no reachable candidate view clear of earlier recordings); None
    otherwise."""


def plan_next_view(hypotheses: list[Hypothesis], previous_positions: np.ndarray,
                   reach: Reach, score_inputs: dict, cam: Camera,
                   config: PlannerConfig | None = None,
                   score_config: ScoreConfig | None = None) -> PlanResult:
    """§5.6 over ``hypotheses`` (already scored; sorted here by score, descending).

    ``score_inputs``: the Eq. 1 inputs for the sphere poses (``previous_position``,
    ``frontier_points``, ``frontier_normals``, ``dplane_centres``, ``dplane_normals``,
    ``dplane_sizes``). Each hypothesis' ``status`` is set to what happened to it.
    """
    c = config or PlannerConfig()
    prev = np.asarray(previous_positions, float).reshape(-1, 3)
    order = sorted(range(len(hypotheses)), key=lambda i: -hypotheses[i].score)
    counts = {"proximity": 0, "unreachable": 0, "sphere": 0}
    n_sphere = 0
    if not hypotheses:
        return PlanResult(None, -1, False, "no hypothesis left (surface complete)", 0, 0, counts)
    T = np.stack([h.base_T_cam for h in hypotheses])
    near = _near(T[:, :3, 3], prev, c.proximity_m)
    ok_all, reason_all = reach.check(T)
    tried = 0
    for i in order[:c.max_hypotheses]:
        h = hypotheses[i]
        tried += 1
        if near[i]:
            h.status = "too close to an earlier recording"
            counts["proximity"] += 1
            continue
        if h.n_visible < c.min_visible:
            h.status = f"sees {h.n_visible} deficient points (< {c.min_visible}): adds too little"
            counts["too_little"] = counts.get("too_little", 0) + 1
            continue
        if ok_all[i]:
            h.status = "chosen"
            counts["predicted_visible"] = int(h.n_visible)
            return PlanResult(h.base_T_cam.copy(), i, False,
                              f"best reachable hypothesis ({h.source}, score {h.score:.1f}, "
                              f"{h.n_visible} deficient points visible)", tried, n_sphere,
                              counts)
        counts["unreachable"] += 1
        S = sphere_slice(h, c)
        S = S[~_near(S[:, :3, 3], prev, c.proximity_m)]
        n_sphere += len(S)
        if len(S) == 0:
            h.status = f"unreachable ({reason_all[i]}), no nearby pose clear of earlier ones"
            continue
        s, nv, _ = score_poses(S, np.zeros(len(S)), cam=cam, config=score_config,
                               **score_inputs)
        keep = nv >= c.min_visible
        S, s, nv = S[keep], s[keep], nv[keep]
        if len(S) == 0:
            h.status = f"unreachable ({reason_all[i]}), no nearby pose sees enough"
            continue
        by = np.argsort(-s, kind="stable")
        S, s, nv = S[by], s[by], nv[by]
        ok, _ = reach.check(S)
        if ok.any():
            j = int(np.argmax(ok))
            h.status = f"unreachable ({reason_all[i]}); replaced by a sphere pose"
            counts["sphere"] += 1
            counts["predicted_visible"] = int(nv[j])
            return PlanResult(S[j].copy(), i, True,
                              f"hypothesis {i} ({h.source}) unreachable ({reason_all[i]}); "
                              f"best reachable of {len(S)} sphere-slice poses (score "
                              f"{s[j]:.1f})", tried, n_sphere, counts)
        h.status = f"unreachable ({reason_all[i]}), and all {len(S)} sphere poses"
    return PlanResult(None, -1, False, f"none of the {tried} hypotheses (nor their sphere-slice "
                      f"poses) is reachable and clear of earlier recordings", tried, n_sphere,
                      counts)


def _near(P: np.ndarray, prev: np.ndarray, radius: float) -> np.ndarray:
    if len(prev) == 0:
        return np.zeros(len(P), bool)
    d = np.linalg.norm(P[:, None, :] - prev[None], axis=2)
    return np.any(d < radius, axis=1)


@dataclass
class RefineConfig:
    """Local refinement of the candidate set (not in the paper): around the best-scored
    hypotheses, a denser set of poses aimed at the same target, so the candidates are not
    only Alg. 3/4's one pose per cluster (and §5.6's fixed slice when that is unreachable)."""

    top: int = 0
    """Hypotheses refined (best Eq. 1 score first); 0 (default) disables the refinement.
    Off by default: on wound-pressure (seeds 0-2, UR5e + phoxi-m) top = 5 took a sixth
    view on seed 0 (6 instead of 4) and seed 2's accuracy fell to 0.164 mm mean, 95.7 %
    < 0.5 mm (0.082 mm, 99.95 % without); docs/nbv.md, "What is on by default"."""
    polar_deg: tuple[float, ...] = (8.0, 16.0, 24.0)
    """Rings about each hypothesis' view direction (deg)."""
    azimuths: int = 8
    distance_factors: tuple[float, ...] = (0.85, 1.0, 1.15)
    """Distances to the target, as factors of the hypothesis' own (the sensor's working
    range about d_rec)."""
    hemisphere: bool = False
    """Also offer every reachable view of a hemisphere about the volume of interest's centre
    at d_rec (the candidate set the exact oracle of ``nbv/evaluation.py`` chooses from:
    ``hemisphere_polar_*`` about the scene's up axis, ``hemisphere_azimuths`` per ring,
    the first reachable of ``hemisphere_rolls`` rolls), scored by Eq. 1 like the
    hypotheses (``source = "hemisphere"``). Not in the paper; off by default (docs/nbv.md,
    "Coverage against the oracle")."""
    hemisphere_polar_step_deg: float = 10.0
    hemisphere_polar_max_deg: float = 80.0
    hemisphere_azimuths: int = 24
    hemisphere_rolls: int = 4


def local_candidates(h: Hypothesis, config: RefineConfig | None = None) -> np.ndarray:
    """(k, 4, 4) poses around ``h``: ``distance_factors`` x (the direction itself and the
    ``polar_deg`` rings of ``azimuths`` directions about it), aimed at ``h.target``; ``h``'s
    own pose excluded."""
    c = config or RefineConfig()
    d = h.base_T_cam[:3, 3] - h.target
    r = float(np.linalg.norm(d))
    w = d / r
    a, b = _axes_about(w)
    pol = np.radians(np.asarray(c.polar_deg, float))
    az = np.linspace(0, 2 * np.pi, c.azimuths, endpoint=False)
    P, A = np.meshgrid(pol, az, indexing="ij")
    P, A = P.ravel(), A.ravel()
    dirs = np.vstack([w[None], np.cos(P)[:, None] * w + np.sin(P)[:, None]
                      * (np.cos(A)[:, None] * a + np.sin(A)[:, None] * b)])
    out = []
    for f in c.distance_factors:
        D = dirs[1:] if abs(f - 1.0) < 1e-12 else dirs
        out.append(camera_looking_along(h.target + f * r * D, -D))
    return np.concatenate(out)


def hemisphere_candidates(centre: np.ndarray, up: np.ndarray, distance_m: float,
                          reach: Reach, config: RefineConfig | None = None) -> np.ndarray:
    """(k, 4, 4) reachable poses on the hemisphere about ``centre`` (polar angle from the
    unit ``up``, ``RefineConfig.hemisphere_*``) at ``distance_m``, aimed at it; per
    direction the first roll about the optical axis that ``reach`` accepts (directions with
    none are left out)."""
    c = config or RefineConfig()
    up = np.asarray(up, float) / np.linalg.norm(up)
    a, b = _axes_about(up)
    dirs = [up]
    for p in np.radians(np.arange(c.hemisphere_polar_step_deg, c.hemisphere_polar_max_deg
                                  + 1e-9, c.hemisphere_polar_step_deg)):
        az = np.linspace(0, 2 * np.pi, c.hemisphere_azimuths, endpoint=False)
        dirs.append(np.cos(p) * up + np.sin(p) * (np.cos(az)[:, None] * a
                                                  + np.sin(az)[:, None] * b))
    D = np.vstack(dirs)
    T = camera_looking_along(np.asarray(centre, float) + distance_m * D, -D)
    rolls = []
    for r in range(max(1, c.hemisphere_rolls)):
        g = 2 * np.pi * r / max(1, c.hemisphere_rolls)
        Rz = np.eye(4)
        Rz[:2, :2] = [[np.cos(g), -np.sin(g)], [np.sin(g), np.cos(g)]]
        rolls.append(T @ Rz)
    R = np.stack(rolls, axis=1)                       # (directions, rolls, 4, 4)
    ok, _ = reach.check(R.reshape(-1, 4, 4))
    ok = np.asarray(ok, bool).reshape(R.shape[:2])
    first = np.argmax(ok, axis=1)
    return R[np.arange(len(R)), first][ok.any(axis=1)]
