"""Next view by predicted coverage gain (not in Filko): the coverage a candidate view is
predicted to add, computed as the exact oracle of ``nbv/evaluation.py`` computes coverage,
but on the current *estimate* of the surface instead of the phantom's ground truth.

Why: Eq. 1 scores a view by the frontier points and DPlane edges it sees, the border of what
was recorded. After two views of a cavity that border lies on the walls, seen edge-on, and
the views that see most of it add little new surface (docs/nbv.md, "Where the greedy NBV
loses coverage against the oracle"). Scoring a view by the surface it would record that no
earlier view recorded is the greedy step of the maximum-coverage problem the oracle solves.

The estimate (``build_estimate``), in the volume of interest grown laterally by
``GainConfig.margin_m`` (undermined walls lie under the rim, outside a box of the opening):

- **recorded samples**: the recordings' points at their aligned poses, one per
  ``voxel_m`` cell (the mean of the cell's points), with PCA normals (24 nearest of the
  1 mm-fused points); two-sided, as the oracle's (the ray cast decides the side);
- **completion samples**: the unknown cells of the recordings' voxel map
  (``unknown_space.VoxelMap``, carved by the recordings' rays) that border free space and
  no occupied cell (with ``completion_under_recorded``, only those with a recorded cell
  above them): the nearest place the unrecorded surface under a rim or behind a wall can
  be; one-sided, the normal pointing into the free space next to it (the gradient of the
  free-cell indicator).

Visibility of a sample from a camera pose (``predicted_visible``), the oracle's
(``evaluation.views_see``) with the estimate in place of the scene: inside the frustum,
incidence within the sensor's dropout onset (``grazing_start_deg``, 60 deg), and a free
line of sight from the camera centre and from the emitter (one baseline along camera x)
against the support plane, the recordings' range-image meshes and the boundary of the
unknown space (``unknown_mesh``: faces between unknown and free cells; what has never been
seen may be tissue). The collider's patient surface is not used: on the simulated rig it is
the phantom's ground truth.

A sample is covered when some recorded view sees it by that test (a wall recorded only at
grazing incidence is not: the density rule of Alg. 2 does not count it either). The gain of
a candidate: the uncovered samples it sees (samples are one per cell, so a count is an area
in cells). Candidates (``GainPlanner.plan``): the hemisphere of ``planner.
hemisphere_candidates`` about the volume's centre at d_rec, Filko's hypothesis poses, and
``planner.local_candidates`` around the best ``refine_top`` of them; all through the arm's
reach and the view guard, none within ``PlannerConfig.proximity_m`` of an earlier recording.
Greedy on the gain; the loop stops when the best gain is below ``min_gain_share`` of the
estimate's samples. With ``GainConfig.joint`` the view recorded is instead one of a set
chosen jointly on the predicted visibility (greedy set cover and 1-swap local search,
``nbv/cover.py``), the recordings' coverage fixed, the set re-planned after each recording.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from surfcli.nbv.unknown_space import (FREE, OCCUPIED, UNKNOWN, UnknownSpaceConfig, VoxelMap,
                                       build_map)
from surfcli.nbv.voi import OrientedBox


@dataclass
class GainConfig:
    """Next view by predicted coverage gain (``surfcli/nbv/gain.py``; not in the paper)."""

    enabled: bool = False
    """Choose views by predicted gain; False: Filko's Eq. 1 planner (``plan_next_view``)."""
    voxel_m: float = 0.003
    """Sample spacing of the estimate and cell size of its voxel map (a sample stands for
    about voxel_m^2 of surface)."""
    margin_m: float = 0.02
    """Lateral growth of the volume of interest for the estimate."""
    completion: bool = True
    """Add the unknown cells bordering free space as predicted surface; False: the
    recorded surface only."""
    completion_under_recorded: bool = False
    """Complete only unknown cells with a recorded cell above them (``completion_samples``
    with ``up``). A trade-off, measured (docs/nbv.md, variants C and D): on, the venous
    ulcer takes 2 views (unknown space beside the leg in the margin is not completed);
    off, it takes 3 on seeds 1-2 (the oracle needs 1), but on wound-pressure the second
    view is better (63.7-66.6 against 56.6-57.3 % on the oracle's visibility, seeds 0-2:
    with the rule, cells of the hidden walls without a recorded cell straight above them
    are dropped too). Off, as the pressure ulcer is where the view choice matters."""
    completion_weight: float = 2.0
    """Weight of a completion sample in the gain (a recorded sample weighs 1): a completion
    cell stands for the unrecorded surface somewhere behind the border of the unknown
    space, of which the border is only the part nearest to free space."""
    ray_stride_px: int = 3
    """Pixel stride of the rays that carve the voxel map."""
    min_gain_share: float = 0.04
    """Stop when the chosen view's predicted gain on the counted samples (with
    ``wound_only``: the recorded wound tissue and the completion) is below this share of
    their (weighted) total."""
    refine_top: int = 5
    """Candidates (best gain first) that get ``planner.local_candidates`` around them."""
    lookahead: int = 1
    """1: greedy (the view of largest gain). 2: the best pair of views among the
    ``lookahead_top`` best candidates (the largest joint gain of two views on the estimate,
    exact by enumeration), of which the one with the larger gain is taken now (greedy's
    second view is where greedy on the ground truth falls furthest short of the exact
    optimum). Measured on wound-pressure seed 0 (docs/nbv.md): no better than greedy, so
    1 by default."""
    lookahead_top: int = 48
    joint: bool = False
    """Choose the next view as one of a set of views chosen jointly on the predicted
    visibility (``_joint_first``): the set size is the predicted number of views to
    complete (the fewest m, at most ``joint_max_views``, whose jointly chosen set leaves no
    candidate that adds ``min_gain_share`` of the counted samples), the set is chosen among the
    ``joint_top`` best candidates by greedy set cover and 1-swap local search
    (``surfcli.nbv.cover``) with what the recordings cover fixed, and its member with the
    largest predicted gain is recorded; the set is planned again after each recording.
    Supersedes ``lookahead``. Off by default (docs/nbv.md, "Joint planning")."""
    joint_top: int = 48
    joint_max_views: int = 6
    wound_only: bool = True
    """The stop rule counts only the recorded samples that the detector's colour mask
    (``ColorDetector.mask``) marks wound tissue (most of their points), and the completion:
    the coverage sought is the wound's. The choice of view still counts every sample
    (measured: choosing by the wound samples alone took a poorer second view on
    wound-pressure seed 0, 56.0 against 63.7 % on the oracle's visibility). On the venous
    ulcer (on a leg) the skin at the volume's sides, seen at grazing incidence, otherwise
    drew two or three more views after the one that saw all the wound. Detectors without a
    mask (ONNX): every sample counts."""
    hypotheses: bool = True
    """Also score Filko's hypothesis poses (frontier, DPlane) as candidates."""
    end_tolerance_m: float = 0.0045
    """Hits this close to a sample do not occlude it (its own surface; a completion
    sample's cell face is half a cell away, 1.5 cells covers an oblique ray)."""
    max_blocked_retries: int = 20
    """Re-plans when the arm's joint-space path to the chosen view is blocked (replaces
    ``NbvConfig.max_blocked_retries``: the gain does not favour short moves as Eq. 1's
    distance term does, so the chosen view is more often across the body)."""
    batch: int = 24
    """Candidates ray cast per batch (lazy evaluation: a batch is cast only while its
    frustum-and-incidence bound can beat the best exact gain so far)."""


