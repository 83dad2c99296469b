"""Ground-truth figures of an NBV recording on a simulated wound phantom.

1. **Alignment to the reference** (as Filko aligned their models to the phantom's reference
   model in CloudCompare before Table 1): point-to-plane ICP of the reconstruction onto
   samples of the *whole* scene near it (wound and surrounding skin), 5 mm then 1 mm windows.
   The NBV frame is anchored at the first recording's reported pose, which carries the arm's
   pose error (~3 mm here); ``evaluate_cloud``'s own ICP runs after cropping to the points
   nearest the wound, so with a 3 mm offset it mis-crops skin points near the rim as wound
   and then measures them against the wound: that, not the sensor, made the > 0.5 mm tail
   (relative registration residuals are 0.15-0.2 mm; with true poses 99.97 % < 0.5 mm).
2. **Accuracy**: ``evaluate_cloud`` (cloud-to-mesh, crop to the wound, its fine ICP) on the
   aligned final cloud. Steps 1 and 2 are one call, ``evaluate_cloud`` with ``icp=True`` and
   ``icp_reference="scene"``: the evaluator of ``surfcli eval --icp`` (and so of ``scan --job
   wound``), not a second implementation.
3. **Coverage of the wound surface**, two denominators: the whole wound surface, and the part
   of it that *some reachable view can see*: candidate views on a hemisphere about the wound
   centre at the recording distance (polar 0-80 deg, 24 azimuths, 4 rolls), kept if the arm
   reaches one of the rolls; a wound sample is visible from a view when it is inside the
   frustum, its surface is within the sensor's dropout onset (60 deg) of the ray (either side), and both the camera and the emitter
   (structured light/stereo: the second viewpoint, one baseline along camera x) have a free
   line of sight to it (ray cast of the scene). A sample is covered when the aligned
   recordings have at least ``n_thr`` points within r (Alg. 2's "core" density, the same
   threshold the loop uses), and, looser, when a point of the final cloud lies within 2 mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from surfcli import cores


@dataclass
class NbvEvalConfig:
    """Settings of the NBV ground-truth evaluation."""

    gt_samples: int = 30_000
    """Wound-surface samples (uniform by area)."""
    icp_windows_m: tuple[float, ...] = (0.005, 0.001)
    """Correspondence windows of the alignment to the reference (m)."""
    reference_margin_m: float = 0.01
    """Reference samples within this of the reconstruction's bounding box are used."""
    polar_max_deg: float = 80.0
    polar_step_deg: float = 10.0
    azimuths: int = 24
    rolls: int = 4
    density_radius_m: float = 0.002
    """Alg. 2 r (§5.4)."""
    near_tau_m: float = 0.002
    """Looser coverage: a final-cloud point within this."""
    incidence_param: str = "grazing_start_deg"
    """Sensor parameter bounding the incidence at which a view "can see" a sample: the
    angle where the sensor model's dropout begins (60 deg for both sensors). Up to
    ``grazing_max_deg`` (75) a view still returns some points, too few for Alg. 2's density:
    a frontal phoxi-m view at 650 mm gives ~40 points per 2 mm disc, n_thr is 15, and
    ``40 cos(i)`` with the dropout leaves the grazing band below it."""
    exact_max_views: int = 0
    """When > 0, also the exact oracle (``exact_oracle``, MILP): the best 1..this many views
    and the fewest views for ``exact_share``; 0 (the default) skips it (seconds to a
    minute per configuration)."""
    exact_share: float = 0.99
    exact_time_limit_s: float = 30.0
    """HiGHS time limit per maximum-coverage solve (twice this for the fewest views)."""


def align_to_reference(points: np.ndarray, meshes, config: NbvEvalConfig | None = None,
                       seed: int = 0) -> np.ndarray:
    """(4, 4) transform that moves ``points`` (scene frame) onto the union of ``meshes``
    ((vertices, triangles) pairs) by point-to-plane ICP (``surfcli.evaluation.accuracy``'s,
    the one ``eval --icp`` runs)."""
    from surfcli.evaluation.accuracy import align_to_reference as align

    cfg = config or NbvEvalConfig()
    return align(points, meshes, cfg.icp_windows_m, cfg.reference_margin_m, seed)


