"""The NBV recording loop (Filko §4, Fig. 3) on a rig: detect → record → align → classify →
hypothesise → score → plan → repeat.

Detection uses the recording sensor's own registered colour (the simulated PhoXi M carries the
colour of an external RGB camera, as the paper's Kinova camera registered to it) from a survey
pose looking down over the scene origin ("the user would have to manually orient the robot in
the general direction of the patient and wound", §4); the paper uses the arm's low-resolution
RGB-D camera for that first look instead.

``run_nbv`` returns an ``NbvResult`` also when the method stops without an answer (no wound,
nothing reachable, no data), with ``failure`` set, so the caller can keep and write every
recording made so far; ``raise_if_failed`` turns it into exit code 1.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Callable

import numpy as np

from surfcli.cores import open3d_one_thread
from surfcli.errors import NoAnswerError, UnreachableError
from surfcli.nbv import classification as cl
from surfcli.nbv.detection import Detection, choose_wound, get_detector
from surfcli.nbv.dplanes import (DPlane, DPlaneConfig, dplane_hypotheses, find_dplanes,
                                 invalidate_old, near_tree, retire_viewed)
from surfcli.nbv.gain import GainConfig, GainPlanner
from surfcli.nbv.hypotheses import (FrontierHypothesisConfig, Hypothesis, estimate_normals,
                                    frontier_hypotheses)
from surfcli.nbv.occlusion import KnownScene, OcclusionConfig, ViewGuard
from surfcli.nbv.planner import (PlannerConfig, PlanResult, RefineConfig, arm_reach,
                                 hemisphere_candidates, local_candidates, plan_next_view)
from surfcli.nbv.scoring import Camera, ScoreConfig, score_poses, visible
from surfcli.nbv.unknown_space import UnknownSpaceConfig, UnseenConfig, unseen_audit
from surfcli.nbv.voi import (OPTIMAL_DISTANCE_M, OrientedBox, camera_looking_along,
                             first_pose, volume_of_interest)


@dataclass
class NbvConfig:
    """Configuration of ``surfcli nbv`` (written to ``config/nbv.json``)."""

    robot: str = "ur5e"
    """Arm model (Filko used a 7-DoF Kinova Gen3; a UR e-series arm here). The default is
    the UR5e, which the wound-job placement (``nbv/rigs.py``) puts on a pedestal to reach
    views at the PhoXi M's 650 mm; ``optimize`` defaults to the RUS paper's UR3e."""
    sensor: str = "phoxi-m"
    """Recording sensor (Filko: PhoXi M)."""
    max_views: int = 8
    """Stop after this many recordings (Filko needed at most 4)."""
    wound: int | None = None
    """Which detected wound (0 = largest); default the largest."""
    seed: int = 0
    """Seed of the k-means, RANSAC and the rig's noise."""
    recording_distance_m: float | None = None
    """d_rec; default the sensor's optimal distance (§5.1: 650 mm for the PhoXi M)."""
    survey_height_m: float | None = None
    """Height of the survey camera over the scene origin; default d_rec + 0.15 m."""
    voi_inflate: float = 0.10
    """Volume-of-interest inflation (§5.2: 10 %)."""
    voi_lateral_depth_factor: float = 0.0
    """The volume's lateral half-extents grow by this times the depth of the wound seen in
    the first recording (``voi.volume_of_interest``; not in the paper: overhung walls,
    undermining and tunnels lie under the rim, outside a box of the opening); 0 (default):
    the paper's box. At 1.0 the undercut phantom still stopped after one view (nothing in
    the wider box makes a hypothesis), so it is off until hypotheses from unknown space
    exist."""
    detector: str = "color"
    """``color`` (CIELAB, no model) or ``onnx``."""
    detector_model: str | None = None
    """ONNX model file for ``detector = onnx``."""
    classify: cl.ClassifyConfig = field(default_factory=cl.ClassifyConfig)
    frontier: FrontierHypothesisConfig = field(default_factory=FrontierHypothesisConfig)
    dplane: DPlaneConfig = field(default_factory=DPlaneConfig)
    score: ScoreConfig = field(default_factory=ScoreConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    occlusion: OcclusionConfig = field(default_factory=OcclusionConfig)
    """Occlusion-aware visibility, candidate-view rejection, empty views
    (``surfcli/nbv/occlusion.py``)."""
    unseen: UnseenConfig = field(default_factory=UnseenConfig)
    """The end-of-run checks of what stayed unseen: the unknown-space audit
    (``unknown_space.unseen_audit``: unseen space thicker than ``max_unseen_depth_mm`` over
    the volume's opening) and the wound bed's seen share as ``measure`` computes it
    (``bed_check``: below ``min_bed_seen``, views aimed at the unseen bed while views are
    left, ``bed_views``); either makes the run not complete (``NbvResult.completeness``)."""
    unknown: UnknownSpaceConfig = field(default_factory=UnknownSpaceConfig)
    """Candidate views from unknown space when Filko's hypotheses give none
    (``surfcli/nbv/unknown_space.py``)."""
    refine: RefineConfig = field(default_factory=RefineConfig)
    """Denser candidates around the best hypotheses (``planner.local_candidates``)."""
    gain: GainConfig = field(default_factory=GainConfig)
    """Next view by the coverage it is predicted to add on the surface estimate
    (``surfcli/nbv/gain.py``) instead of Eq. 1."""
    max_pose_disagreement_m: float = 0.012
    """An alignment that moves a recording's camera farther than this from the arm's
    reported pose (relative to the first recording, which anchors the frame) is rejected
    and the reported poses kept: the simulated arm's stated error is a few mm at the flange
    (``ArmErrorModel``: 2-5 mm), so two poses disagree by < ~10 mm; more is a wrong
    alignment (a sparse view locked onto the wrong surface)."""
    max_pose_disagreement_deg: float = 2.0
    """The same for the rotation (the arm's is ~0.1 deg)."""
    scale_density: bool = True
    """Scale n_thr (60 at the PhoXi M's full resolution) to the sensor's sampling
    (``classification.scaled_min_neighbours``)."""
    registration_stride: int = 2
    """Every n-th pixel of a recording goes to the alignment (its 2 mm fine voxels need no
    more)."""
    final_voxel_m: float = 0.001
    """Voxel of the final cloud (§5.6: 1 mm)."""
    mixed_pixel_filter: bool = True
    """Drop each recording's pixels at depth discontinuities before the final fusion
    (``registration.depth_edges.sensor_jump_mask``: a step to a neighbour larger than any
    surface within the sensor's largest measurable incidence gives, plus 4 sigmas of
    noise; both pixels of the step). The mixed pixels there float in the gap, on no
    surface: on the undercut wound's overhanging rims they were a fifth of the mean error
    and half of the > 0.5 mm points (docs/nbv.md, "Where the error comes from"). The
    loop's own steps (classification, alignment) see the recordings unfiltered."""
    voi_margin_m: float = 0.02
    """Points this far outside the volume are kept for neighbour counts (so the box faces
    are not sparse) and to absorb alignment corrections."""
    min_gain_ratio: float = 0.3
    """Diminishing returns: a hypothesis is only taken when it sees at least this share of
    the deficient points (N_v) that the best view chosen so far saw (sets
    ``PlannerConfig.min_visible`` each cycle). Not in the paper; a common NBV termination
    (stop when the expected gain is small). Without it the pressure ulcer takes 7 views,
    the last three seeing 15-30 % of what the first planned view saw; 0 disables it."""
    refine_in_voi: bool = True
    """At the end, refine every recording but the first against the others by point-to-plane
    ICP on their points in the volume of interest (+ ``voi_margin_m``; 1 mm voxels, 3 then
    1 mm windows). The registration of §5.3 works on whole recordings (skin, table); the
    wound's own relief pins the views to each other within it (measured: relative residuals
    of up to 3 mm after the pose graph on the pressure ulcer, 0.2-0.5 mm after this)."""
    max_blocked_retries: int = 5
    """When the arm cannot move to the chosen view (its joint-space path collides, which the
    pose-only reachability test of §5.6 does not see), re-plan up to this many times with
    the blocked pose counted as visited; then stop ("no reachable hypothesis")."""
    retire_frontier_deg: float = 45.0
    """A frontier point that some recording (its own included) saw within this angle of its
    normal (inside that view's frustum) is retired: it makes no hypothesis and counts in no
    N_v. Its hypothesis (a view along its normal, Alg. 3) would repeat a view already taken
    to within the planner's sphere-slice angle, and its sparse neighbourhood is then what
    such a view cannot fill (a wall seen edge-on, a rim over a tunnel, the volume's faces).
    Frontier hypotheses come only from points every view so far saw obliquely. Not in the
    paper (see ``DPlaneConfig.retire_viewed_deg``, the same rule for DPlanes), without which
    the frontier never empties and the loop runs to ``max_views``; 0 disables it."""

    max_frontier_points: int | None = 8192
    """A cycle with more (unretired) frontier points than this uses a seeded random subset
    of this many for the normals, the retirement test, Alg. 3 and Eq. 1; N_h and N_v are
    scaled by |F| / subset (unbiased; N_v's relative standard error at a visible share p is
    sqrt((1 - p) / (p * 8192)), 1.1 % at p = 0.5) and noc comes from |F|. Not in the paper:
    bounds the work on large clouds (an uncropped 1M-point cloud has ~60k frontier
    points); the phantoms' VOI-cropped frontiers have < 1,000, so are used whole. None:
    always all."""

    def d_rec(self) -> float:
        return self.recording_distance_m or OPTIMAL_DISTANCE_M.get(self.sensor, 0.5)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class Cycle:
    """One recording cycle."""

    index: int
    base_T_cam_planned: np.ndarray
    base_T_cam: np.ndarray
    """Aligned pose of this recording (after this cycle's alignment)."""
    frame: Any
    classes: dict[str, int]
    n_edge_pixels: int
    dplanes: list[DPlane]
    dplanes_rejected: list[dict]
    hypotheses: list[Hypothesis]
    plan: PlanResult | None
    why: str
    alignment: dict | None
    seconds: dict[str, float]
    point_classes: dict[str, np.ndarray] | None = None
    """Snapshot: points (n, 3), classes (n,) int8, recording (n,) of the volume."""
    voi: Any = None
    retired: dict = field(default_factory=dict)
    """Frontier points and DPlanes retired so far (``retire_*`` settings)."""
    empty: bool = False
    """The recording returned fewer than ``OcclusionConfig.min_view_points`` points in the
    volume (kept, not analysed)."""
    n_points: int = 0
    """Valid points of the recording in the volume of interest (all, before it exists)."""
    predicted_visible: int | None = None
    """N_v the planner expected of this view (None for the first)."""
    rejected_views: dict = field(default_factory=dict)
    """Candidate poses rejected before scoring, by reason (below the support surface,
    inside the body)."""


@dataclass
class NbvResult:
    """The outcome of ``run_nbv``."""

    cycles: list[Cycle]
    detections: list[Detection]
    wound: int | None
    voi: OrientedBox | None
    base_T_cam: np.ndarray
    """(k, 4, 4) aligned poses of the recordings."""
    stop_reason: str
    failure: str | None = None
    failure_kind: str | None = None
    """``no_wound``, ``unreachable``, ``no_data`` (exit 1)."""
    path_length_m: float = 0.0
    seconds: float = 0.0
    alignment: Any = None
    config: dict = field(default_factory=dict)
    survey_frame: Any = None
    refinement: dict | None = None
    """``refine_in_voi``'s report."""
    completeness: str = "not checked"
    """``complete``, or ``incomplete: <what stayed unseen>`` (``NbvConfig.unseen``)."""
    unseen: dict | None = None
    """``unknown_space.unseen_audit``'s figures at the end of the run."""
    bed: dict | None = None
    """The wound bed's and rim's seen shares on the fused model at the end of the run, as
    ``surfcli measure`` computes them (``bed_check``), the views planned at the unseen bed
    and why the last such plan found none (``UnseenConfig.min_bed_seen``)."""

    @property
    def views(self) -> int:
        return len(self.cycles)

    def raise_if_failed(self) -> None:
        if self.failure:
            cls = UnreachableError if self.failure_kind == "unreachable" else NoAnswerError
            raise cls(self.failure)

    def final_cloud(self, voxel_m: float = 0.001, crop_to_voi: bool = False):
        """All recordings at their aligned poses, voxel-fused (§5.6: 1 mm)."""
        return fuse_recordings([(c.frame, T, c.empty) for c, T in
                                zip(self.cycles, self.base_T_cam)], voxel_m,
                               self.voi if crop_to_voi else None, _filter_sensor(self.config))

    def summary(self) -> dict[str, Any]:
        return {"views": self.views, "stop_reason": self.stop_reason,
                "status": "failed" if self.failure else "ok", "failure": self.failure,
                "failure_kind": self.failure_kind, "wound": self.wound,
                "detections": [d.to_dict() for d in self.detections],
                "path_length_m": round(self.path_length_m, 4),
                "seconds": round(self.seconds, 3),
                "voi": None if self.voi is None else self.voi.to_dict(),
                "refinement": self.refinement,
                "completeness": self.completeness, "unseen": self.unseen, "bed": self.bed,
                "cycles": [{"index": c.index, "classes": c.classes, "dplanes": len(c.dplanes),
                            "hypotheses": len(c.hypotheses), "why_next": c.why,
                            "retired": c.retired, "empty": c.empty,
                            "points": c.n_points, "predicted_visible": c.predicted_visible,
                            "rejected_views": c.rejected_views,
                            "seconds": {k: round(v, 3) for k, v in c.seconds.items()}}
                           for c in self.cycles]}


def fuse_recordings(recordings, voxel_m: float = 0.001, crop=None, sensor=None):
    """``(frame, base_T_cam, empty)`` recordings voxel-fused at their poses (the final
    cloud); empty ones are left out (not aligned: their few points would sit at the
    reported pose); ``crop``: only the points inside this ``OrientedBox``; ``sensor``: the
    model that bounds the mixed-pixel filter (:func:`recording_points`), None: every valid
    pixel."""
    from surfcli.registration.composite import fuse_points
    from surfcli.runs.clouds import Cloud

    P, C = [], []
    for frame, T, empty in recordings:
        if empty:
            continue
        pts, col = recording_points(frame, sensor)
        pts = pts @ T[:3, :3].T + T[:3, 3]
        if crop is not None:
            m = crop.contains(pts)
            pts, col = pts[m], col[m]
        P.append(pts)
        C.append(col)
    if not P or sum(len(p) for p in P) == 0:
        return Cloud(np.zeros((0, 3)))
    return fuse_points(np.concatenate(P), np.concatenate(C), voxel_m)


def _filter_sensor(config: dict):
    """The sensor model whose figures bound the mixed-pixel filter of the final fusion
    (``NbvConfig.mixed_pixel_filter``), or None when the filter is off."""
    if not config.get("mixed_pixel_filter", True) or not config.get("sensor"):
        return None
    from surfcli.rig.sim.sensors import get_sensor

    return get_sensor(config["sensor"])


def recording_points(frame, sensor=None) -> tuple[np.ndarray, np.ndarray]:
    """A recording's valid pixels as (n, 3) camera-frame points and (n, 3) colours; with a
    sensor model, without the pixels at depth discontinuities
    (``registration.depth_edges.sensor_jump_mask``)."""
    if sensor is None:
        return frame.points_cam()
    from surfcli.registration.depth_edges import sensor_jump_mask

    return frame.points_cam(drop=sensor_jump_mask(frame.depth_m, float(frame.K[0, 0]),
                                                  sensor))


def _clear_of(reach, blocked: np.ndarray, radius: float):
    """``reach`` with the poses within ``radius`` of a ``blocked`` position (a pose whose
    joint-space path was blocked) unreachable, so the planner takes them as it takes
    unreachable hypotheses: their sphere slice instead."""
    from surfcli.nbv.planner import Reach

    def check(T):
        T = np.asarray(T, float).reshape(-1, 4, 4)
        ok, why = reach.check(T)
        near = _near_any(T[:, :3, 3], blocked, radius)
        why = np.asarray(why, object).copy()
        why[near] = "the path to a pose this close was blocked"
        return np.asarray(ok, bool) & ~near, why

    return Reach(check)


class _Recording:
    """A frame with its per-pixel points, kept for re-alignment."""

    def __init__(self, frame):
        self.frame = frame
        self.reported = frame.base_T_cam.copy()
        self.pose = frame.base_T_cam.copy()
        self.empty = False


def _survey_poses(rig, config: NbvConfig) -> np.ndarray:
    """Downward survey poses over the scene origin, highest first."""
    h = config.survey_height_m or config.d_rec() + 0.15
    out = []
    for dh in (0.0, -0.05, -0.1, 0.05, -0.15):
        for dx, dy in ((0, 0), (0.05, 0), (-0.05, 0), (0, 0.05), (0, -0.05)):
            T = camera_looking_along(np.array([dx, dy, h + dh]), np.array([0.0, 0, -1]))
            out.append(rig.base_T_scene @ T)
    return np.stack(out)


def run_nbv(rig, config: NbvConfig | None = None, sensor=None,
            on_cycle: Callable[[Cycle], None] | None = None,
            on_step: Callable[[str], None] | None = None,
            depth_scale: float | None = None,
            bed_check: Callable[..., tuple[dict, Any]] | None = None) -> NbvResult:
    """Run the NBV loop on ``rig`` (a ``surfcli.rig.protocols.Rig`` with a ``SimArm``, or
    the hardware arm of ``surfcli.nbv.rigs.build_nbv_hardware``).

    Parameters
    ----------
    rig : Rig
    config : NbvConfig
    sensor : sensor model with K, width, height, min_range, max_range (default: the rig's
        camera's sensor).
    on_cycle : called with each finished ``Cycle`` (the command writes it at once, so a
        later failure keeps it).
    on_step : progress messages.
    depth_scale : metres per depth unit the recordings are stored with (the completeness
        check measures the bed as ``measure`` does on the stored run; default the sensor's,
        else ``frames.DEFAULT_DEPTH_SCALE``).
    bed_check : the wound bed's seen share on the fused recordings,
        ``bed_check(recordings, voxel_m, depth_scale, min_seen, sensor=) -> (figures, bed)``
        (``surfcli.measure.bedcheck.bed_check``, which the ``nbv`` command passes; measure
        sits above this package, so it is handed in). None: no bed check (``bed`` None in
        the result; the unknown-space audit alone decides completeness).
    """
    cfg = config or NbvConfig()
    t_start = time.perf_counter()
    say = on_step or (lambda s: None)
    sensor = sensor or rig.camera.sensor
    cam = Camera.from_sensor(sensor)
    d_rec = cfg.d_rec()
    ccfg = cfg.classify
    if cfg.scale_density:
        ccfg = cl.ClassifyConfig(**{**asdict(ccfg), "min_neighbours": cl.scaled_min_neighbours(
            ccfg.min_neighbours, float(sensor.K[0, 0]), d_rec)})
    arm = rig.robot
    reach = arm_reach(arm.model, rig.tool_T_cam, arm.collider, rig.base_T_scene, arm.sensor,
                      q_ref=lambda: arm.true_joints())
    permitted = getattr(arm, "permitted", None)
    if permitted is not None:  # hardware (nbv/rigs.py): only views inside the safety envelope
        reach = permitted(reach)
    known = KnownScene(rig.base_T_scene, getattr(arm, "collider", None), cfg.occlusion)
    guard = ViewGuard(known)
    reach = guard.wrap(reach)   # below the support or inside the body: rejected first
    kn = known if cfg.occlusion.enabled else None
    gp = GainPlanner(cfg.gain, cam, sensor, reach, rig.base_T_scene, cfg.occlusion, d_rec,
                     cfg.planner.proximity_m) if cfg.gain.enabled else None

    def gain_plan(prev: np.ndarray, hyps_: list[Hypothesis]) -> PlanResult:
        return gp.plan(prev, np.stack([h.base_T_cam for h in hyps_]) if hyps_ else None)

    def replan(prev: np.ndarray, hyps_: list[Hypothesis], inputs_) -> PlanResult:
        """A view again after a blocked path or an empty view: by the predicted gain once it
        has a surface estimate, else by Eq. 1 over the last hypotheses."""
        if gp is not None and gp.est is not None:
            return gain_plan(prev, hyps_)
        return plan_next_view(hyps_, prev, reach, inputs_, cam, cfg.planner, cfg.score)

    if depth_scale is None:
        from surfcli.runs.frames import DEFAULT_DEPTH_SCALE

        depth_scale = float(getattr(sensor, "depth_scale", None) or DEFAULT_DEPTH_SCALE)
    res = NbvResult([], [], None, None, np.zeros((0, 4, 4)), "", config=cfg.to_dict())
    recs: list[_Recording] = []
    from surfcli.registration.align import AlignCache

    align_cache = AlignCache()     # each view prepared, each pair aligned once (§5.3)
    positions: list[np.ndarray] = []
    bed_plans: list[str] = []          # why each view aimed at the unseen bed was taken

    def check_bed() -> tuple[dict, Any]:
        t_b = time.perf_counter()
        info, bed = bed_check([(r.frame, r.pose, r.empty) for r in recs], cfg.final_voxel_m,
                              depth_scale, cfg.unseen.min_bed_seen,
                              sensor=_filter_sensor(res.config))
        info["seconds"] = round(time.perf_counter() - t_b, 3)
        return info, bed

    def bed_gate() -> tuple[PlanResult | None, tuple | None]:
        """At a stop with views left: the bed's seen share on the fused model as it would
        be written (the end-of-run refinement applied); below ``min_bed_seen``, a view
        aimed at the unseen bed. Returns (plan, None) to go on (the poses as before the
        refinement), or (None, (refinement, figures)) to stop with them."""
        if not (cfg.unseen.enabled and cfg.unseen.bed_views) or res.voi is None or \
                bed_check is None:
            return None, None
        saved = [r.pose.copy() for r in recs]
        refinement = (refine_in_voi(recs, res.voi, cfg)
                      if cfg.refine_in_voi and len(recs) >= 2 else None)
        info, bed = check_bed()
        if bed is not None and info["missing"]:
            pl = _plan_bed(bed, np.stack(positions), reach, guard, kn, cam, d_rec, cfg,
                           recs[-1].pose[:3, 3])
            if pl.base_T_cam is not None:
                for r, T in zip(recs, saved):
                    r.pose = T
                bed_plans.append(pl.why)
                say(f"bed seen {100 * info['seen_share']:.1f} % (< "
                    f"{100 * cfg.unseen.min_bed_seen:g} %), rim {100 * info['rim_seen_share']:.1f}"
                    f" %: {pl.why}")
                return pl, None
            info["plan"] = pl.why
        return None, (refinement, info)

    def finish(stop: str, failure: str | None = None, kind: str | None = None,
               pre: tuple | None = None) -> NbvResult:
        res.stop_reason = stop
        res.failure, res.failure_kind = failure, kind
        if pre is not None:            # refined and measured by the bed gate
            res.refinement = pre[0]
        elif cfg.refine_in_voi and len(recs) >= 2 and res.voi is not None:
            res.refinement = refine_in_voi(recs, res.voi, cfg)
        seen = [(r.frame, r.pose) for r in recs if not r.empty]
        if failure is None and cfg.unseen.enabled and res.voi is not None and seen:
            t_a = time.perf_counter()
            known.set_recordings(seen)
            a = unseen_audit(seen, res.voi, cfg.unknown, cam, known, reach,
                             rig.base_T_scene[:3, 2], d_rec, cfg.seed,
                             reach_above_mm=cfg.unseen.max_unseen_depth_mm)
            a["seconds"] = round(time.perf_counter() - t_a, 3)
            res.unseen = a
            if a["unseen_depth_mm"] > cfg.unseen.max_unseen_depth_mm:
                share = a["reachable_share"] or 0.0
                res.completeness = (
                    f"incomplete: {a['volume_cm3']:.1f} cm^3 of the volume of interest "
                    f"unseen ({a['unseen_depth_mm']:.1f} mm over its "
                    f"{a['opening_cm2']:.0f} cm^2 opening; unknown space beside what the "
                    f"rays crossed: under a rim, behind a wall, in a tunnel); the candidate "
                    f"views the arm can take reach {share:.0%} of it, none reaches the "
                    f"other {1 - share:.0%}")
                if stop == "complete":
                    res.stop_reason = res.completeness
            else:
                res.completeness = "complete"
            # the bed's seen share as measure computes it on the final cloud
            info = (pre[1] if pre is not None and pre[1] is not None else
                    check_bed()[0] if bed_check is not None else None)
            if info is not None:
                info["views_planned"] = len(bed_plans)
                info["plans"] = list(bed_plans)
                info["loop_stop"] = stop
                res.bed = info
                if info["missing"]:
                    why = info.get("plan") or ("no view left (max views)"
                                               if stop == "max views"
                                               else f"the loop stopped: {stop}")
                    text = "incomplete: " + "; ".join(info["missing"])
                    rest = res.completeness[len("incomplete: "):]
                    res.completeness = (text if res.completeness == "complete"
                                        else f"{text}; {rest}")
                    res.stop_reason = f"{text} ({why})"
        res.base_T_cam = np.stack([r.pose for r in recs]) if recs else np.zeros((0, 4, 4))
        res.seconds = time.perf_counter() - t_start
        return res

    # -- 1. survey and detection (§5.1) ------------------------------------------------------
    detector = get_detector(cfg.detector, cfg.detector_model)
    if gp is not None:
        gp.wound_mask = getattr(detector, "mask", None)
    S = _survey_poses(rig, cfg)
    ok, _ = reach.check(S)
    if not ok.any():
        return finish("unreachable", "no survey pose over the scene is reachable", "unreachable")
    survey_T = S[int(np.argmax(ok))]
    rig.move_camera(survey_T)
    survey = rig.capture()
    res.survey_frame = survey
    if not np.any(survey.depth_m > 0):
        return finish("no data", "the scanner returned no depth at the survey pose", "no_data")
    res.detections = detector.detect(survey.color)
    try:
        k, det = choose_wound(res.detections, cfg.wound)
        res.wound = k
        fp = first_pose(survey.depth_m, survey.K, survey.base_T_cam, det.box, d_rec)
    except NoAnswerError as exc:
        return finish("no wound", exc.message, "no_wound")
    say(f"wound {k} at {np.round(fp.point, 3).tolist()} (base frame)")
    first = Hypothesis(fp.base_T_cam, "first", 0, fp.point.copy())
    first.score = 0.0
    # the first view is aimed at the detection: nothing is known yet, so nothing is deficient
    first_cfg = replace(cfg.planner, min_visible=0)
    plan = plan_next_view([first], np.zeros((0, 3)), reach, _score_inputs(survey_T[:3, 3],
                          None, None, []), cam, first_cfg, cfg.score)
    if plan.base_T_cam is None:
        return finish("unreachable", "the wound is outside every reachable view (first pose "
                      "and its sphere slice)", "unreachable")
    next_T, why = plan.base_T_cam, "first pose: " + plan.why
    prev_pos = rig.robot.true_pose() @ rig.tool_T_cam

    state = cl.PointClasses()
    last_inputs: dict = {}
    best_nv = 0
    dplanes: list[DPlane] = []
    retired_planes: list[DPlane] = []
    retired = np.zeros(0, bool)             # frontier points retired (retire_frontier_deg)
    next_id = 0
    for k in range(cfg.max_views):
        sec: dict[str, float] = {}
        t0 = time.perf_counter()
        moved, blocked = False, []
        retries = cfg.gain.max_blocked_retries if gp is not None else cfg.max_blocked_retries
        for _attempt in range(retries + 1):
            try:
                rig.move_camera(next_T)
                moved = True
                break
            except UnreachableError as exc:
                # the pose is reachable but the joint-space path to it is not (collision on
                # the way): treat it as visited for the proximity check and plan again
                blocked.append(next_T[:3, 3].copy())
                say(f"view {k}: path blocked ({exc.message}); re-planning")
                if k == 0 or not res.cycles:
                    # the first view: another pose of its sphere slice, clear of the blocked
                    pl = plan_next_view([first], np.zeros((0, 3)),
                                        _clear_of(reach, np.stack(blocked),
                                                  cfg.planner.proximity_m),
                                        _score_inputs(survey_T[:3, 3], None, None, []), cam,
                                        first_cfg, cfg.score)
                    if pl.base_T_cam is None:
                        return finish("unreachable", f"the arm could not move to view {k}: "
                                      f"{exc.message}; no other first pose is reachable "
                                      "clear of the blocked ones", "unreachable")
                    next_T, why = pl.base_T_cam, "first pose: " + pl.why + \
                        " (after a blocked path)"
                    continue
                last = res.cycles[-1]
                pl = replan(np.vstack([np.stack(positions)] + [np.stack(blocked)]),
                            last.hypotheses, last_inputs)
                if pl.base_T_cam is None and cfg.unknown.enabled:
                    pl = _plan_unknown(recs, res.voi, rig.base_T_scene,
                                       np.vstack([np.stack(positions), np.stack(blocked)]),
                                       reach, known, cam, d_rec, cfg) or pl
                if pl.base_T_cam is None:
                    return finish("no reachable hypothesis")
                next_T, why = pl.base_T_cam, pl.why + " (after a blocked path)"
        if not moved:
            return finish("no reachable hypothesis")
        frame = rig.capture(index=k)
        sec["record"] = time.perf_counter() - t0
        res.path_length_m += float(np.linalg.norm(next_T[:3, 3] - prev_pos[:3, 3]))
        prev_pos = next_T
        rec = _Recording(frame)
        recs.append(rec)
        positions.append(frame.base_T_cam[:3, 3].copy())
        n_pts = _points_in_volume(frame, res.voi)
        # what the planner expected of this view: the gain planner's predicted gain, or the
        # N_v of the pose §5.6 chose (the hypothesis' or the sphere pose's standing in for it)
        predicted = None if k == 0 or plan is None else \
            plan.counts.get("predicted_gain", plan.counts.get("predicted_visible"))
        if n_pts < cfg.occlusion.min_view_points:
            # a view that returns little or nothing: kept and recorded, its pose counted as
            # visited, and the next view planned from what was known before it
            rec.empty = True
            say(f"view {k}: {n_pts} points in the volume (< "
                f"{cfg.occlusion.min_view_points}): empty; re-planning")
            snap = {"points": state.points[state.in_voi].astype(np.float32),
                    "classes": state.classes()[state.in_voi],
                    "recording": state.recording[state.in_voi]} if len(state.points) else \
                {"points": np.zeros((0, 3), np.float32), "classes": np.zeros(0, np.int8),
                 "recording": np.zeros(0, np.int64)}
            cyc = Cycle(k, next_T.copy(), rec.pose.copy(), frame, state.counts(), 0,
                        list(dplanes), [], [], None, why, None, sec, snap, res.voi,
                        empty=True, n_points=n_pts, predicted_visible=predicted,
                        rejected_views=dict(guard.counts))
            guard.counts.clear()
            res.cycles.append(cyc)
            if k + 1 >= cfg.max_views:
                if on_cycle:
                    on_cycle(cyc)
                return finish("max views")
            if k == 0 or not res.cycles[:-1]:
                pl = plan_next_view([first], np.stack(positions), reach, _score_inputs(
                    survey_T[:3, 3], None, None, []), cam, first_cfg, cfg.score)
                hyps_prev = [first]
            else:
                hyps_prev = next(c for c in reversed(res.cycles) if not c.empty).hypotheses
                pl = replan(np.stack(positions), hyps_prev, last_inputs)
            cyc.plan, cyc.hypotheses = pl, hyps_prev
            if on_cycle:
                on_cycle(cyc)
            if pl.base_T_cam is None:
                stop = "no reachable hypothesis"
                if not any(not r.empty for r in recs):
                    return finish("no data", f"every first view returned fewer than "
                                  f"{cfg.occlusion.min_view_points} points", "no_data")
                return finish(stop + " (after an empty view)")
            plan = pl
            next_T, why = pl.base_T_cam, pl.why + " (after an empty view)"
            continue
        # -- VOI from the first recording (§5.2) ------------------------------------------
        if res.voi is None:
            dets = detector.detect(frame.color)
            if not dets:
                recs.pop()
                positions.pop()
                return finish("no wound", "no wound detected in the first recording",
                              "no_wound")
            # the one nearest the image centre is the wound the camera was aimed at
            c = np.array([frame.depth_m.shape[1] / 2, frame.depth_m.shape[0] / 2])
            d0 = min(dets, key=lambda d: float(np.sum((np.array(d.centre) - c) ** 2)))
            try:
                res.voi = volume_of_interest(frame.depth_m, frame.K, frame.base_T_cam, d0.box,
                                             cfg.voi_inflate, lateral_depth_factor=cfg
                                             .voi_lateral_depth_factor)
            except NoAnswerError as exc:
                return finish("no wound", exc.message, "no_wound")
        # -- alignment (§5.3) ----------------------------------------------------------------
        t0 = time.perf_counter()
        align_info = None
        if sum(not r.empty for r in recs) >= 2:
            align_info = _align(recs, cfg, res, align_cache)
            say(f"view {k}: aligned ({align_info['status']})")
        sec["align"] = time.perf_counter() - t0
        # re-place the analysis cloud at the refined poses
        corr = [r.pose @ np.linalg.inv(getattr(r, "_analysed", r.pose)) for r in recs[:-1]
                if not r.empty]
        if corr:
            state.moved(np.stack(corr))
        for r in recs:
            r._analysed = r.pose.copy()
        if kn is not None or cfg.unknown.enabled:   # the unknown-space gain needs it too
            t_k = time.perf_counter()
            kn.set_recordings([(r.frame, r.pose) for r in recs if not r.empty])
            sec["known_model"] = time.perf_counter() - t_k
        # -- classification (§5.4) ------------------------------------------------------------
        t0 = time.perf_counter()
        pts_cam, _ = frame.points_cam()
        v, u = np.nonzero(frame.depth_m > 0)
        P = pts_cam @ rec.pose[:3, :3].T + rec.pose[:3, 3]
        near = res.voi.contains(P, cfg.voi_margin_m)
        inside = res.voi.contains(P)
        mask = np.zeros(frame.depth_m.shape, bool)
        mask[v[inside], u[inside]] = True
        edge_img = cl.detect_edge_pixels(frame.depth_m, mask, ccfg.edge_threshold_m,
                                         ccfg.edge_gap_px)
        is_edge = edge_img[v, u]
        e_idx = np.flatnonzero(is_edge & inside)
        # Alg. 5 trees: only the points that can be within r of the edge points asked about
        # (the same answers as trees over all points)
        r5 = cfg.dplane.overlap_radius_m
        old_tree = near_tree(state.points, P[e_idx], r5)
        open_planes = dplanes + retired_planes
        old_edges = np.concatenate([p.edges for p in open_planes]) if open_planes else \
            np.zeros((0, 3))
        new_tree = near_tree(P[near], old_edges, r5)
        state = cl.classify_points(state, P[near], inside[near], is_edge[near], k, ccfg)
        sec["classify"] = time.perf_counter() - t0
        # -- hypotheses (§5.5) ---------------------------------------------------------------
        t0 = time.perf_counter()
        dplanes = invalidate_old(dplanes, new_tree, cfg.dplane)
        # a retired DPlane makes no hypothesis, but stays open (the far side of its depth
        # jump unseen) until Alg. 5 invalidates it: what the stop reports as not seen
        retired_planes = invalidate_old(retired_planes, new_tree, cfg.dplane)
        new_planes, rejected = find_dplanes(np.column_stack((u[e_idx], v[e_idx])), P[e_idx],
                                            rec.pose[:3, 3], old_tree, k, next_id, cfg.dplane)
        next_id += len(new_planes) + 1
        dplanes = dplanes + new_planes
        all_T = np.stack([r.pose for r in recs if not r.empty])
        dplanes, gone = retire_viewed(dplanes, all_T, cam, cfg.dplane)
        retired_planes += gone
        # frontier retirement (NbvConfig.retire_frontier_deg)
        n_new = len(state.points) - len(retired)
        retired = np.concatenate([retired, np.zeros(n_new, bool)])
        fr = np.flatnonzero(state.frontier & ~retired)
        fr, f_weight = subsample_frontier(fr, cfg.max_frontier_points, cfg.seed + k)
        # normals (PCA of the 24 nearest points) toward the recording that saw each point
        # (the recording index counts empty views too: every recording's position)
        rec_pos = np.stack([r.pose[:3, 3] for r in recs])
        nrm = estimate_normals(state.points, state.points[fr], rec_pos[state.recording[fr]])
        if cfg.retire_frontier_deg > 0 and len(fr):
            vis_r = visible(all_T, state.points[fr], nrm, cam, cfg.retire_frontier_deg)
            if kn is not None:   # seen means a free line of sight too
                vis_r = kn.filter_visible(all_T, state.points[fr], vis_r)
            seen = vis_r.any(axis=0)
            retired[fr[seen]] = True
            fr, nrm = fr[~seen], nrm[~seen]
        f_idx = fr
        f_pts = state.points[f_idx]
        f_nrm = nrm
        hyps, _ = frontier_hypotheses(f_pts, f_nrm, d_rec, cfg.frontier,
                                      n_total=int(round(f_weight * len(f_pts))))
        hyps += dplane_hypotheses(dplanes, d_rec)
        inputs = _score_inputs(rec.pose[:3, 3], f_pts, f_nrm, dplanes, f_weight, kn)
        last_inputs = inputs
        hyps = _guarded(hyps, guard)
        _score(hyps, cam, cfg, inputs)
        if cfg.refine.hemisphere:
            H = hemisphere_candidates(res.voi.centre, rig.base_T_scene[:3, 2], d_rec, reach,
                                      cfg.refine)
            extra = [Hypothesis(T, "hemisphere", 0, res.voi.centre.copy()) for T in H]
            _score(extra, cam, cfg, inputs)
            # a view that sees no deficient point is no hypothesis (it would be taken for
            # its distance term alone)
            hyps += [h for h in extra if h.n_visible > 0]
        if hyps and cfg.refine.top > 0:
            # denser candidates around the best ones (not only one pose per cluster)
            best = sorted(range(len(hyps)), key=lambda i: -hyps[i].score)[:cfg.refine.top]
            extra = [Hypothesis(T, "refined", hyps[i].size, hyps[i].target.copy(), parent=i)
                     for i in best for T in local_candidates(hyps[i], cfg.refine)]
            extra = _guarded(extra, guard)
            _score(extra, cam, cfg, inputs)
            hyps += extra
        sec["hypotheses"] = time.perf_counter() - t0
        # -- recording position (§5.6) -------------------------------------------------------
        t0 = time.perf_counter()
        plan = None
        if k + 1 < cfg.max_views and gp is not None:
            used = [r for r in recs if not r.empty]
            gp.update([(r.frame, r.pose) for r in used], np.stack([r.pose for r in used]),
                      res.voi)
            plan = gain_plan(np.stack(positions), hyps)
        elif k + 1 < cfg.max_views:
            pcfg = replace(cfg.planner, min_visible=max(cfg.planner.min_visible,
                                                        int(cfg.min_gain_ratio * best_nv)))
            plan = plan_next_view(hyps, np.stack(positions), reach, inputs, cam, pcfg,
                                  cfg.score)
            if plan.base_T_cam is not None and plan.chosen >= 0:
                best_nv = max(best_nv, hyps[plan.chosen].n_visible)
            if plan.base_T_cam is None and cfg.unknown.enabled:
                t_u = time.perf_counter()
                plan = _plan_unknown(recs, res.voi, rig.base_T_scene, np.stack(positions),
                                     reach, known, cam, d_rec, cfg) or plan
                sec["unknown_space"] = time.perf_counter() - t_u
        sec["plan"] = time.perf_counter() - t0
        cyc = Cycle(k, next_T.copy(), rec.pose.copy(), frame, state.counts(),
                    int(edge_img.sum()), list(dplanes), rejected, hyps, plan,
                    why, align_info, sec,
                    {"points": state.points[state.in_voi].astype(np.float32),
                     "classes": state.classes()[state.in_voi],
                     "recording": state.recording[state.in_voi]}, res.voi,
                    n_points=n_pts, predicted_visible=predicted,
                    rejected_views=dict(guard.counts))
        guard.counts.clear()
        res.cycles.append(cyc)
        if on_cycle:
            on_cycle(cyc)
        cyc.retired = {"frontier_points": int(retired.sum()),
                       "dplanes": len(retired_planes)}
        say(f"view {k}: {cyc.classes['frontier']} frontier ({int(retired.sum())} retired), "
            f"{len(dplanes)} DPlanes ({len(retired_planes)} retired), {len(hyps)} hypotheses")
        if plan is None:
            return finish("max views")
        if plan.base_T_cam is None:
            if gp is not None:
                # below the gain threshold: as complete as the candidate views can make it
                # (the end-of-run checks may still say what stayed unseen); no candidate at
                # all: none reachable
                stop = "complete" if plan.stop == "complete" else "no reachable hypothesis"
            else:
                stop = "complete" if not hyps else "no reachable hypothesis"
            # the bed as measure sees it: views aimed at what it did not see, or the stop
            bed_plan, pre = bed_gate()
            if bed_plan is None:
                return finish(stop, pre=pre)
            plan = bed_plan
        next_T, why = plan.base_T_cam, plan.why
    return finish("max views")


def refine_in_voi(recs: list[_Recording], voi: OrientedBox, cfg: NbvConfig) -> dict:
    """``NbvConfig.refine_in_voi``: one pass, recordings 1..k-1 in order, each against the
    union of all others at their current poses. Poses are updated in place; a refinement
    with fitness under 0.5 is rejected (the pose kept)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    pts = []
    for r in recs:
        p, _ = r.frame.points_cam()
        pts.append(p)
    out = []
    for i in range(1, len(recs)):
        if recs[i].empty:
            continue
        tgt = np.concatenate([pts[j] @ recs[j].pose[:3, :3].T + recs[j].pose[:3, 3]
                              for j in range(len(recs)) if j != i and not recs[j].empty])
        tgt = tgt[voi.contains(tgt, cfg.voi_margin_m)]
        src = pts[i] @ recs[i].pose[:3, :3].T + recs[i].pose[:3, 3]
        src = src[voi.contains(src, cfg.voi_margin_m)]
        if len(src) < 100 or len(tgt) < 100:
            out.append({"recording": i, "status": "too few points"})
            continue
        T = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt)).voxel_down_sample(0.001)
        T.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.004, max_nn=30))
        S = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src)).voxel_down_sample(0.001)
        D = np.eye(4)
        fit = rmse = 0.0
        for w in (0.003, 0.001):
            with open3d_one_thread():   # a parallel sum differs in its last bits per run
                r_ = reg.registration_icp(S, T, w, D,
                                          reg.TransformationEstimationPointToPlane(),
                                          reg.ICPConvergenceCriteria(max_iteration=30))
            D, fit, rmse = np.asarray(r_.transformation), r_.fitness, r_.inlier_rmse
        if fit >= 0.5:
            recs[i].pose = D @ recs[i].pose
        out.append({"recording": i, "fitness": round(float(fit), 3),
                    "rmse_mm": round(1000 * float(rmse), 3),
                    "shift_mm": round(1000 * float(np.linalg.norm(D[:3, 3])), 3),
                    "status": "ok" if fit >= 0.5 else "rejected"})
    return {"recordings": out}


def subsample_frontier(idx: np.ndarray, cap: int | None, seed: int
                       ) -> tuple[np.ndarray, float]:
    """(subset, weight): ``idx`` itself and 1.0 when it has at most ``cap`` entries, else a
    seeded random subset of ``cap`` (sorted) and len(idx) / cap
    (``NbvConfig.max_frontier_points``)."""
    idx = np.asarray(idx, np.int64)
    if cap is None or len(idx) <= cap:
        return idx, 1.0
    sub = np.sort(np.random.default_rng(seed).choice(idx, int(cap), replace=False))
    return sub, len(idx) / len(sub)


def _plan_unknown(recs, voi, base_T_scene, positions, reach, known, cam, d_rec: float,
                  cfg: NbvConfig) -> PlanResult | None:
    """The best reachable unknown-space view (``unknown_space``), or None: views at d_rec
    about the largest frontier clusters of the recordings' voxel map, away from earlier
    recording positions (``PlannerConfig.proximity_m``), scored by the unknown cells they
    reach; at least ``min_gain_cells``."""
    from surfcli.nbv import unknown_space as us

    uc = cfg.unknown
    vm = us.build_map([(r.frame, r.pose) for r in recs if not r.empty], voi, uc)
    clusters = us.frontier_clusters(vm, uc.clusters)
    cells = vm.unknown_near_frontier()
    if not clusters or not len(cells):
        return None
    if len(cells) > uc.max_target_cells:
        rng = np.random.default_rng(cfg.seed + len(recs))
        cells = cells[np.sort(rng.choice(len(cells), uc.max_target_cells, replace=False))]
    T, _ = us.candidate_views(np.array([c for c, _ in clusters]), base_T_scene[:3, 2], d_rec, uc)
    T = T[~_near_any(T[:, :3, 3], positions, cfg.planner.proximity_m)]
    if not len(T):
        return None
    ok, _ = reach.check(T)
    T = T[ok]
    if not len(T):
        return None
    gain = us.unknown_gain(T, vm.centres(cells), cam, known, end_tolerance_m=0.0)
    j = int(np.argmax(gain))
    if gain[j] < uc.min_gain_cells:
        return None
    return PlanResult(T[j].copy(), -1, False, f"unknown space: reaches {int(gain[j])} of "
                      f"{len(cells)} unknown cells at the frontier ({len(clusters)} clusters, "
                      f"{len(T)} reachable views)", 0, 0, {"unknown": vm.counts()})


def _plan_bed(bed, positions: np.ndarray, reach, guard: ViewGuard, known, cam: Camera,
              d_rec: float, cfg: NbvConfig, prev_position: np.ndarray) -> PlanResult:
    """A view aimed at the wound bed that the fused model's plan view did not see
    (``WoundBed.unseen_targets``: one target per 1 mm cell of the unseen pixels inside the
    rim, on the surface measure interpolates there, normal along the skin's). The targets
    are clustered as Alg. 3 clusters frontier points (k-means over position and view
    direction, noc = 1 + n/200); about each cluster's point, views at d_rec on the
    unknown-space candidates' directions (``unknown_space.candidate_views``: polar 0-60 deg
    x 12 azimuths) about the skin normal, aimed at it (the view along the normal is the
    one that missed them, so an oblique one past the occluding wall or rim is what can see
    them); the view guard, Eq. 1 with the targets as the deficient points (occluded by the
    known scene when ``known``), and §5.6's planner (reach, sphere slice, proximity to
    earlier recordings), taking only a view that sees at least one target.
    ``stop = "incomplete"`` when none does."""
    from surfcli.nbv.unknown_space import candidate_views

    pts, nrm = bed.unseen_targets(1e-3)
    if not len(pts):
        return PlanResult(None, -1, False, "no unseen bed inside the rim to aim at", 0, 0,
                          {}, stop="incomplete")
    clusters, _ = frontier_hypotheses(pts, nrm, d_rec,
                                      replace(cfg.frontier, min_frontier_points=1))
    centres = np.array([h.base_T_cam[:3, 3] + d_rec * h.base_T_cam[:3, 2] for h in clusters])
    T, idx = candidate_views(centres, np.asarray(bed.frame.n, float), d_rec, cfg.unknown)
    hyps = [Hypothesis(T[i], "unseen bed", clusters[j].size, centres[j].copy())
            for i, j in enumerate(idx)]
    n_cand = len(hyps)
    hyps = _guarded(hyps, guard)
    inputs = _score_inputs(prev_position, pts, nrm, [], 1.0, known)
    _score(hyps, cam, cfg, inputs)
    pcfg = replace(cfg.planner, min_visible=max(1, cfg.planner.min_visible))
    plan = plan_next_view(hyps, positions, reach, inputs, cam, pcfg, cfg.score)
    what = (f"{len(pts)} unseen bed targets of 1 mm in {len(centres)} clusters, "
            f"{n_cand} candidate views, {len(hyps)} past the view guard")
    if plan.base_T_cam is None:
        plan.stop = "incomplete"
        plan.why = f"no reachable view clear of earlier recordings sees the unseen bed ({what})"
        return plan
    plan.why = f"unseen bed ({what}): " + plan.why
    return plan


def _near_any(P: np.ndarray, prev: np.ndarray, radius: float) -> np.ndarray:
    prev = np.asarray(prev, float).reshape(-1, 3)
    if not len(prev):
        return np.zeros(len(P), bool)
    return np.any(np.linalg.norm(P[:, None] - prev[None], axis=2) < radius, axis=1)


def _points_in_volume(frame, voi) -> int:
    """Valid points of ``frame`` inside ``voi`` (all valid points while there is none)."""
    if voi is None:
        return int(np.count_nonzero(frame.depth_m > 0))
    p, _ = frame.points_cam()
    if not len(p):
        return 0
    T = frame.base_T_cam
    return int(np.count_nonzero(voi.contains(p @ T[:3, :3].T + T[:3, 3])))


def _guarded(hyps: list[Hypothesis], guard: ViewGuard) -> list[Hypothesis]:
    """The hypotheses whose pose the guard accepts (the rest counted in ``guard.counts``)."""
    if not hyps:
        return hyps
    ok, _ = guard.check(np.stack([h.base_T_cam for h in hyps]))
    return [h for h, o in zip(hyps, ok) if o]


def _score(hyps: list[Hypothesis], cam: Camera, cfg: NbvConfig, inputs: dict) -> None:
    """Eq. 1 for ``hyps`` (in place)."""
    if not hyps:
        return
    T = np.stack([h.base_T_cam for h in hyps])
    s, nv, dist = score_poses(T, np.array([h.size for h in hyps]), cam=cam, config=cfg.score,
                              **inputs)
    for h, a, b, c_ in zip(hyps, s, nv, dist):
        h.score, h.n_visible, h.distance_m = float(a), int(b), float(c_)


def _score_inputs(prev, f_pts, f_nrm, dplanes, f_weight: float = 1.0, known=None) -> dict:
    z3 = np.zeros((0, 3))
    return {"previous_position": np.asarray(prev, float), "frontier_weight": float(f_weight),
            "known": known,
            "frontier_points": z3 if f_pts is None else f_pts,
            "frontier_normals": z3 if f_nrm is None else f_nrm,
            "dplane_centres": np.array([p.centre for p in dplanes]).reshape(-1, 3),
            "dplane_normals": np.array([p.normal for p in dplanes]).reshape(-1, 3),
            "dplane_sizes": np.array([len(p.edges) for p in dplanes], np.int64)}


def _align(recs: list[_Recording], cfg: NbvConfig, res: NbvResult, cache=None) -> dict:
    """§5.3 through ``surfcli.registration``: pairwise for two recordings, pose graph from
    three on (``align_recordings`` decides by the count). ``cache`` (an ``AlignCache`` the
    loop keeps) prepares each recording and aligns each pair once: every cycle re-aligns
    all views, and only the new view's pairs are new. The reported poses are the prior;
    a failed alignment keeps them (and is reported), and so does one that moves a camera
    farther from its reported pose than the arm's error allows
    (``NbvConfig.max_pose_disagreement_*``). Empty recordings are left out."""
    from surfcli.registration.align import AlignConfig, Recording, align_recordings
    from surfcli.runs.clouds import Cloud

    rs = []
    used = [r for r in recs if not r.empty]
    for i, r in enumerate(used):
        f = r.frame
        s = cfg.registration_stride
        d = f.depth_m[::s, ::s]
        v, u = np.nonzero(d > 0)
        z = d[v, u].astype(np.float64)
        u, v = u * s, v * s
        pc = np.column_stack(((u - f.K[0, 2]) * z / f.K[0, 0], (v - f.K[1, 2]) * z / f.K[1, 1],
                              z))
        T = r.reported
        rs.append(Recording(f"view_{i}", Cloud(pc @ T[:3, :3].T + T[:3, 3], f.color[v, u]),
                            T.copy(), T[:3, 3].copy(), f.base_T_cam_true))
    a = align_recordings(rs, AlignConfig(), trusted_prior=True, cache=cache)
    res.alignment = a
    if a.failed:
        return {"status": "failed", "reason": a.failed, "pose_graph": a.pose_graph}
    worst_m, worst_deg = pose_disagreement(np.stack([r.reported for r in used]),
                                           a.ref_T_input)
    if worst_m > cfg.max_pose_disagreement_m or worst_deg > cfg.max_pose_disagreement_deg:
        return {"status": "rejected", "reason": f"the alignment moves a camera "
                f"{1000 * worst_m:.1f} mm / {worst_deg:.2f} deg from the arm's reported pose "
                f"(limits {1000 * cfg.max_pose_disagreement_m:.0f} mm / "
                f"{cfg.max_pose_disagreement_deg:g} deg): kept the previous poses",
                "pose_graph": a.pose_graph}
    for r, T in zip(used, a.ref_T_input):
        r.pose = T.copy()
    return {"status": "ok", "pose_graph": a.pose_graph, "seconds": round(a.seconds, 3),
            "max_disagreement_mm": round(1000 * worst_m, 2),
            "max_disagreement_deg": round(worst_deg, 3)}


def pose_disagreement(reported: np.ndarray, aligned: np.ndarray) -> tuple[float, float]:
    """Largest camera-centre distance (m) and rotation angle (deg) between ``aligned`` and
    ``reported`` poses (k, 4, 4) of the same recordings."""
    R, A = np.asarray(reported, float), np.asarray(aligned, float)
    dt = np.linalg.norm(A[:, :3, 3] - R[:, :3, 3], axis=1)
    tr = np.einsum("kij,kij->k", A[:, :3, :3], R[:, :3, :3])   # trace(A R^T)
    ang = np.degrees(np.arccos(np.clip((tr - 1) / 2, -1.0, 1.0)))
    return float(dt.max(initial=0.0)), float(ang.max(initial=0.0))