@dataclass
class SurfaceEstimate:
    """Samples of the estimated surface (base frame).

    points, normals : (n, 3) float
    two_sided : (n,) bool (recorded samples; completion samples face the free space)
    completion : (n,) bool (from unknown space, not recorded)
    wound : (n,) bool or None: the samples the stop rule counts (recorded wound tissue and
        the completion); None: all
    """

    points: np.ndarray
    normals: np.ndarray
    two_sided: np.ndarray
    completion: np.ndarray
    wound: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.points)


def _cell_means(P: np.ndarray, box: OrientedBox, voxel_m: float) -> np.ndarray:
    """One row per occupied ``voxel_m`` cell of ``box``'s frame (cells keyed by the first
    three columns of ``P`` (n, d), a position): the mean of its rows."""
    if not len(P):
        return np.zeros((0, P.shape[1]))
    ijk = np.floor(box.local(P[:, :3]) / voxel_m).astype(np.int64)
    _, inv, cnt = np.unique(ijk, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    out = np.zeros((len(cnt), P.shape[1]))
    for a in range(P.shape[1]):
        out[:, a] = np.bincount(inv, weights=P[:, a], minlength=len(cnt)) / cnt
    return out


def grown_box(voi: OrientedBox, margin_m: float) -> OrientedBox:
    """``voi`` grown by ``margin_m`` along its two largest (lateral) axes."""
    half = np.asarray(voi.half_size, float).copy()
    half[:2] += margin_m
    return OrientedBox(np.asarray(voi.centre, float), np.asarray(voi.axes, float), half)


def completion_samples(vm: VoxelMap, up: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Centres (m, 3) and unit normals (m, 3) (base frame) of the unknown cells of ``vm``
    that border free space and no occupied cell (``VoxelMap.unknown_near_frontier``); the
    normal is the gradient of the free-cell indicator (toward the free space). With ``up``
    (3,) (base frame, toward the cameras), only cells with an occupied cell above them in
    their column of the grid's third axis: what lies under something recorded (a rim, a
    flap); unknown space with nothing recorded over it is beside the body, not in the
    wound."""
    cells = vm.unknown_near_frontier()
    if up is not None and len(cells):
        occ = vm.state == OCCUPIED
        if float(np.dot(np.asarray(vm.box.axes, float)[:, 2], up)) < 0:
            occ = occ[:, :, ::-1]
        # strictly above: occupied at a larger third index
        above = np.flip(np.logical_or.accumulate(np.flip(occ, axis=2), axis=2), axis=2)
        above = np.concatenate((above[:, :, 1:], np.zeros_like(above[:, :, :1])), axis=2)
        if float(np.dot(np.asarray(vm.box.axes, float)[:, 2], up)) < 0:
            above = above[:, :, ::-1]
        cells = cells[above[cells[:, 0], cells[:, 1], cells[:, 2]]]
    if not len(cells):
        return np.zeros((0, 3)), np.zeros((0, 3))
    free = (vm.state == FREE).astype(np.float32)
    g = np.stack([np.gradient(free, axis=a) if free.shape[a] > 1 else np.zeros_like(free)
                  for a in range(3)], axis=-1)[cells[:, 0], cells[:, 1], cells[:, 2]]
    n = g.astype(float) @ np.asarray(vm.box.axes, float).T
    L = np.linalg.norm(n, axis=1)
    ok = L > 1e-9
    return vm.centres(cells[ok]), n[ok] / L[ok, None]


def unknown_mesh(vm: VoxelMap) -> tuple[np.ndarray, np.ndarray]:
    """Triangles (base frame) of the faces between unknown cells of ``vm`` and free cells
    or the outside of the grid: the boundary of what the recordings never saw, as an
    occluder. Returns vertices (n, 3) float32 and triangles (m, 3) uint32."""
    s = vm.state
    unk = s == UNKNOWN
    free_or_out = np.pad(s == FREE, 1, constant_values=True)
    quads = []
    v = vm.voxel
    corner = [np.array(c, float) for c in ((0, 0), (1, 0), (1, 1), (0, 1))]
    for ax in range(3):
        o1, o2 = [a for a in range(3) if a != ax]
        for side in (-1, 1):
            sh = [slice(1, -1)] * 3
            sh[ax] = slice(1 + side, free_or_out.shape[ax] - 1 + side)
            face = unk & free_or_out[tuple(sh)]
            ijk = np.argwhere(face).astype(float)
            if not len(ijk):
                continue
            base = ijk.copy()
            base[:, ax] += 1.0 if side > 0 else 0.0
            q = np.repeat(base[:, None, :], 4, axis=1)
            for k, c in enumerate(corner):
                q[:, k, o1] += c[0]
                q[:, k, o2] += c[1]
            quads.append(q)
    if not quads:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32)
    Q = np.concatenate(quads)                       # (f, 4, 3) cell-index corners
    loc = Q.reshape(-1, 3) * v - vm.box.half_size
    V = vm.box.centre + loc @ np.asarray(vm.box.axes, float).T
    i = np.arange(len(Q)) * 4
    T = np.concatenate([np.column_stack((i, i + 1, i + 2)), np.column_stack((i, i + 2, i + 3))])
    return V.astype(np.float32), T.astype(np.uint32)


def _recorded_points(frames_and_poses, box: OrientedBox, wound_mask=None) -> np.ndarray:
    """(n, 4): the recordings' points in ``box`` (base frame) and 1.0 where
    ``wound_mask(colour image)`` marks the pixel wound tissue (all 1.0 without it)."""
    P = []
    for f, T in frames_and_poses:
        p, _ = f.points_cam()
        if not len(p):
            continue
        p = np.asarray(p, float) @ T[:3, :3].T + T[:3, 3]
        w = np.ones(len(p))
        if wound_mask is not None:
            valid = f.valid() if hasattr(f, "valid") else f.depth_m > 0
            v, u = np.nonzero(valid)
            w = wound_mask(f.color)[v, u].astype(float)
        m = box.contains(p)
        P.append(np.column_stack((p[m], w[m])))
    return np.concatenate(P) if P else np.zeros((0, 4))


def build_estimate(frames_and_poses, voi: OrientedBox, config: GainConfig | None = None,
                   wound_mask=None) -> tuple[SurfaceEstimate, VoxelMap]:
    """The surface estimate of the module docstring from (frame, base_T_cam) pairs of the
    recordings (aligned poses) and the volume of interest; and the voxel map it used.
    ``wound_mask``: colour image (h, w, 3) -> (h, w) bool wound tissue (the detector's);
    with it the recorded samples whose points are mostly wound tissue are flagged
    (``SurfaceEstimate.wound``)."""
    from surfcli.nbv.hypotheses import estimate_normals

    c = config or GainConfig()
    box = grown_box(voi, c.margin_m)
    P = _recorded_points(frames_and_poses, box, wound_mask)
    fine = _cell_means(P, box, 0.001)
    S = _cell_means(fine, box, c.voxel_m)
    is_wound = S[:, 3] > 0.5
    S = S[:, :3]
    fine = fine[:, :3]
    if len(S) >= 3:
        N = estimate_normals(fine, S, np.tile(voi.centre + 1.0 * voi.axes[:, 2], (len(S), 1)))
    else:
        S, N, is_wound = np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, bool)
    vm = build_map(frames_and_poses, voi, UnknownSpaceConfig(voxel_m=c.voxel_m,
                                                             margin_m=c.margin_m,
                                                             ray_stride_px=c.ray_stride_px))
    if c.completion:
        cams = np.array([T[:3, 3] for _, T in frames_and_poses]).reshape(-1, 3)
        up = cams.mean(axis=0) - voi.centre \
            if len(cams) and c.completion_under_recorded else None
        C, CN = completion_samples(vm, up)
    else:
        C, CN = np.zeros((0, 3)), np.zeros((0, 3))
    est = SurfaceEstimate(np.vstack((S, C)), np.vstack((N, CN)),
                          np.r_[np.ones(len(S), bool), np.zeros(len(C), bool)],
                          np.r_[np.zeros(len(S), bool), np.ones(len(C), bool)],
                          None if wound_mask is None else
                          np.r_[is_wound, np.ones(len(C), bool)])
    return est, vm


def frustum_visible(views: np.ndarray, est: SurfaceEstimate, cam, incidence_deg: float
                    ) -> np.ndarray:
    """(h, n) bool: frustum and incidence (two-sided where ``est.two_sided``), no ray cast."""
    from surfcli.nbv.scoring import visible

    views = np.asarray(views, float).reshape(-1, 4, 4)
    vis = visible(views, est.points, est.normals, cam, incidence_deg)
    if est.two_sided.any():
        vis |= visible(views, est.points, -est.normals, cam, incidence_deg) & est.two_sided
    return vis


def predicted_visible(views: np.ndarray, est: SurfaceEstimate, cam, incidence_deg: float,
                      occluder, baseline_m: float = 0.0, end_tolerance_m: float = 0.0045,
                      candidates: np.ndarray | None = None) -> np.ndarray:
    """(h, n) bool: which samples of ``est`` each camera pose (h, 4, 4) (base frame) sees:
    ``frustum_visible``, then a free line of sight from the camera centre and, with
    ``baseline_m``, from the emitter (camera centre + baseline along camera x), by
    ``occluder.occluded(origins, points, end_tolerance_m)`` (``occlusion.KnownScene``).
    ``candidates``: (h, n) bool of the pairs to test (default all)."""
    views = np.asarray(views, float).reshape(-1, 4, 4)
    vis = frustum_visible(views, est, cam, incidence_deg)
    if candidates is not None:
        vis &= candidates
    if occluder is None or not vis.any():
        return vis
    i, j = np.nonzero(vis)
    occ = occluder.occluded(views[i, :3, 3], est.points[j], end_tolerance_m)
    if baseline_m:
        keep = ~occ
        occ[keep] = occluder.occluded(views[i[keep], :3, 3] + baseline_m * views[i[keep], :3, 0],
                                      est.points[j[keep]], end_tolerance_m)
    vis[i[occ], j[occ]] = False
    return vis


def best_gain(views: np.ndarray, est: SurfaceEstimate, covered: np.ndarray, cam,
              incidence_deg: float, occluder, baseline_m: float = 0.0,
              end_tolerance_m: float = 0.0045, batch: int = 24,
              weights: np.ndarray | None = None) -> np.ndarray:
    """(h,) predicted gain of each pose: the summed ``weights`` (default 1) of the
    uncovered samples it sees (``predicted_visible``). Exact for the best pose; poses whose
    frustum-and-incidence bound is not above the best exact gain found are not ray cast
    and get -1 minus that bound (< 0, so never chosen; ordered among themselves by it)."""
    views = np.asarray(views, float).reshape(-1, 4, 4)
    out = np.full(len(views), -1.0)
    if not len(views) or not len(est):
        return np.zeros(len(views))
    w = np.ones(len(est)) if weights is None else np.asarray(weights, float)
    todo = ~np.asarray(covered, bool)
    fv = frustum_visible(views, est, cam, incidence_deg) & todo
    ub = fv.astype(float) @ w
    order = np.argsort(-ub, kind="stable")
    best = -1.0
    for s in range(0, len(order), max(1, batch)):
        idx = order[s:s + batch]
        if ub[idx[0]] <= best:
            rest = order[s:]
            out[rest] = -1.0 - ub[rest]
            break
        vis = predicted_visible(views[idx], est, cam, incidence_deg, occluder, baseline_m,
                                end_tolerance_m, candidates=fv[idx])
        g = vis.astype(float) @ w
        out[idx] = g
        best = max(best, float(g.max()))
    return out


class GainPlanner:
    """The loop's planner by predicted gain (module docstring).

    Parameters
    ----------
    config : GainConfig
    cam : scoring.Camera
    sensor : sensor model (its ``params['grazing_start_deg']`` and ``baseline_m``)
    reach : planner.Reach (the arm's, behind the view guard)
    base_T_scene : (4, 4) float
    occlusion : occlusion.OcclusionConfig (the support plane)
    d_rec : float, recording distance (m)
    proximity_m : float, minimum distance to an earlier recording position
    """

    def __init__(self, config: GainConfig, cam, sensor, reach, base_T_scene, occlusion,
                 d_rec: float, proximity_m: float):
        self.cfg = config
        self.cam = cam
        self.incidence = float(getattr(sensor, "params", {}).get("grazing_start_deg", 60.0))
        self.baseline = float(getattr(sensor, "baseline_m", 0.0) or 0.0)
        self.reach = reach
        self.base_T_scene = np.asarray(base_T_scene, float)
        self.occ_cfg = occlusion
        self.d_rec = float(d_rec)
        self.proximity = float(proximity_m)
        self.est: SurfaceEstimate | None = None
        self.covered = np.zeros(0, bool)
        self.occluder = None
        self.voi = None
        self._hemi = None
        self.wound_mask = None
        """colour image -> (h, w) bool wound tissue (the detector's ``mask``), or None."""

    def update(self, frames_and_poses, poses: np.ndarray, voi: OrientedBox) -> dict:
        """Rebuild the estimate from the recordings (frame, aligned base_T_cam) and mark what
        the recorded ``poses`` (k, 4, 4) see as covered. Returns counts."""
        from surfcli.nbv.occlusion import KnownScene

        self.voi = voi
        est, vm = build_estimate(frames_and_poses, voi, self.cfg,
                                 self.wound_mask if self.cfg.wound_only else None)
        occ = KnownScene(self.base_T_scene, None, self.occ_cfg)
        occ.set_recordings(frames_and_poses)
        occ.add_meshes([unknown_mesh(vm)])
        self.est, self.occluder = est, occ
        self.covered = predicted_visible(poses, est, self.cam, self.incidence, occ,
                                         self.baseline, self.cfg.end_tolerance_m).any(axis=0) \
            if len(est) else np.zeros(0, bool)
        return {"samples": int(len(est)), "completion": int(est.completion.sum()),
                "covered": int(self.covered.sum())}

    def _candidates(self, T: np.ndarray, previous_positions: np.ndarray) -> np.ndarray:
        T = np.asarray(T, float).reshape(-1, 4, 4)
        if not len(T):
            return T
        prev = np.asarray(previous_positions, float).reshape(-1, 3)
        if len(prev):
            near = np.any(np.linalg.norm(T[:, None, :3, 3] - prev[None], axis=2)
                          < self.proximity, axis=1)
            T = T[~near]
        if not len(T):
            return T
        ok, _ = self.reach.check(T)
        return T[np.asarray(ok, bool)]

    def _gain(self, T: np.ndarray) -> np.ndarray:
        w = np.where(self.est.completion, self.cfg.completion_weight, 1.0)
        return best_gain(T, self.est, self.covered, self.cam, self.incidence, self.occluder,
                         self.baseline, self.cfg.end_tolerance_m, self.cfg.batch, w)

    def _wound_gain(self, T: np.ndarray, g: float, w: np.ndarray, counted: np.ndarray
                    ) -> float:
        """The counted (wound) part of the predicted gain ``g`` of the pose ``T``."""
        if self.est.wound is None or g <= 0:
            return max(float(g), 0.0)
        v = predicted_visible(T[None], self.est, self.cam, self.incidence, self.occluder,
                              self.baseline, self.cfg.end_tolerance_m)[0]
        return float(w[v & ~self.covered & counted].sum())

    def _pair_first(self, T: np.ndarray, g: np.ndarray) -> tuple[int, float]:
        """Index of the first view of the best pair among the ``lookahead_top`` best
        candidates (larger single gain of the two), and the pair's joint gain."""
        top = np.argsort(-g, kind="stable")[:self.cfg.lookahead_top]
        w = np.where(self.est.completion, self.cfg.completion_weight, 1.0)
        A = predicted_visible(T[top], self.est, self.cam, self.incidence, self.occluder,
                              self.baseline, self.cfg.end_tolerance_m) & ~self.covered
        Af = A.astype(float)
        s = Af @ w
        pair = s[:, None] + s[None, :] - (Af * w) @ Af.T
        a, b = np.unravel_index(int(np.argmax(pair)), pair.shape)
        first = a if s[a] >= s[b] else b
        g[top] = s                       # exact for every pose of the pair search
        return int(top[first]), float(pair[a, b])

    def _joint_first(self, T: np.ndarray, g: np.ndarray, counted: np.ndarray, need: float
                     ) -> tuple[int, np.ndarray]:
        """``GainConfig.joint``: index (into ``T``) of the view to record now, and the
        indices of the jointly chosen set it belongs to."""
        from surfcli.nbv.cover import joint_cover

        top = np.argsort(-g, kind="stable")[:self.cfg.joint_top]
        w = np.where(self.est.completion, self.cfg.completion_weight, 1.0)
        A = predicted_visible(T[top], self.est, self.cam, self.incidence, self.occluder,
                              self.baseline, self.cfg.end_tolerance_m)
        s = (A & ~self.covered).astype(float) @ w
        g[top] = s                       # exact for every pose of the joint search
        # predicted views to complete: the fewest m whose jointly chosen set leaves no
        # view that adds the stop share of the counted samples
        wc = w * counted
        Af = A.astype(float)
        sel = np.zeros(0, int)
        for m in range(1, max(1, self.cfg.joint_max_views) + 1):
            sel, _ = joint_cover(A, m, w, self.covered)
            rest = ~(self.covered | A[sel].any(axis=0))
            if not len(sel) or float((Af @ (wc * rest)).max()) < need:
                break
        if not len(sel):
            sel = np.array([int(np.argmax(s))])
        first = sel[int(np.argmax(s[sel]))]
        return int(top[first]), top[sel]

    def plan(self, previous_positions: np.ndarray, extra: np.ndarray | None = None):
        """The reachable candidate with the largest predicted gain (``planner.PlanResult``;
        ``base_T_cam`` None when it is below ``min_gain_share`` of the samples or none is
        reachable). ``extra``: more candidate poses (k, 4, 4) (Filko's hypotheses)."""
        from surfcli.nbv.hypotheses import Hypothesis
        from surfcli.nbv.planner import (PlanResult, RefineConfig, hemisphere_candidates,
                                         local_candidates)

        if self.est is None or not len(self.est):
            return PlanResult(None, -1, False, "no surface estimate to plan on", 0, 0,
                              {"predicted_gain": 0}, stop="no estimate")
        if self._hemi is None:   # the reachable hemisphere does not change within a run
            self._hemi = hemisphere_candidates(self.voi.centre, self.base_T_scene[:3, 2],
                                               self.d_rec, self.reach, RefineConfig())
        T = [self._candidates(self._hemi, previous_positions)]
        if extra is not None and len(extra) and self.cfg.hypotheses:
            T.append(self._candidates(extra, previous_positions))
        T = np.concatenate([t for t in T if len(t)] or [np.zeros((0, 4, 4))])
        n_first = len(T)
        g = self._gain(T) if len(T) else np.zeros(0)
        if len(T) and self.cfg.refine_top > 0:
            top = np.argsort(-g, kind="stable")[:self.cfg.refine_top]
            top = top[g[top] > 0]
            loc = []
            for i in top:
                w = T[i, :3, 2]
                dist = float(np.dot(self.voi.centre - T[i, :3, 3], w))
                tgt = T[i, :3, 3] + max(dist, 0.5 * self.d_rec) * w
                loc.append(local_candidates(Hypothesis(T[i], "gain", 0, tgt)))
            if loc:
                L = self._candidates(np.concatenate(loc), previous_positions)
                if len(L):
                    T = np.concatenate((T, L))
                    g = np.concatenate((g, self._gain(L)))
        w = np.where(self.est.completion, self.cfg.completion_weight, 1.0)
        counted = np.ones(len(self.est), bool) if self.est.wound is None else self.est.wound
        total = float(w[counted].sum())
        need = self.cfg.min_gain_share * total
        counts = {"candidates": int(len(T)), "refined": int(len(T) - n_first),
                  "samples": int(len(self.est)), "covered": int(self.covered.sum()),
                  "completion": int(self.est.completion.sum())}
        if not len(T):
            counts["predicted_gain"] = 0
            return PlanResult(None, -1, False, "no reachable candidate view clear of earlier "
                              "recordings", 0, 0, counts, stop="no candidate")
        j = int(np.argmax(g))
        if self.cfg.lookahead >= 2 and not self.cfg.joint and len(T) >= 2 and g[j] > 0:
            j, pair = self._pair_first(T, g)
            counts["pair_gain"] = int(round(pair))
        gw = self._wound_gain(T[j], g[j], w, counted)
        counts["predicted_gain"] = int(max(g[j], 0))
        counts["predicted_wound_gain"] = int(round(gw))
        share = gw / max(total, 1.0)
        if gw < max(need, 1e-9):
            return PlanResult(None, -1, False, f"predicted gain {share:.1%} of the estimate "
                              f"(< {self.cfg.min_gain_share:.0%})", len(T), 0, counts,
                              stop="complete")
        if self.cfg.joint and len(T) >= 2:
            # the stop is decided on the best single view above; the view taken is the
            # jointly chosen set's
            j, sel = self._joint_first(T, g, counted, need)
            gw = self._wound_gain(T[j], g[j], w, counted)
            counts["joint_set"] = int(len(sel))
            counts["predicted_gain"] = int(max(g[j], 0))
            counts["predicted_wound_gain"] = int(round(gw))
            share = gw / max(total, 1.0)
        return PlanResult(T[j].copy(), -1, False, f"predicted gain {g[j]:.0f}, of the wound "
                          f"{gw:.0f} ({share:.1%} of its {total:.0f}; {len(self.est)} samples, "
                          f"{int(self.covered.sum())} covered; {len(T)} candidates"
                          + (f"; first of a joint set of {counts['joint_set']}"
                             if "joint_set" in counts else "") + ")",
                          len(T), 0, counts)