def wound_samples(scene, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) samples of the wound mesh and their (n, 3) unit normals (scene frame)."""
    from surfcli.geometry.sampling import sample_mesh_uniform

    w = scene.by_role("wound")[0]
    v, t = w.vertices, w.triangles
    S, tri = sample_mesh_uniform(v, t, n, seed=seed)
    nrm = np.cross(v[t[tri, 1]] - v[t[tri, 0]], v[t[tri, 2]] - v[t[tri, 0]])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
    return S, nrm


def hemisphere_views(centre: np.ndarray, distance_m: float,
                     config: NbvEvalConfig | None = None) -> np.ndarray:
    """(k, 4, 4) scene-frame camera poses on a hemisphere about ``centre`` aimed at it,
    ``rolls`` rotations about the optical axis each (grouped: pose i*rolls + r)."""
    from surfcli.nbv.voi import camera_looking_along

    cfg = config or NbvEvalConfig()
    pol = np.radians(np.arange(0.0, cfg.polar_max_deg + 1e-9, cfg.polar_step_deg))
    dirs = [np.array([0.0, 0, 1])]
    for p in pol[1:]:
        a = np.linspace(0, 2 * np.pi, cfg.azimuths, endpoint=False)
        dirs.append(np.column_stack((np.sin(p) * np.cos(a), np.sin(p) * np.sin(a),
                                     np.full(len(a), np.cos(p)))))
    d = np.vstack(dirs)
    T = camera_looking_along(centre + distance_m * d, -d)
    out = []
    for r in range(cfg.rolls):
        a = 2 * np.pi * r / cfg.rolls
        Rz = np.array([[np.cos(a), -np.sin(a), 0, 0], [np.sin(a), np.cos(a), 0, 0],
                       [0, 0, 1, 0], [0, 0, 0, 1.0]])
        out.append(T @ Rz)
    return np.stack(out, axis=1).reshape(-1, 4, 4)


def visibility_matrix(scene, samples: np.ndarray, normals: np.ndarray, reach_check,
                      base_T_scene: np.ndarray, sensor, distance_m: float,
                      config: NbvEvalConfig | None = None) -> tuple[np.ndarray, np.ndarray,
                                                                    int]:
    """The reachable hemisphere views (k, 4, 4) (scene frame), the (k, n) bool matrix of the
    wound samples each sees (see the module docstring), and the number of view directions
    tried."""
    cfg = config or NbvEvalConfig()
    V = hemisphere_views(samples.mean(axis=0), distance_m, cfg)
    ok, _ = reach_check(np.asarray(base_T_scene) @ V)
    ok = ok.reshape(-1, cfg.rolls)
    Vg = V.reshape(-1, cfg.rolls, 4, 4)
    first = np.argmax(ok, axis=1)
    views = Vg[np.arange(len(Vg)), first][ok.any(axis=1)]
    if not len(views):
        return views, np.zeros((0, len(samples)), bool), len(Vg)
    return views, views_see(scene, samples, normals, views, sensor, cfg), len(Vg)


def views_see(scene, samples: np.ndarray, normals: np.ndarray, views: np.ndarray, sensor,
              config: NbvEvalConfig | None = None) -> np.ndarray:
    """(k, n) bool: which of the wound ``samples`` each scene-frame camera pose of ``views``
    sees, on the oracle's visibility (module docstring: frustum, incidence within the
    dropout onset, free line of sight for camera and emitter). Applied to the poses a
    planner chose, it gives their coverage on the same footing as the oracle's, apart from
    the sensor's density (``evaluate_nbv``'s ``coverage_visibility``)."""
    from surfcli.nbv.scoring import Camera, visible
    from surfcli.rig.sim.raycast import SceneRaycaster

    cfg = config or NbvEvalConfig()
    views = np.asarray(views, float).reshape(-1, 4, 4)
    M = np.zeros((len(views), len(samples)), bool)
    if not len(views):
        return M
    cam = Camera.from_sensor(sensor)
    graze = float(getattr(sensor, "params", {}).get(cfg.incidence_param, 60.0))
    B = float(getattr(sensor, "baseline_m", 0.0) or 0.0)
    rc = SceneRaycaster(scene)
    # two-sided (the mesh winding is not relied on; the ray cast decides occlusion)
    vis = visible(views, samples, normals, cam, graze) | visible(views, samples, -normals,
                                                                 cam, graze)
    for i, (T, m) in enumerate(zip(views, vis)):
        idx = np.flatnonzero(m)
        if not len(idx):
            continue
        ok_c = rc.visible(samples[idx], T[:3, 3], tol_m=1e-3)
        if B:
            ok_c &= rc.visible(samples[idx], T[:3, 3] + B * T[:3, 0], tol_m=1e-3)
        M[i, idx[ok_c]] = True
    return M


def reachable_visible(scene, samples: np.ndarray, normals: np.ndarray, reach_check,
                      base_T_scene: np.ndarray, sensor, distance_m: float,
                      config: NbvEvalConfig | None = None) -> tuple[np.ndarray, dict]:
    """(n,) bool: wound samples some reachable view can see, and a summary (views tried,
    reachable, and the greedy oracle: the share of them 1..8 views chosen by greedy set
    cover on the ground-truth visibility see; a lower bound on the best such views. With
    ``config.exact_max_views`` also ``"oracle_exact"``, the exact optimum by MILP, an upper
    bound for any choice among these candidate views)."""
    cfg = config or NbvEvalConfig()
    views, M, n_dirs = visibility_matrix(scene, samples, normals, reach_check, base_T_scene,
                                         sensor, distance_m, cfg)
    seen = M.any(axis=0)
    cov = np.zeros(len(samples), bool)
    greedy = []
    for _ in range(min(8, len(views))):
        i = int(np.argmax((M & ~cov).sum(axis=1)))
        cov |= M[i]
        greedy.append(round(float(cov[seen].mean()) if seen.any() else 0.0, 4))
    info = {"views": int(n_dirs), "reachable": int(len(views)), "greedy": greedy}
    if cfg.exact_max_views > 0 and seen.any():
        # samples are uniform by area, so counts are the area weights the shares use
        info["oracle_exact"] = exact_oracle(M, cfg.exact_max_views, cfg.exact_share,
                                            time_limit_s=cfg.exact_time_limit_s,
                                            greedy=greedy)
    return seen, info


def evaluate_nbv(res, scene, base_T_scene: np.ndarray, reach_check, sensor, distance_m: float,
                 min_neighbours: int, config: NbvEvalConfig | None = None,
                 reachable: tuple[np.ndarray, dict] | None = None) -> dict:
    """All figures of one NBV run (``NbvResult``) against the phantom ``scene``.
    ``reachable``: the ``reachable_visible`` answer for this scene, rig and config (the
    same for every run on it: the bench passes it to its baselines instead of ray casting
    the hemisphere again)."""
    from scipy.spatial import cKDTree

    from surfcli.evaluation.accuracy import EvalConfig, evaluate_cloud

    cfg = config or NbvEvalConfig()
    S = np.linalg.inv(base_T_scene)
    from surfcli.nbv.loop import _filter_sensor, recording_points

    raw = []
    fs = _filter_sensor(getattr(res, "config", {}) or {})
    for c, T in zip(res.cycles, res.base_T_cam):
        p, _ = recording_points(c.frame, fs)   # the points the final cloud fuses
        p = p @ T[:3, :3].T + T[:3, 3]
        raw.append(p[res.voi.contains(p)])
    raw = np.concatenate(raw) @ S[:3, :3].T + S[:3, 3]
    fin = res.final_cloud(0.001, crop_to_voi=True).points @ S[:3, :3].T + S[:3, 3]
    w = scene.by_role("wound")[0]
    others = [(m.vertices, m.triangles) for m in scene.meshes if m.role != "wound"]
    # the evaluator of `surfcli eval --icp` (whole-reference alignment, crop, fine ICP)
    ev = evaluate_cloud(fin, (w.vertices, w.triangles), others,
                        EvalConfig(gt_samples=cfg.gt_samples, icp=True,
                                   icp_max_distance_m=cfg.icp_windows_m[0],
                                   icp_reference="scene"))
    A = ev.reference_transform
    fin = fin @ A[:3, :3].T + A[:3, 3]
    raw = raw @ A[:3, :3].T + A[:3, 3]
    d = ev.distances
    G, N = wound_samples(scene, cfg.gt_samples)
    cnt = cKDTree(raw).query_ball_point(G, cfg.density_radius_m, return_length=True,
                                        workers=cores.scipy_workers())
    dense = cnt >= min_neighbours
    dn, _ = cKDTree(fin).query(G, k=1, workers=cores.scipy_workers())
    near = dn < cfg.near_tau_m
    if reachable is None:
        reachable = reachable_visible(scene, G, N, reach_check, base_T_scene, sensor,
                                      distance_m, cfg)
    rv, info = reachable
    if len(rv) != len(G):
        raise ValueError(f"reachable: {len(rv)} samples, the evaluation has {len(G)}")
    share = lambda m, den: float(np.mean(m[den])) if den.any() else float("nan")  # noqa: E731
    allm = np.ones(len(G), bool)
    # the recorded views on the oracle's visibility: what the planner's choice is worth on
    # the oracle's own terms (the density figures add the sensor's sampling to it)
    Vs = np.stack([S @ c.frame.base_T_cam for c in res.cycles])
    seen_by = views_see(scene, G, N, Vs, sensor, cfg)
    vis_cum = np.logical_or.accumulate(seen_by, axis=0)
    st = ev.error_stats()   # the figures `surfcli eval` reports, not a second count
    under = st["share_under"]
    return {"mean_mm": 1000 * st["mean_m"], "std_mm": 1000 * st["std_m"],
            "lt_015": under["0.15mm"], "lt_025": under["0.25mm"],
            "lt_05": under["0.5mm"], "n_points": int(len(d)),
            "alignment_shift_mm": 1000 * float(np.linalg.norm(A[:3, 3])),
            "coverage_dense_all": share(dense, allm),
            "coverage_dense_reachable": share(dense, rv),
            "coverage_2mm_all": share(near, allm), "coverage_2mm_reachable": share(near, rv),
            "coverage_visibility": share(vis_cum[-1], rv),
            "coverage_visibility_per_view": [round(share(c, rv), 4) for c in vis_cum],
            "reachable_visible_share": float(rv.mean()), **info}


# -- exact oracle: maximum coverage with k views, fewest views for a share (MILP) ----------

@dataclass
class CoverResult:
    """An exact (or time-limited) solution of a coverage MILP over candidate views.

    ``share`` is recomputed from the chosen views (not read off the solver's objective);
    ``bound`` is the solver's proven bound on the same quantity (an upper bound on the share
    for maximum coverage; a lower bound on the number of views for the fewest-views problem);
    ``optimal`` is True only for an exhaustive enumeration (k <= 2) or when HiGHS reports
    status 0 (proven optimal; mip_rel_gap is set to 0, and with integer weights HiGHS
    detects the integral objective, so optimal means exactly optimal)."""

    k: int
    """Views allowed (maximum coverage) or needed (fewest views; -1 when none was found)."""
    views: np.ndarray
    """Indices of the chosen views (rows of the visibility matrix)."""
    share: float
    """Weight share of the coverable elements the chosen views see."""
    bound: float
    status: str
    optimal: bool
    gap: float
    seconds: float
    elements: int
    """Distinct visibility signatures (weighted elements) the MILP was built on."""
    candidates: int
    """Views left after removing the dominated ones."""


def _check_visibility(M, weights):
    M = np.asarray(M)
    if M.ndim != 2 or M.shape[0] == 0 or M.shape[1] == 0:
        raise ValueError(f"visibility matrix must be 2-D (views x samples) and non-empty, got "
                         f"shape {M.shape}")
    if M.dtype != bool:
        if not np.all((M == 0) | (M == 1)):
            raise ValueError("visibility matrix must be boolean (or 0/1)")
        M = M.astype(bool)
    if weights is None:
        w = np.ones(M.shape[1])
    else:
        w = np.asarray(weights, float)
        if w.shape != (M.shape[1],):
            raise ValueError(f"weights must have one entry per sample (column): shape "
                             f"{(M.shape[1],)}, got {w.shape}")
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ValueError("weights must be finite and non-negative")
    return M, w


def collapse_signatures(M: np.ndarray, weights: np.ndarray | None = None
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Merge samples (columns of the (views, samples) bool matrix ``M``) that the same views
    see into one element weighted by their summed ``weights`` (default 1 each); samples no
    view sees are dropped. Returns the (views, elements) bool matrix and the weights; any
    coverage objective on it equals the objective on ``M``."""
    M, w = _check_visibility(M, weights)
    keep = M.any(axis=0) & (w > 0)
    P = np.packbits(M[:, keep], axis=0).T  # one byte row per sample
    if not len(P):
        return np.zeros((M.shape[0], 0), bool), np.zeros(0)
    U, inv = np.unique(P, axis=0, return_inverse=True)
    W = np.bincount(inv.ravel(), weights=w[keep], minlength=len(U))
    return np.unpackbits(U.T, axis=0, count=M.shape[0]).astype(bool), W


