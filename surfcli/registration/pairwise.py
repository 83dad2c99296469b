"""Pairwise alignment, coarse to fine (Filko §5.3), and the evidence that it is right.

Filko §5.3 aligns a source recording to a target recording (both in the common frame W) by
coarse RANSAC on FPFH matches of the coarse (20 mm) clouds, then point-to-plane ICP on the
fine (2 mm) clouds at 10 mm and at 5 mm maximum correspondence distance. Point-to-plane ICP
minimises ``sum_i ((T p_i - q_i) . n_i)^2`` over the correspondences (p_i, q_i) closer than
the maximum distance, with the target normals n_i (Chen and Medioni).

Decisions where the paper is silent:

- **Several independent starts.** The prior (identity for files, the robot's reported pose
  for captures), the prior refined by a wide ICP, and RANSAC with ``ransac_runs`` different
  seeds. A smooth or symmetric body lets RANSAC return a slid or flipped answer, and ICP
  from a prior that is far off stops in a local minimum with a high fitness; only agreement
  between starts tells them apart (``validity``).
- **Multi-scale ICP that stops on convergence.** Every start is refined on a medium cloud
  (``medium_voxel_m``) at the coarse distance; starts that land on one pose form a
  candidate, and the best candidates go on to the fine cloud at the coarse and then the fine
  distance. Each step stops when fitness and RMSE change relatively less than
  ``icp_relative_change``; ``icp_max_iterations`` is a safety bound only (an exact copy
  reaches its noise floor in 20-60 iterations).
- **Polish below the paper's 5 mm.** The answer of the 5 mm step is refined at the fine
  voxel and at half of it (``polish_distances_m``), as long as the gate stays above the
  clouds' own noise (``polish_noise_ratio``). The two voxel clouds of one surface are two
  samplings of it (a moved copy falls into other voxels), and at a 5 mm gate each point is
  matched to neighbours up to two voxels away, across curvature: the minimum of the
  point-to-plane sum then lies up to 0.7 mm from the true pose on the simulated wound, with
  ICP converged (a thousand iterations end at the same pose). Within a voxel only the
  neighbours that sample the same patch are matched, and an exact copy comes back within
  hundredths of a millimetre. The checks are still measured at the 5 mm gate.
- **Last refinement on the input's own points.** A voxel grid samples a moved copy
  differently, and where the scan is about as sparse as the voxel, or its noise keeps the
  1 mm step from running, the voxel clouds' minimum stayed 0.1 deg / 0.5 mm off on an exact
  copy (simulated wound frames thinned to 3,000 points). The judged answer is therefore
  refined once more on ``PreparedCloud.polish``, every k-th input point in the input's
  order (a choice that does not depend on the pose, so an exact copy keeps the same
  points): the polish distances that clear those points' own noise, or the 5 mm distance
  when none does. The refinement is reported when it moves the answer by at most
  ``forward_backward_m`` (a plane or a cylinder lets ICP slide, and the slid pose is not
  what the checks judged); the checks, measured on the voxel clouds, are those of the
  judged answer.
- **Scored symmetrically.** A candidate's score is the mean of the matched shares in both
  directions at the fine distance, on the subject (the support plane's thinned points lie a
  plane voxel apart and score alike wherever they slide).
- **ok only on evidence.** ``validity`` lists the rules (overlap, RMSE, residual at the noise
  floor, conditioning, agreement of starts, no rival pose, forward-backward consistency, the
  trusted prior's bound). Each pair records every check with its value and limit, and the
  names of the ones that failed (``reasons``); a pair is ok only when all pass.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from surfcli import cores
from surfcli.cores import open3d_one_thread
from surfcli.geometry.knn_grid import NearestIndexes
from surfcli.geometry.transforms import rotation_angle
from surfcli.registration.features import PreparedCloud
from surfcli.registration.validity import (Check, ValidityConfig, centre_and_radius,
                                          conditioning, cross_residual, own_residual,
                                          pose_distance)


@dataclass
class PairwiseConfig:
    """Coarse-to-fine pairwise alignment (Filko §5.3)."""

    ransac_distance_voxels: float = 1.5
    """RANSAC inlier distance in coarse voxels (paper silent; Open3D tutorial: 1.5)."""
    ransac_max_iterations: int = 100_000
    """RANSAC iterations at most (Open3D's default)."""
    ransac_confidence: float = 0.999
    """RANSAC stops early at this confidence (Open3D's default)."""
    ransac_edge_length: float = 0.9
    """Correspondence edge-length similarity checker (Open3D tutorial)."""
    coarse_icp_distance_m: float = 0.010
    """Coarse point-to-plane ICP maximum correspondence distance (Filko §5.3: 10 mm)."""
    fine_icp_distance_m: float = 0.005
    """Fine point-to-plane ICP maximum correspondence distance (Filko §5.3: 5 mm)."""
    coarse_icp_on_subject: bool = False
    """Run the coarse ICP on the fine cloud without the support plane (when one was found),
    the fine ICP on the whole fine cloud. Paper silent. From a start some millimetres and a
    degree off, a table of ten times the subject's points makes point-to-plane ICP's steps
    along the table ill-conditioned, and it slid by decimetres on the simulated views; the
    subject alone locks the pose first, then the plane fixes height and tilt."""
    icp_max_iterations: int = 100
    """Safety bound on the iterations of one ICP step; the steps stop on convergence
    (``icp_relative_change``) long before it on any pair that can be aligned."""
    icp_relative_change: float = 1e-7
    """An ICP step stops when fitness and RMSE change relatively less than this."""
    medium_voxel_m: float = 0.006
    """The first ICP scale: every start is refined on the fine cloud thinned to this voxel
    (three fine voxels; ten times fewer points, so all starts can be tried)."""
    refine_candidates: int = 2
    """Candidate poses (groups of starts that agree on the medium scale) refined on the fine
    cloud, best first: the best and its strongest rival when that scores at least half the
    best (a weaker one cannot become a rival, ``ValidityConfig.ambiguity_ratio``)."""
    medium_max_iterations: int = 40
    """Safety bound of the medium-scale ICP of each start: a start in the right basin
    converges within it; one that does not is far off and is not refined further."""
    polish_distances_m: tuple[float, ...] = (0.002, 0.001)
    """ICP steps after the fine one, with these maximum correspondence distances (paper
    silent): the fine voxel and half of it (see the module docstring, "Polish")."""
    polish_noise_ratio: float = 3.0
    """A polish step runs only when its distance is at least this many times the clouds'
    own residual (``validity.own_residual``, the mean of both): on a cloud with 1 mm noise a
    1 mm gate would keep the points whose noise happens to be small."""
    ransac_runs: int = 4
    """Independent RANSAC runs, seeds ``seed``, ``seed + 1``, ...: each is a start, and the
    agreement of their refined answers is evidence (``validity``). RANSAC on 2k coarse points
    takes ~0.1 s."""
    ransac_mutual_filter: bool = True
    """Keep only mutual nearest FPFH matches; a small coarse cloud (< 200 points) skips it,
    since too few mutual matches remain."""
    use_ransac: bool = True
    """Run the coarse RANSAC step (off: ICP from the prior alone)."""
    min_fitness: float = 0.25
    """Fail when neither cloud has this share of its subject points matched within the fine
    distance (the larger of the two directions' shares counts)."""
    max_rmse_m: float = 0.003
    """Fail above this fine-ICP inlier RMSE, metres."""
    max_prior_deviation_m: float = 0.10
    """With a trusted prior: fail when the correction moves the source centroid further.
    The pose error of both recordings counts, and an orientation error acts through the
    distance to the subject: 2 deg per axis on each of two recordings 650 mm from the wound
    moves one's surface relative to the other's by up to ~80 mm (was 50 mm, which refused
    correct corrections of 52 mm on the simulated NBV views)."""
    max_prior_deviation_deg: float = 10.0
    """With a trusted prior: fail when the correction rotates by more, degrees."""
    seed: int = 0
    """Seed of Open3D's random generator (RANSAC)."""
    validity: ValidityConfig = field(default_factory=ValidityConfig)
    """The rules that make a pair ok (``validity``)."""


@dataclass
class StageResult:
    name: str
    target_T_source: np.ndarray
    fitness: float
    inlier_rmse: float
    correspondences: int


@dataclass
class PairwiseResult:
    """The alignment of a source recording to a target recording.

    Attributes
    ----------
    source, target : int
        Recording indices.
    target_T_source : (4, 4) float64
        Correction in W: ``target_T_source @ p`` puts source points (in W, with their prior)
        onto the target (in W, with its prior).
    fitness : float
        Share of the source's subject points with a target point within the fine distance.
    fitness_reverse : float
        The same share of the target's subject points (the symmetric overlap).
    inlier_rmse : float
        RMSE of the source's matches, metres.
    information : (6, 6) float64
        Open3D's information matrix of the fine correspondences (the pose graph's weight).
    failed : str or None
        Why the alignment failed (the messages of the failed checks); None when it is ok.
    reasons : list of str
        Names of the failed checks (``validity``), empty when ok.
    checks : list of Check
        Every rule with its measured value and limit.
    evidence : dict
        The candidates (start, score, which starts agreed) and the measured quantities.
    start : str
        The start whose refinement is the answer.
    stages : list of StageResult
    """

    source: int
    target: int
    target_T_source: np.ndarray
    fitness: float
    inlier_rmse: float
    information: np.ndarray
    failed: str | None
    start: str
    seconds: float
    stages: list[StageResult] = field(default_factory=list)
    fitness_reverse: float = 0.0
    reasons: list[str] = field(default_factory=list)
    checks: list[Check] = field(default_factory=list)
    evidence: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.failed is None

    def summary(self) -> dict[str, Any]:
        return {"source": self.source, "target": self.target,
                "status": "ok" if self.ok else "failed", "reason": self.failed,
                "reasons": list(self.reasons),
                "fitness": round(self.fitness, 4),
                "fitness_reverse": round(self.fitness_reverse, 4),
                "inlier_rmse_m": self.inlier_rmse,
                "start": self.start, "seconds": round(self.seconds, 3),
                "target_T_source": self.target_T_source,
                "stages": [{"name": s.name, "fitness": round(s.fitness, 4),
                            "inlier_rmse_m": s.inlier_rmse,
                            "correspondences": s.correspondences} for s in self.stages],
                "checks": [c.as_dict() for c in self.checks],
                "evidence": self.evidence,
                "information": self.information}


@dataclass
class IcpResult:
    """What ``_icp`` returns (the fields of Open3D's ``RegistrationResult`` used here)."""

    transformation: np.ndarray
    fitness: float
    inlier_rmse: float
    correspondence_set: np.ndarray
    """Indices of the matched source points."""
    iterations: int = 0


class _Trees:
    """Points, normals, a ``cKDTree`` and bounded-nearest grids per Open3D cloud, built once
    per pair: every ICP run, score and residual of a pair queries the same few clouds
    (Open3D's ICP and ``evaluate_registration`` build a new tree on each call)."""

    def __init__(self):
        self._d: dict[int, tuple] = {}
        self._trees: dict[int, Any] = {}
        self._grids = NearestIndexes()

    def get(self, pcd) -> tuple[np.ndarray, np.ndarray | None]:
        """The cloud's points and normals (None without normals)."""
        k = id(pcd)
        if k not in self._d:
            nrm = np.asarray(pcd.normals) if pcd.has_normals() else None
            self._d[k] = (pcd, np.asarray(pcd.points), nrm)
        return self._d[k][1:]

    def tree(self, pcd):
        """A ``cKDTree`` of the cloud's points."""
        from scipy.spatial import cKDTree

        k = id(pcd)
        if k not in self._trees:
            self._trees[k] = cKDTree(self.get(pcd)[0])
        return self._trees[k]

    def nearest(self, pcd, bound: float):
        """The cloud's index for nearest-point queries within ``bound``
        (``knn_grid.NearestIndexes``: a grid with cells of half the first bound asked, shared
        by the bounds it serves). The time of a query hardly depends on the cell: 12.6-14.4 ms
        for 75k queries of a 75k-point polish cloud within 1 mm with cells of 0.9-2.7 mm,
        37 ms with ``cKDTree``; 7-9 ms against 16-22 ms on its 36k-point voxel cloud at
        1-10 mm."""
        return self._grids.get(id(pcd), lambda: self.get(pcd)[0], bound)


def _euler_pose(x: np.ndarray) -> np.ndarray:
    """The small motion (alpha, beta, gamma, tx, ty, tz) as a pose, R = Rz Ry Rx (Open3D's
    ``TransformVector6dToMatrix4d``)."""
    a, b, c = x[:3]
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    T = np.eye(4)
    T[:3, :3] = [[cc * cb, cc * sb * sa - sc * ca, cc * sb * ca + sc * sa],
                 [sc * cb, sc * sb * sa + cc * ca, sc * sb * ca - cc * sa],
                 [-sb, cb * sa, cb * ca]]
    T[:3, 3] = x[3:]
    return T


def _icp(source, target, distance: float, init: np.ndarray, iterations: int,
         relative: float = 1e-7, trees: _Trees | None = None) -> IcpResult:
    """Point-to-plane ICP (Chen and Medioni), Open3D's ``registration_icp`` step for step:
    match each source point to its nearest target point within ``distance``, take one
    Gauss-Newton step of ``sum ((T p - q) . n_q)^2``, and stop when fitness and RMSE both
    change by less than ``relative`` or after ``iterations`` steps (the same update and stop
    rule, so the same poses: tests/test_registration_validity.py). When the states start to
    repeat (``_cycle``) the state the last step would land on is returned without the steps:
    on a wound-pressure PhoXi M capture 5 of 90 calls cycled on 160k points to the 100-step
    limit, half of the alignment's time. The target's index for the search comes from
    ``trees``, built once per pair (``_Trees.nearest``: a grid, cKDTree's distances bit for
    bit); a query of every source point with scipy's ``cKDTree`` took 13 ms where one Open3D
    iteration took 69 ms (12k-point milk-carton pair, 10 mm gate, loaded 2-core machine), the
    grid 0.4-0.7 of the tree's time (bench/bench_icp.py); the whole pair against Open3D's
    ICP is timed in bench/bench_registration_suite.py."""
    trees = trees or _Trees()
    P0 = trees.get(source)[0]
    Q, N = trees.get(target)
    grid = trees.nearest(target, distance)
    threads = cores.threads(2)
    T = np.array(init, dtype=np.float64, copy=True)

    def match(T):
        P = P0 @ T[:3, :3].T + T[:3, 3]
        d, j = grid.query(P, distance, threads)
        ok = np.flatnonzero(np.isfinite(d))
        if len(ok) == 0:
            return P, ok, j[:0], 0.0, 0.0
        return P, ok, j[ok], len(ok) / max(len(P0), 1), float(np.sqrt(np.mean(d[ok] ** 2)))

    P, ok, j, fit, rmse = match(T)
    seen = [(T, ok, j, fit, rmse)]  # the last few states, to recognise a cycle
    k = 0
    for k in range(1, iterations + 1):
        if len(ok) < 6 or N is None:
            break
        p, n = P[ok], N[j]
        J = np.hstack([np.cross(p, n), n])
        r = np.einsum("ij,ij->i", p - Q[j], n)
        try:
            x = np.linalg.solve(J.T @ J, -(J.T @ r))
        except np.linalg.LinAlgError:
            break
        T = _euler_pose(x) @ T
        prev = (fit, rmse)
        P, ok, j, fit, rmse = match(T)
        if abs(prev[0] - fit) < relative and abs(prev[1] - rmse) < relative:
            break
        period = _cycle(seen, T, ok, j)
        if period:  # the states repeat: the one the remaining steps would end on is known
            r = (iterations - k) % period
            if r:
                T, ok, j, fit, rmse = seen[r - period]
            return IcpResult(T, fit, rmse, ok, iterations)
        seen = (seen + [(T, ok, j, fit, rmse)])[-CYCLE_MAX:]
    return IcpResult(T, fit, rmse, ok, k)


CYCLE_MAX = 4  # the longest cycle of ICP states looked for (2 and 3 seen on real pairs)


def _cycle(seen: list, T: np.ndarray, ok: np.ndarray, j: np.ndarray) -> int:
    """The period of a cycle the ICP has entered, or 0. Near convergence one correspondence
    can flip in and out at the gate: the pose then alternates between two or three states for
    ever (0.1 um, 1 urad apart), fitness changes by one point in 10^5 each step, and Open3D's
    stop rule (fitness and RMSE changes below 1e-7) never fires, so all ``iterations`` steps
    run. A state is its correspondences (the same source points matched to the same target
    points) and its pose: when both equal those ``period`` steps back (the pose to 1e-12),
    every later step repeats, so the state after all the steps is known without taking them."""
    for period in range(1, len(seen) + 1):
        T0, ok0, j0 = seen[-period][:3]
        if len(ok0) == len(ok) and np.array_equal(ok0, ok) and np.array_equal(j0, j) and \
                np.abs(T0 - T).max() < 1e-12:
            return period
    return 0


def _stage(name: str, r) -> StageResult:
    return StageResult(name, np.asarray(r.transformation).copy(), float(r.fitness),
                       float(r.inlier_rmse), int(len(r.correspondence_set)))


def ransac(source: PreparedCloud, target: PreparedCloud, config: PairwiseConfig,
           coarse_voxel_m: float):
    """Open3D's feature-matching RANSAC on the coarse clouds (mutual FPFH matches), on one
    thread: with more it returns a different answer on each run for one seed
    (``cores.open3d_one_thread``)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    o3d.utility.random.seed(int(config.seed))
    d = config.ransac_distance_voxels * coarse_voxel_m
    mutual = config.ransac_mutual_filter and min(len(source.coarse.points),
                                                 len(target.coarse.points)) >= 200
    with open3d_one_thread():
        return reg.registration_ransac_based_on_feature_matching(
            source.coarse, target.coarse, source.fpfh, target.fpfh, mutual, d,
            reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(config.ransac_edge_length),
             reg.CorrespondenceCheckerBasedOnDistance(d)],
            reg.RANSACConvergenceCriteria(config.ransac_max_iterations,
                                          config.ransac_confidence))


def _medium(p: PreparedCloud, voxel: float):
    """The fine cloud thinned to ``voxel`` (cached on the prepared cloud)."""
    cache = p.__dict__.setdefault("_medium", {})
    if voxel not in cache:
        m = p.fine.voxel_down_sample(voxel) if voxel > 0 else p.fine
        if m.has_normals():
            m.normalize_normals()
        cache[voxel] = m
    return cache[voxel]


def _arrays(pcd) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(pcd.points), np.asarray(pcd.normals)


def _tree(p: PreparedCloud, which: str = "subject"):
    """A ``cKDTree`` of the fine cloud (``which="fine"``) or of its subject, built once per
    prepared cloud: every score, residual and check of a pair queries the same trees (Open3D's
    ``evaluate_registration`` builds a new one on each call)."""
    from scipy.spatial import cKDTree

    cache = p.__dict__.setdefault("_trees", {})
    if which == "subject" and p.subject is None:
        which = "fine"
    if which not in cache:
        cache[which] = cKDTree(np.asarray((p.fine if which == "fine" else p.subject).points))
    return cache[which]


def _own_noise(p: PreparedCloud) -> float:
    cache = p.__dict__
    if "_own_noise" not in cache:
        cache["_own_noise"] = own_residual(*_arrays(p.fine_subject), tree=_tree(p))
    return cache["_own_noise"]


def _grid(p: PreparedCloud, bound: float, which: str = "subject"):
    """An index of the fine cloud or its subject (as ``_tree``) for nearest-point queries
    within ``bound`` (``_Trees.nearest``), built once per prepared cloud and shared by the
    bounds it serves."""
    cache = p.__dict__.setdefault("_grids", NearestIndexes())
    if which == "subject" and p.subject is None:
        which = "fine"
    return cache.get(which, lambda: np.asarray((p.fine if which == "fine" else
                                                 p.subject).points), bound)


def _matched(points: np.ndarray, grid, T: np.ndarray, distance: float):
    """Share of ``points`` (after ``T``) with a grid point within ``distance``, the RMSE of
    those distances and their count: Open3D's ``evaluate_registration`` (fitness,
    inlier_rmse, correspondences) on a grid built once."""
    d, _ = grid.query(points @ T[:3, :3].T + T[:3, 3], distance, cores.threads(2))
    d = d[np.isfinite(d)]
    if len(points) == 0 or len(d) == 0:
        return 0.0, 0.0, 0
    return len(d) / len(points), float(np.sqrt(np.mean(d * d))), int(len(d))


def _score(source: PreparedCloud, target: PreparedCloud, T: np.ndarray, distance: float):
    """Matched shares in both directions on the subjects, and the forward inlier RMSE."""
    f, rmse, n = _matched(np.asarray(source.fine_subject.points), _grid(target, distance), T,
                          distance)
    b, _, _ = _matched(np.asarray(target.fine_subject.points), _grid(source, distance),
                       np.linalg.inv(T), distance)
    return float(f), float(b), float(rmse), int(n)


def overlap_scores(source: PreparedCloud, target: PreparedCloud, T: np.ndarray,
                   distance: float) -> tuple[float, float, float, int]:
    """Matched share of the source's subject points (after ``T``) within ``distance`` of
    the target's, the same share of the target's, the forward inlier RMSE (m) and the
    forward match count: the measure of the ``overlap`` and ``rmse`` checks."""
    return _score(source, target, T, distance)


def _polish_noise(p: PreparedCloud, trees: _Trees) -> float:
    """``validity.own_residual`` of the polish cloud (cached), on the pair's tree of it (the
    one its ICP steps query)."""
    cache = p.__dict__
    if "_polish_noise" not in cache:
        pts, nrm = trees.get(p.polish)
        cache["_polish_noise"] = own_residual(pts, nrm, tree=trees.tree(p.polish))
    return cache["_polish_noise"]


def _polish(source: PreparedCloud, target: PreparedCloud, T: np.ndarray,
            config: PairwiseConfig, it: int, rel: float, name: str, stages: list,
            trees: _Trees, on_sample: bool = True) -> np.ndarray:
    """The polish steps (module docstring) from ``T``: each distance of
    ``polish_distances_m`` that is at least ``polish_noise_ratio`` times the clouds' own
    residual (the mean of both). ``on_sample``: on the polish clouds
    (``PreparedCloud.polish``), and at the fine distance when no polish distance clears
    their noise; otherwise on the fine voxel clouds, gated by their own residual. A step
    that matches fewer than ``validity.min_correspondences`` points is no evidence and ends
    the polishing."""
    if on_sample:
        a, b = source.polish, target.polish
        own = float(np.nanmean([_polish_noise(source, trees), _polish_noise(target, trees)]))
    else:
        a, b = source.fine, target.fine
        own = float(np.nanmean([_own_noise(source), _own_noise(target)]))
    ds = [d for d in config.polish_distances_m
          if np.isfinite(own) and d >= config.polish_noise_ratio * own]
    if on_sample and not ds:
        ds = [config.fine_icp_distance_m]
    for d in ds:
        r = _icp(a, b, d, T, it, rel, trees)
        if len(r.correspondence_set) < config.validity.min_correspondences:
            break
        stages.append(_stage(f"{name}_{1000 * d:g}mm", r))
        T = np.asarray(r.transformation).copy()
    return T


def align_pair(source: PreparedCloud, target: PreparedCloud, config: PairwiseConfig | None = None,
               coarse_voxel_m: float = 0.02, trusted_prior: bool = False,
               source_index: int = 1, target_index: int = 0,
               with_information: bool = False) -> PairwiseResult:
    """Align ``source`` to ``target`` (both in W) from several starts, multi-scale ICP, and
    judge the answer (``validity``).

    Returns a result whether or not the alignment is ok; ``reasons`` names the failed
    checks and ``failed`` says why in words.
    """
    import open3d as o3d

    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        return _align_pair(source, target, config or PairwiseConfig(), coarse_voxel_m,
                           trusted_prior, source_index, target_index, with_information)


def _align_pair(source, target, config, coarse_voxel_m, trusted_prior, source_index,
                target_index, with_information) -> PairwiseResult:
    import open3d as o3d

    vc = config.validity
    t0 = time.perf_counter()
    stages: list[StageResult] = []
    it, rel = config.icp_max_iterations, config.icp_relative_change
    src_m, tgt_m = _medium(source, config.medium_voxel_m), _medium(target, config.medium_voxel_m)
    trees = _Trees()
    centre, radius = centre_and_radius(np.asarray(source.fine_subject.points))

    # -- starts: (name, origin, T). Starts with one origin are not independent. ----------
    starts: list[tuple[str, str, np.ndarray]] = [("prior", "prior", np.eye(4))]
    # The prior refined at wide distances first (60 mm, then 30 mm): 2 deg of error on each
    # of two recordings 650 mm away can put their surfaces 50-80 mm apart, beyond one 10 mm
    # step's reach. On the medium cloud with the thinned support plane: on the coarse subject
    # alone a leg's roll is free and this step turned it by 20 deg.
    d = config.ransac_distance_voxels * coarse_voxel_m
    pr = _icp(src_m, tgt_m, 2.0 * d, np.eye(4), it, 1e-6, trees)
    pr = _icp(src_m, tgt_m, d, np.asarray(pr.transformation), it, 1e-6, trees)
    stages.append(_stage("prior_wide_icp", pr))
    if not (trusted_prior and _beyond_prior(source, np.asarray(pr.transformation), config)):
        starts.append(("prior_wide_icp", "prior", np.asarray(pr.transformation).copy()))
    if config.use_ransac and len(source.coarse.points) >= 3 and len(target.coarse.points) >= 3:
        for k in range(max(0, config.ransac_runs)):
            r = ransac(source, target, replace(config, seed=config.seed + k), coarse_voxel_m)
            st = _stage(f"ransac_{k}", r)
            stages.append(st)
            T_r = np.asarray(r.transformation).copy()
            if len(r.correspondence_set) < 3:
                st.name += "_no_match"
            elif trusted_prior and _beyond_prior(source, T_r, config):
                # A trusted prior is off by millimetres: a RANSAC answer far from it is a
                # match of look-alike surfaces (a box's sides, a cylinder's length).
                st.name += "_rejected_beyond_prior"
            else:
                starts.append((f"ransac_{k}", f"ransac_{k}", T_r))

    # -- scale 1: every start on the medium cloud; starts that agree form a candidate -----
    cands: list[dict[str, Any]] = []
    for name, origin, init in starts:
        r = _icp(src_m, tgt_m, config.coarse_icp_distance_m, init,
                 config.medium_max_iterations, rel, trees)
        T = np.asarray(r.transformation).copy()
        for c in cands:
            if pose_distance(T, c["T"], centre, radius) < vc.agree_m * 2:
                c["starts"].append(name)
                c["origins"].add(origin)
                if r.fitness > c["fitness"]:
                    c.update(T=T, fitness=float(r.fitness), start=name)
                break
        else:
            cands.append({"T": T, "fitness": float(r.fitness), "start": name,
                          "starts": [name], "origins": {origin}})
    for c in cands:
        c["score"] = float(np.mean(_score(source, target, c["T"],
                                          config.coarse_icp_distance_m)[:2]))
    # Ties (within 0.02) go to the smaller correction, i.e. towards the prior: a large plane
    # scores alike wherever it slides.
    cands.sort(key=lambda c: (-round(c["score"] / 0.02), _deviation(source, c["T"])[0]))

    # -- scales 2 and 3: the best candidates on the fine cloud, 10 mm then 5 mm ----------
    src_c, tgt_c = (source.fine_subject, target.fine_subject) if config.coarse_icp_on_subject \
        else (source.fine, target.fine)
    refined = []
    chosen = [c for c in cands[:max(1, config.refine_candidates)]
              if c is cands[0] or c["score"] >= 0.5 * cands[0]["score"]]
    for c in chosen:
        a = _icp(src_c, tgt_c, config.coarse_icp_distance_m, c["T"], it, rel, trees)
        b = _icp(source.fine, target.fine, config.fine_icp_distance_m,
                 np.asarray(a.transformation), it, rel, trees)
        T = np.asarray(b.transformation).copy()
        f, fr, rmse, n = _score(source, target, T, config.fine_icp_distance_m)
        refined.append({**c, "T": T, "fitness_f": f, "fitness_r": fr, "rmse": rmse, "n": n,
                        "score": 0.5 * (f + fr), "stage_coarse": _stage(
                            f"coarse_icp_{c['start']}", a), "stage_fine": _stage(
                            f"fine_icp_{c['start']}", b)})
    # Candidates that the fine scale brought together are one answer.
    merged: list[dict[str, Any]] = []
    for c in sorted(refined, key=lambda c: -c["score"]):
        for m in merged:
            if pose_distance(c["T"], m["T"], centre, radius) < vc.agree_m:
                m["starts"] += c["starts"]
                m["origins"] |= c["origins"]
                break
        else:
            merged.append(c)
    best = merged[0]
    stages += [best["stage_coarse"], best["stage_fine"]]
    own = float(np.nanmean([_own_noise(source), _own_noise(target)]))
    T = _polish(source, target, best["T"], config, it, rel, "polish_icp", stages, trees,
                on_sample=False)
    if T is not best["T"]:
        f, fr, rmse, n = _score(source, target, T, config.fine_icp_distance_m)
        best.update(T=T, fitness_f=f, fitness_r=fr, rmse=rmse, n=n, score=0.5 * (f + fr))
    rival = max((c["score"] for c in merged[1:]), default=0.0)
    # Unrefined candidates are compared at the coarse distance (a rival that is only
    # near-right there is still a rival).
    rival = max([rival] + [c["score"] for c in cands[len(chosen):]])

    # -- evidence ---------------------------------------------------------------------
    # From the answer's inverse a right answer converges in a few iterations; a wrong one
    # moves away, which a bounded run shows as well.
    # The backward run takes the forward run's steps (5 mm, then the polish) on the fine
    # voxel clouds alone: a second sampling of both surfaces, so the two directions are
    # estimates from different points.
    back = _icp(target.fine, source.fine, config.fine_icp_distance_m, np.linalg.inv(T),
                min(it, 30), rel, trees)
    stages.append(_stage("backward_fine_icp", back))
    T_back = _polish(target, source, np.asarray(back.transformation).copy(), config,
                     min(it, 30), rel, "backward_polish_icp", stages, trees, on_sample=False)
    fb = pose_distance(T, np.linalg.inv(T_back), centre, radius)
    sp, sn = _arrays(source.fine_subject)
    tp, tn = _arrays(target.fine_subject)
    cross, mp, mn = cross_residual(sp, tp, tn, T, config.fine_icp_distance_m,
                                   tgt_tree=_grid(target, config.fine_icp_distance_m))
    fp, fpn = _arrays(source.fine)
    _, hp, hn = cross_residual(fp, *_arrays(target.fine), T, config.fine_icp_distance_m,
                               tgt_tree=_grid(target, config.fine_icp_distance_m, "fine"))
    cond, eig = conditioning(hp, hn)
    info = np.zeros((6, 6))
    if with_information:   # one thread: a parallel sum is not repeatable to the last bit
        with open3d_one_thread():
            info = np.asarray(o3d.pipelines.registration
                              .get_information_matrix_from_point_clouds(
                                  source.fine, target.fine, config.fine_icp_distance_m, T))
    f, fr, rmse, n = best["fitness_f"], best["fitness_r"], best["rmse"], best["n"]
    noise_limit = vc.noise_ratio * own + vc.noise_floor_m
    agreeing = len(best["origins"])
    moved, turned = _deviation(source, T)
    within_prior = not _beyond_prior(source, T, config)
    checks = [
        Check("overlap", max(f, fr) >= config.min_fitness and n >= vc.min_correspondences,
              max(f, fr), config.min_fitness,
              f"matched share {max(f, fr):.3f} (source {f:.3f}, target {fr:.3f}; {n} points) "
              f"< {config.min_fitness} or fewer than {vc.min_correspondences} points: the "
              "clouds do not overlap enough, or no match was found"),
        Check("rmse", rmse <= config.max_rmse_m, rmse, config.max_rmse_m,
              f"inlier RMSE {1000 * rmse:.2f} mm > {1000 * config.max_rmse_m:.2f} mm"),
        Check("noise", bool(cross <= noise_limit), cross, noise_limit,
              f"point-to-plane residual {1000 * cross:.3f} mm > {vc.noise_ratio} x the clouds' "
              f"own {1000 * own:.3f} mm + {1000 * vc.noise_floor_m:.1f} mm: the surfaces do not "
              "lie on each other"),
        Check("degenerate", cond >= vc.min_conditioning, cond, vc.min_conditioning,
              f"the geometry constrains the pose weakly in one direction (conditioning "
              f"{cond:.1e} < {vc.min_conditioning:.0e}): a plane, sphere or cylinder lets ICP "
              "slide"),
        Check("agreement", agreeing >= vc.min_agreeing_starts or
              (trusted_prior and within_prior), agreeing, vc.min_agreeing_starts,
              f"only {agreeing} independent start(s) reached the answer "
              f"({', '.join(best['starts'])}); no second estimate confirms it"),
        Check("ambiguous", rival < vc.ambiguity_ratio * best["score"], rival,
              vc.ambiguity_ratio * best["score"],
              f"a distinct pose scores {rival:.3f} against the answer's {best['score']:.3f}: "
              "two answers are plausible"),
        Check("forward_backward", fb <= vc.forward_backward_m, fb, vc.forward_backward_m,
              f"aligning target to source lands {1000 * fb:.2f} mm from the inverse answer"),
    ]
    if trusted_prior:
        checks.append(Check(
            "prior", within_prior, moved, config.max_prior_deviation_m,
            f"correction of {1000 * moved:.0f} mm / {turned:.1f} deg exceeds the prior's bound "
            f"({1000 * config.max_prior_deviation_m:.0f} mm / "
            f"{config.max_prior_deviation_deg} deg): a wrong match"))
    bad = [c for c in checks if not c.passed]
    evidence = {
        "score": best["score"], "rival_score": rival, "agreeing_starts": sorted(best["starts"]),
        "independent_agreeing": agreeing, "starts": [s[0] for s in starts],
        "candidates": [{"start": c["start"], "starts": c["starts"],
                        "score": round(c["score"], 4)} for c in cands],
        "own_residual_m": own, "cross_residual_m": cross, "forward_backward_m": fb,
        "conditioning": cond, "hessian_eigenvalues": [float(v) for v in eig],
        "correction_m": moved, "correction_deg": turned}
    # The checks judge the answer on the voxel clouds; the pose reported is its refinement
    # on the polish clouds (module docstring, "Polish"), when that stays within the
    # forward-backward bound of it (a surface that lets ICP slide keeps the judged pose).
    T_s = _polish(source, target, T, config, it, rel, "sample_polish_icp", stages, trees) \
        if source.sample is not None and target.sample is not None else T
    shift = pose_distance(T_s, T, centre, radius)
    evidence["sample_polish_m"] = shift
    evidence["sample_polish_used"] = bool(shift <= vc.forward_backward_m)
    if evidence["sample_polish_used"]:
        T = T_s
    return PairwiseResult(source=source_index, target=target_index, target_T_source=T,
                          fitness=f, fitness_reverse=fr, inlier_rmse=rmse, information=info,
                          failed="; ".join(c.message for c in bad) or None,
                          reasons=[c.name for c in bad], checks=checks, evidence=evidence,
                          start=best["start"], seconds=time.perf_counter() - t0,
                          stages=stages)


def _deviation(source: PreparedCloud, T: np.ndarray) -> tuple[float, float]:
    """How far a correction moves the source's centroid (m) and turns it (degrees)."""
    c = np.asarray(source.fine_subject.points).mean(axis=0)
    moved = float(np.linalg.norm(T[:3, :3] @ c + T[:3, 3] - c))
    return moved, float(np.degrees(rotation_angle(np.eye(3), T[:3, :3])))


def _beyond_prior(source: PreparedCloud, T: np.ndarray, config: PairwiseConfig) -> bool:
    moved, turned = _deviation(source, T)
    return moved > config.max_prior_deviation_m or turned > config.max_prior_deviation_deg


def config_dict(config: PairwiseConfig) -> dict[str, Any]:
    return asdict(config)