def _undominated(U: np.ndarray) -> np.ndarray:
    """Indices of the views whose seen set is not contained in another view's (for equal
    sets the first is kept): replacing a dominated view by its dominator never loses
    coverage, so both MILPs keep their optimum on the undominated views."""
    n = len(U)
    Ui = U.astype(np.int32)
    inter = Ui @ Ui.T  # |A_i & A_j|
    size = np.diag(inter)
    sub = inter == size[:, None]  # A_i subset of A_j
    np.fill_diagonal(sub, False)
    keep = np.ones(n, bool)
    for i in range(n):
        js = np.flatnonzero(sub[i] & keep)
        # strict superset, or an equal set that comes first
        if np.any((size[js] > size[i]) | (js < i)):
            keep[i] = False
    return np.flatnonzero(keep)


_MILP_STATUS = {0: "optimal", 1: "time limit", 2: "infeasible", 3: "unbounded",
                4: "solver error"}


def _cover_milp(U, W, objective, k=None, share=None, time_limit_s=30.0):
    from scipy.optimize import Bounds, LinearConstraint, milp
    from scipy.sparse import csr_matrix, hstack, identity

    nv, ne = U.shape
    # y_e - sum_{j sees e} x_j <= 0
    A = hstack([-csr_matrix(U.T.astype(float)), identity(ne, format="csr")], format="csr")
    cons = [LinearConstraint(A, -np.inf, 0.0)]
    if objective == "max":
        c = np.concatenate((np.zeros(nv), -W))
        cons.append(LinearConstraint(np.concatenate((np.ones(nv), np.zeros(ne)))[None, :],
                                     0.0, float(k)))
    else:
        c = np.concatenate((np.ones(nv), np.zeros(ne)))
        cons.append(LinearConstraint(csr_matrix(np.concatenate((np.zeros(nv), W))[None, :]),
                                     share * W.sum(), np.inf))
    integ = np.concatenate((np.ones(nv), np.zeros(ne)))
    r = milp(c, constraints=cons, integrality=integ, bounds=Bounds(0, 1),
             options={"time_limit": float(time_limit_s), "mip_rel_gap": 0.0,
                      "disp": False})
    return r


def _enumerate_cover(U: np.ndarray, W: np.ndarray, k: int) -> tuple[np.ndarray, float]:
    """Best 1 or 2 rows of ``U`` by exhaustive enumeration: (indices, covered weight)."""
    s = U.astype(float) @ W
    if k == 1 or len(U) == 1:
        i = int(np.argmax(s))
        return np.array([i]), float(s[i])
    inter = (U * W).astype(float) @ U.T.astype(float)  # weight seen by both i and j
    pair = s[:, None] + s[None, :] - inter
    pair[np.tril_indices(len(U))] = -np.inf
    i, j = np.unravel_index(int(np.argmax(pair)), pair.shape)
    return np.array([i, j]), float(pair[i, j])


def max_coverage_exact(M: np.ndarray, k: int, weights: np.ndarray | None = None,
                       time_limit_s: float = 30.0, collapse: bool = True,
                       enumerate_up_to: int = 2) -> CoverResult:
    """The most weight (share of the weight any view sees) that ``k`` rows of the bool
    (views, samples) matrix ``M`` can see together, by MILP (HiGHS through
    ``scipy.optimize.milp``): binary x_j per view, y_e in [0, 1] per element, maximise
    sum w_e y_e subject to y_e <= sum_{j sees e} x_j and sum x_j <= k. Samples with identical
    columns are merged first (``collapse_signatures``; ``collapse=False`` keeps one element
    per sample, for tests) and dominated views dropped (``_undominated``). For
    ``k <= enumerate_up_to`` (at most 2) every set of k views is tried instead (exact, and
    much faster than the MILP there)."""
    import time

    M, w = _check_visibility(M, weights)
    if int(k) != k or k < 1:
        raise ValueError(f"k must be a positive integer, got {k!r}")
    t = time.perf_counter()
    if collapse:
        U, W = collapse_signatures(M, w)
    else:
        keep = M.any(axis=0) & (w > 0)
        U, W = M[:, keep], w[keep]
    tot = float(W.sum())
    if tot <= 0:
        raise ValueError("no view sees any (positively weighted) sample")
    cand = _undominated(U)
    Uc = U[cand]
    if int(k) >= len(cand):
        return CoverResult(int(k), cand, 1.0, 1.0, "optimal (all views)", True, 0.0,
                           time.perf_counter() - t, len(W), len(cand))
    if int(k) <= min(2, enumerate_up_to):
        idx, got = _enumerate_cover(Uc, W, int(k))
        return CoverResult(int(k), cand[idx], got / tot, got / tot, "optimal (enumeration)",
                           True, 0.0, time.perf_counter() - t, len(W), len(cand))
    r = _cover_milp(Uc, W, "max", k=int(k), time_limit_s=time_limit_s)
    if r.x is None:
        return CoverResult(int(k), np.zeros(0, int), float("nan"), float("nan"),
                           _MILP_STATUS.get(r.status, str(r.status)), False, float("nan"),
                           time.perf_counter() - t, len(W), len(cand))
    chosen = cand[np.flatnonzero(r.x[: len(cand)] > 0.5)]
    share = float(W[U[chosen].any(axis=0)].sum() / tot)
    dual = getattr(r, "mip_dual_bound", None)
    bound = min(1.0, -float(dual) / tot) if dual is not None and np.isfinite(dual) else share
    gap = getattr(r, "mip_gap", None)
    return CoverResult(int(k), chosen, share, max(bound, share),
                       _MILP_STATUS.get(r.status, str(r.status)), r.status == 0,
                       float(gap) if gap is not None else float("nan"),
                       time.perf_counter() - t, len(W), len(cand))


def min_views_exact(M: np.ndarray, share: float = 0.99, weights: np.ndarray | None = None,
                    time_limit_s: float = 60.0) -> CoverResult:
    """The fewest rows of ``M`` that together see at least ``share`` of the weight any view
    sees (partial set cover), by MILP: minimise sum x_j subject to
    sum w_e y_e >= share * W and y_e <= sum_{j sees e} x_j. ``bound`` is the proven lower
    bound on the number of views."""
    import time

    M, w = _check_visibility(M, weights)
    if not 0.0 < share <= 1.0:
        raise ValueError(f"share must be in (0, 1], got {share!r}")
    t = time.perf_counter()
    U, W = collapse_signatures(M, w)
    tot = float(W.sum())
    if tot <= 0:
        raise ValueError("no view sees any (positively weighted) sample")
    cand = _undominated(U)
    # the row is met to the solver's feasibility tolerance: ask for a hair more, then check
    r = _cover_milp(U[cand], W, "min", share=min(1.0, share + 1e-9), time_limit_s=time_limit_s)
    status = _MILP_STATUS.get(r.status, str(r.status))
    dual = getattr(r, "mip_dual_bound", None)
    lb = float(np.ceil(dual - 1e-6)) if dual is not None and np.isfinite(dual) else float("nan")
    if r.x is None:
        return CoverResult(-1, np.zeros(0, int), float("nan"), lb, status, False,
                           float("nan"), time.perf_counter() - t, len(W), len(cand))
    chosen = cand[np.flatnonzero(r.x[: len(cand)] > 0.5)]
    got = float(W[U[chosen].any(axis=0)].sum() / tot)
    gap = getattr(r, "mip_gap", None)
    return CoverResult(len(chosen), chosen, got, lb, status,
                       r.status == 0 and got >= share - 1e-12,
                       float(gap) if gap is not None else float("nan"),
                       time.perf_counter() - t, len(W), len(cand))


def exact_oracle(M: np.ndarray, max_k: int = 8, share: float = 0.99,
                 weights: np.ndarray | None = None, time_limit_s: float = 30.0,
                 greedy: list[float] | None = None) -> dict:
    """Exact maximum coverage for k = 1..``max_k`` views and the fewest views that see
    ``share`` of what any view sees, on the bool (views, samples) matrix ``M``; a JSON-able
    summary. ``greedy`` (the greedy shares for k = 1..) short-cuts the trivial case: once
    greedy sees everything, so does the optimum. The fewest views come from the exact curve
    when it crosses ``share`` within ``max_k`` (proven when every k below is proven short of
    it), else from ``min_views_exact``."""
    import time

    t = time.perf_counter()
    M, w = _check_visibility(M, weights)
    U, W = collapse_signatures(M, w)
    tot = float(W.sum())
    if tot <= 0:
        raise ValueError("no view sees any (positively weighted) sample")
    rows = []
    for k in range(1, int(max_k) + 1):
        if greedy and len(greedy) >= k and greedy[k - 1] >= 1.0:
            rows.append({"k": k, "share": 1.0, "bound": 1.0, "status": "optimal (greedy sees "
                         "all)", "optimal": True, "seconds": 0.0, "views": []})
            continue
        r = max_coverage_exact(U, k, W, time_limit_s=time_limit_s)
        rows.append({"k": k, "share": r.share, "bound": r.bound, "status": r.status,
                     "optimal": r.optimal, "seconds": round(r.seconds, 2),
                     "views": [int(v) for v in r.views]})
    mv = None
    for i, r in enumerate(rows):
        if r["share"] >= share:
            below = all(q["optimal"] for q in rows[:i])
            mv = {"views": r["k"], "share": r["share"], "lower_bound": r["k"] if below else
                  max([q["k"] + 1 for q in rows[:i] if q["bound"] < share] or [1]),
                  "status": "optimal (from the exact curve)" if below else "feasible",
                  "optimal": below, "seconds": 0.0}
            break
    if mv is None:
        lb = max([q["k"] + 1 for q in rows if q["bound"] < share] or [1])
        r = min_views_exact(U, share, W, time_limit_s=2 * time_limit_s)
        mv = {"views": r.k, "share": r.share, "lower_bound": max(lb, int(r.bound))
              if np.isfinite(r.bound) else lb, "status": r.status, "optimal": r.optimal,
              "seconds": round(r.seconds, 2), "chosen": [int(v) for v in r.views]}
    return {"exact": rows, "min_views": mv, "share_target": share, "elements": int(len(W)),
            "samples": int(M.any(axis=0).sum()), "weight": tot,
            "seconds": round(time.perf_counter() - t, 2)}
