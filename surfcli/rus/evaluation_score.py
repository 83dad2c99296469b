"""The reconstruction evaluation score of the RUS paper (§III-F, Eq. 2-5).

Three metrics of a reconstructed subject cluster, none of which needs ground truth:

- **Metric 1** (Eq. 2), ratio of inliers: statistical outlier removal (Rusu et al. [19], the
  PCL filter [20]) on the subject cluster with 50 neighbours and 0.75 standard deviations;
  the points "above and below the surface that are removed during clustering" count as
  outliers too.
- **Metric 2** (Eq. 3), continuous area: the area of the 2D concave hull (alpha shape) of the
  projected cluster over the area of its 2D convex hull.
- **Metric 3** (Eq. 4), normalised spread of neighbourhood normals: at t = 50 points chosen
  by farthest point sampling, the angles between the normals of their k = 20 neighbours;
  ``sqrt(sum_t Var / sum_t Mean)``.
- **Score** (Eq. 5): ``beta1 M1 + beta2 M2 - beta3 M3`` with every beta = 0.33.

Where the paper is silent or ambiguous, the decision is stated next to the code and in
``docs/score.md``; the tests in ``tests/test_score.py`` pin each one.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from surfcli import cores
from surfcli.errors import InputError
from surfcli.geometry.alpha_shape import (AlphaShape, alpha_shape, apply_projection,
                                          check_not_degenerate, convex_hull,
                                          grid_subsample_2d, project_2d)
from surfcli.geometry.curvature import least_axes
from surfcli.geometry.sampling import farthest_point_sampling


@dataclass
class ScoreConfig:
    """Configuration of ``surfcli score`` (written to ``config/score.json``)."""

    sor_neighbors: int = 50
    """Metric 1: neighbours of the statistical outlier removal (RUS §III-F-1: "50 nearest
    neighbours"). As in PCL [20], the point itself is not one of them."""
    sor_std_ratio: float = 0.75
    """Metric 1: a point is an outlier when its mean distance to its neighbours exceeds the
    mean of those distances by more than this many standard deviations (RUS §III-F-1)."""
    sor_max_queries: int | None = 50_000
    """Metric 1 on large clusters: above this many points the inlier ratio is estimated from
    a seeded uniform sample of this many query points (their neighbours still come from the
    whole cluster); standard error <= 0.5/sqrt(n) = 0.002. ``None``: always exact. Not in the
    paper: it keeps a 300k-point composite under a second (``docs/score.md``)."""
    count_clustering_removed: bool = True
    """Metric 1: count as outliers the points that clustering removed from above and below
    the surface (RUS §III-F-1, last sentence), i.e. the non-subject points whose projection
    falls inside the subject's concave hull (its footprint). Table and background points
    around the subject are not counted."""
    projection: str = "z"
    """Metric 2: ``z`` projects along the base frame's z axis (the top view: the paper
    flattens along z in §III-D and shows the concavity from the top in Fig. 6); ``pca``
    projects onto the cluster's best-fit plane (a surface not seen from above)."""
    alpha_radius_factor: float = 4.0
    """Metric 2: the alpha shape keeps Delaunay triangles with circumradius below this many
    median nearest-neighbour spacings of the projected points. The paper gives no alpha;
    4 keeps a hole-free random sample whole and sees holes wider than ~8 spacings
    (``surfcli.geometry.alpha_shape.DEFAULT_RADIUS_FACTOR``)."""
    alpha_radius_m: float | None = None
    """Metric 2: a fixed alpha radius (m) instead of the factor; for comparing clouds of
    different densities on one scale."""
    metric2_max_points: int = 40_000
    """Metric 2: the projection is thinned to about this many points on a square grid before
    the Delaunay triangulation (one point per cell), for speed; the spacing, and with it the
    alpha radius, is measured after thinning. Not in the paper."""
    fps_samples: int = 50
    """Metric 3: t, points chosen by farthest point sampling (RUS §III-F-3: t = 50)."""
    normal_neighbors: int = 20
    """Metric 3: k, neighbours of each sampled point, the point included (RUS §III-F-3:
    k = 20)."""
    normal_estimation_neighbors: int = 30
    """Metric 3, for clouds without normals: normals are estimated by PCA of this many
    nearest neighbours (the paper's [25], Rusu's normal estimation; the neighbourhood size is
    not given)."""
    beta1: float = 0.33
    """Eq. 5: weight of Metric 1 (RUS §III-F: "each metric is weighted equally at 0.33")."""
    beta2: float = 0.33
    """Eq. 5: weight of Metric 2."""
    beta3: float = 0.33
    """Eq. 5: weight of Metric 3, which is subtracted (Eq. 5: ``... - beta3 Metric3``)."""
    drop: tuple[int, ...] = ()
    """Metrics left out of the score (weight 0), for the ablation of RUS Fig. 9 b-d; they
    are still computed and reported."""
    seed: int = 0
    """Seed of the Metric 1 query sample and of the spacing estimate."""

    def __post_init__(self) -> None:
        self.drop = tuple(sorted({int(d) for d in self.drop}))
        if any(d not in (1, 2, 3) for d in self.drop):
            raise InputError(f"drop: metrics are 1, 2 and 3, got {list(self.drop)}")
        if self.sor_neighbors < 1 or self.fps_samples < 1 or self.normal_neighbors < 2 \
                or self.normal_estimation_neighbors < 3:
            raise InputError("neighbour and sample counts must be positive (k >= 2 for "
                             "Metric 3, >= 3 for normal estimation)")
        if not self.sor_std_ratio >= 0:
            raise InputError(f"sor_std_ratio must be >= 0, got {self.sor_std_ratio}")
        if self.projection not in ("z", "pca"):
            raise InputError(f"projection must be z or pca, got {self.projection!r}")
        if self.alpha_radius_m is not None and not self.alpha_radius_m > 0:
            raise InputError(f"alpha_radius_m must be > 0, got {self.alpha_radius_m}")
        if not self.alpha_radius_factor > 0:
            raise InputError("alpha_radius_factor must be > 0")

    @property
    def weights(self) -> tuple[float, float, float]:
        """The effective (beta1, beta2, beta3) after ``drop``."""
        b = [self.beta1, self.beta2, self.beta3]
        for d in self.drop:
            b[d - 1] = 0.0
        return b[0], b[1], b[2]

    @property
    def min_points(self) -> int:
        return max(self.sor_neighbors + 1, self.fps_samples, self.normal_neighbors,
                   self.normal_estimation_neighbors, 3)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["drop"] = list(self.drop)
        return d


@dataclass
class ScoreResult:
    """The three metrics, the score, and what a figure needs to show them.

    Attributes
    ----------
    metric1, metric2, metric3, score : float
        Eq. 2, 3, 4 and 5.
    weights : (3,) tuple of float
        Effective betas (0 for a dropped metric).
    n_points : int
        Points given (subject plus the rest of the composite).
    n_subject : int
        Points of the subject cluster.
    n_sor_outliers : float
        Outliers of the statistical filter among the subject points (estimated from the
        query sample when ``sor_sampled``).
    n_removed_by_clustering : int
        Non-subject points inside the subject's footprint, counted as outliers.
    sor_sampled : bool
    sor_query : (q,) int64
        Subject-point indices whose outlier status was computed.
    sor_inlier : (q,) bool
    sor_mean_distance : (q,) float64
        Mean distance to the ``sor_neighbors`` nearest neighbours (m).
    sor_threshold : float
        Mean + std_ratio * std of the mean distances (m).
    removed_index : (r,) int64
        Indices (into the input points) of the non-subject points counted as outliers.
    alpha : AlphaShape
        The concave hull (its ``points`` are the thinned projection).
    concave_area, convex_area : float
        m^2.
    convex_vertices : (h, 2) float64
    fps_index : (t,) int64
        Subject-point indices of the farthest-point samples.
    neighborhoods : (t, k) int64
        Subject-point indices of each sample's neighbourhood (the sample first).
    neighborhood_normals : (t, k, 3) float64
    angle_var, angle_mean : (t,) float64
        Per-neighbourhood variance (rad^2) and mean (rad) of the pairwise normal angles.
    subject_points : (n_subject, 3) float64
    projected : (n_subject, 2) float64
        The projection of the subject points used by Metric 2.
    config : ScoreConfig
    """

    metric1: float
    metric2: float
    metric3: float
    score: float
    weights: tuple[float, float, float]
    n_points: int
    n_subject: int
    n_sor_outliers: float
    n_removed_by_clustering: int
    sor_sampled: bool
    sor_query: np.ndarray
    sor_inlier: np.ndarray
    sor_mean_distance: np.ndarray
    sor_threshold: float
    removed_index: np.ndarray
    alpha: AlphaShape
    concave_area: float
    convex_area: float
    convex_vertices: np.ndarray
    fps_index: np.ndarray
    neighborhoods: np.ndarray
    neighborhood_normals: np.ndarray
    angle_var: np.ndarray
    angle_mean: np.ndarray
    subject_points: np.ndarray
    projected: np.ndarray
    config: ScoreConfig = field(default_factory=ScoreConfig)
    normals_estimated: bool = True

    def summary(self) -> dict[str, Any]:
        """The JSON body of ``score/<name>.json`` (without the schema header)."""
        b1, b2, b3 = self.weights
        return {
            "score": self.score,
            "equation": "score = beta1*metric1 + beta2*metric2 - beta3*metric3 (RUS Eq. 5)",
            "metrics": {
                "metric1": {"value": self.metric1, "name": "ratio of inliers (Eq. 2)",
                            "inliers": self.n_subject - self.n_sor_outliers,
                            "subject_points": self.n_subject,
                            "sor_outliers": self.n_sor_outliers,
                            "removed_by_clustering": self.n_removed_by_clustering,
                            "sor_threshold_m": self.sor_threshold,
                            "sampled": self.sor_sampled, "queries": int(len(self.sor_query))},
                "metric2": {"value": self.metric2,
                            "name": "concave over convex 2D hull area (Eq. 3)",
                            "concave_area_m2": self.concave_area,
                            "convex_area_m2": self.convex_area,
                            "alpha_radius_m": self.alpha.radius,
                            "spacing_m": self.alpha.spacing,
                            "triangulated_points": int(len(self.alpha.points))},
                "metric3": {"value": self.metric3,
                            "name": "normalised std of neighbourhood normal angles (Eq. 4)",
                            "units": "sqrt(rad)", "samples": int(len(self.fps_index)),
                            "sum_var_rad2": float(self.angle_var.sum()),
                            "sum_mean_rad": float(self.angle_mean.sum()),
                            "normals": "estimated" if self.normals_estimated else "given"},
            },
            "weights": {"beta1": b1, "beta2": b2, "beta3": b3},
            "dropped": list(self.config.drop),
            "points": {"total": self.n_points, "subject": self.n_subject},
            "config": self.config.to_dict(),
        }


# -- Metric 1 -----------------------------------------------------------------------------

def statistical_outliers(points: np.ndarray, k: int = 50, std_ratio: float = 0.75,
                         max_queries: int | None = None, seed: int = 0, tree=None
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Statistical outlier removal (Rusu et al. 2008; PCL ``StatisticalOutlierRemoval``).

    For each query point, the mean distance ``d`` to its ``k`` nearest neighbours (itself
    excluded); a point is an inlier when ``d <= mean(d) + std_ratio * std(d)`` (sample
    standard deviation, as PCL).

    Returns
    -------
    query : (q,) int64
        The points examined: all of them, or a seeded sample of ``max_queries``.
    inlier : (q,) bool
    mean_distance : (q,) float64
    threshold : float
    """
    from scipy.spatial import cKDTree

    from surfcli.geometry.knn_grid import knn_distances

    points = np.asarray(points, dtype=np.float64)
    n = len(points)
    if n < k + 1:
        raise InputError(f"cloud has {n} points; statistical outlier removal needs at least "
                         f"{k + 1} (k = {k} neighbours)")
    if tree is None:
        tree = cKDTree(points, balanced_tree=False, compact_nodes=False)
    if max_queries is not None and n > max_queries:
        query = np.sort(np.random.default_rng(seed).choice(n, max_queries, replace=False))
    else:
        query = np.arange(n)
    # The neighbour distances by a compiled grid search: cKDTree's numbers, bit for bit, in
    # about half its CPU time for k = 50 (surfcli.geometry.knn_grid).
    if points.ndim == 2 and points.shape[1] == 3:
        d = knn_distances(points, points[query], k + 1, tree)
    else:
        d = tree.query(points[query], k=k + 1, workers=cores.scipy_workers())[0]
    mean_d = d[:, 1:].mean(axis=1)  # column 0 is the point itself (distance 0)
    threshold = float(mean_d.mean() + std_ratio * (mean_d.std(ddof=1) if len(mean_d) > 1
                                                   else 0.0))
    # A tolerance of a few ulps: on a regular grid the interior points' mean distances are
    # equal up to rounding, and rounding must not decide which of them are outliers.
    inlier = mean_d <= threshold + 1e-12 * max(threshold, 1e-300)
    return query.astype(np.int64), inlier, mean_d, threshold


# -- Metric 3 -----------------------------------------------------------------------------

def pca_normals(points: np.ndarray, query: np.ndarray, k: int, tree=None) -> np.ndarray:
    """(q, 3) unit normals at ``points[query]``: the least principal axis of each point's
    ``k`` nearest neighbours (unoriented)."""
    from scipy.spatial import cKDTree

    if tree is None:
        tree = cKDTree(points)
    k = min(k, len(points))
    _, idx = tree.query(points[query], k=k, workers=cores.scipy_workers())
    return least_axes(points[idx])


def pairwise_normal_angles(normals: np.ndarray) -> np.ndarray:
    """(t, k(k-1)/2) unoriented angles (rad, in [0, pi/2]) between every pair of the k
    normals of each of t neighbourhoods, from a (t, k, 3) array.

    ``atan2(|n_i x n_j|, |n_i . n_j|)`` instead of ``arccos``: exact near 0, where arccos of a
    rounded dot product is off by ~1e-8 rad, and the absolute dot product makes the angle
    independent of each normal's sign (estimated normals have none).
    """
    t, k, _ = normals.shape
    iu, ju = np.triu_indices(k, 1)
    a, b = normals[:, iu], normals[:, ju]
    dot = np.abs(np.einsum("tpi,tpi->tp", a, b))
    cross = np.linalg.norm(np.cross(a, b), axis=2)
    return np.arctan2(cross, dot)


def normal_variation(angles: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Eq. 4 from (t, p) angles: ``sqrt(sum_t Var_t / sum_t Mean_t)``, the per-neighbourhood
    variance (population) and mean. A perfectly flat cloud (every angle 0) gives 0."""
    var = angles.var(axis=1)
    mean = angles.mean(axis=1)
    s_mean = float(mean.sum())
    value = float(np.sqrt(var.sum() / s_mean)) if s_mean > 1e-12 else 0.0
    return value, var, mean


# -- the score ----------------------------------------------------------------------------

def score_cloud(points: np.ndarray, normals: np.ndarray | None = None,
                subject_mask: np.ndarray | None = None,
                n_removed_by_clustering: int | None = None,
                config: ScoreConfig | None = None) -> ScoreResult:
    """Score a reconstruction with RUS Eq. 2-5.

    Parameters
    ----------
    points : (n, 3) float
        Base frame, metres: the composite (with ``subject_mask``) or the subject cluster.
    normals : (n, 3) float, optional
        Unit normals; estimated by PCA (``config.normal_estimation_neighbors``) if absent.
    subject_mask : (n,) bool, optional
        The subject cluster within ``points``. The other points inside the subject's
        footprint are the ones "removed during clustering" (Metric 1). Default: every
        point is the subject.
    n_removed_by_clustering : int, optional
        The count of clustering-removed points when the caller knows it (it overrides the
        footprint test).
    config : ScoreConfig

    Raises
    ------
    InputError
        Too few points for the neighbourhoods, a degenerate (collinear) projection.
    """
    from scipy.spatial import cKDTree

    cfg = config or ScoreConfig()
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (n, 3), got {points.shape}")
    if not np.all(np.isfinite(points)):
        raise InputError("points contain NaN or inf")
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64)
        if normals.shape != points.shape:
            raise ValueError(f"normals must be {points.shape}, got {normals.shape}")
    if subject_mask is None:
        subject_mask = np.ones(len(points), bool)
    subject_mask = np.asarray(subject_mask, dtype=bool)
    if subject_mask.shape != (len(points),):
        raise ValueError(f"subject_mask must be ({len(points)},), got {subject_mask.shape}")
    subject = points[subject_mask]
    n_sub = len(subject)
    if n_sub < cfg.min_points:
        raise InputError(f"subject cluster has {n_sub} points; the score needs at least "
                         f"{cfg.min_points} (k = {cfg.sor_neighbors} neighbours for Metric 1, "
                         f"t = {cfg.fps_samples} samples for Metric 3)")

    # Metric 2 first: its checks (a degenerate projection) are the cheapest to fail on.
    proj, basis = project_2d(subject, cfg.projection)
    check_not_degenerate(proj, "subject projection")
    convex_area, convex_vertices = convex_hull(proj)
    keep = np.arange(n_sub)
    if n_sub > cfg.metric2_max_points:
        cell = np.sqrt(convex_area / cfg.metric2_max_points)
        keep = grid_subsample_2d(proj, cell)
    shape = alpha_shape(proj[keep], radius=cfg.alpha_radius_m,
                        radius_factor=cfg.alpha_radius_factor, seed=cfg.seed)
    metric2 = min(1.0, shape.area / convex_area) if convex_area > 0 else 0.0

    # Metric 1: the statistical filter on the subject cluster, plus the points clustering
    # removed. Decision (the paper's "points above and below the surface that are removed
    # during clustering"): those are the non-subject points whose projection falls inside
    # the subject's concave hull, whatever their height; the table and background beside
    # the subject are not "above or below the surface" and are not counted.
    tree = cKDTree(subject, balanced_tree=False, compact_nodes=False)
    query, inlier, mean_d, threshold = statistical_outliers(
        subject, cfg.sor_neighbors, cfg.sor_std_ratio, cfg.sor_max_queries, cfg.seed, tree)
    outlier_share = 1.0 - float(inlier.mean())
    n_sor_out = outlier_share * n_sub if len(query) < n_sub else float((~inlier).sum())
    if n_removed_by_clustering is not None:
        if n_removed_by_clustering < 0:
            raise ValueError("n_removed_by_clustering must be >= 0")
        removed_index = np.zeros(0, np.int64)
        n_removed = int(n_removed_by_clustering)
    elif cfg.count_clustering_removed and not subject_mask.all():
        others = np.flatnonzero(~subject_mask)
        oproj = apply_projection(points[others], basis)
        lo, hi = proj.min(axis=0), proj.max(axis=0)
        box = (oproj[:, 0] >= lo[0]) & (oproj[:, 0] <= hi[0]) & (oproj[:, 1] >= lo[1]) & \
            (oproj[:, 1] <= hi[1])
        inside = np.zeros(len(others), bool)
        inside[box] = shape.contains(oproj[box])
        removed_index = others[inside].astype(np.int64)
        n_removed = int(len(removed_index))
    else:
        removed_index, n_removed = np.zeros(0, np.int64), 0
    metric1 = (n_sub - n_sor_out) / (n_sub + n_removed)

    # Metric 3. Decisions (the paper: "variance of the surface normals in terms of the angle
    # between them" for each of the t neighbourhoods of k points): the neighbourhood is the
    # sample and its k - 1 nearest neighbours; the angles are those of every pair of its k
    # normals (k(k-1)/2 of them), unoriented and in radians (Eq. 5 then adds M1 and M2,
    # which are in [0, 1], to a value of the same order; in degrees M3 would be ~8x
    # larger and the paper's best score of 0.55 could not be reached).
    fps = farthest_point_sampling(subject, cfg.fps_samples, start_index=0)
    k = min(cfg.normal_neighbors, n_sub)
    _, nbh = tree.query(subject[fps], k=k, workers=cores.scipy_workers())
    nbh = np.asarray(nbh, dtype=np.int64).reshape(len(fps), k)
    flat = nbh.reshape(-1)
    if normals is not None:
        nrm = normals[subject_mask][flat]
        length = np.linalg.norm(nrm, axis=1, keepdims=True)
        bad = ~(length[:, 0] > 0) | ~np.all(np.isfinite(nrm), axis=1)
        nrm = nrm / np.where(length > 0, length, 1.0)
        if bad.any():  # a missing normal: estimate it rather than fail
            nrm[bad] = pca_normals(subject, flat[bad], cfg.normal_estimation_neighbors, tree)
    else:
        nrm = pca_normals(subject, flat, cfg.normal_estimation_neighbors, tree)
    nrm = nrm.reshape(len(fps), k, 3)
    metric3, var, mean = normal_variation(pairwise_normal_angles(nrm))

    # Eq. 5 subtracts Metric 3: more normal variation, a lower score.
    b1, b2, b3 = cfg.weights
    score = b1 * metric1 + b2 * metric2 - b3 * metric3
    return ScoreResult(metric1=float(metric1), metric2=float(metric2), metric3=float(metric3),
                       score=float(score), weights=(b1, b2, b3), n_points=len(points),
                       n_subject=n_sub, n_sor_outliers=float(n_sor_out),
                       n_removed_by_clustering=n_removed, sor_sampled=len(query) < n_sub,
                       sor_query=query, sor_inlier=inlier, sor_mean_distance=mean_d,
                       sor_threshold=threshold, removed_index=removed_index, alpha=shape,
                       concave_area=shape.area, convex_area=convex_area,
                       convex_vertices=convex_vertices, fps_index=fps, neighborhoods=nbh,
                       neighborhood_normals=nrm, angle_var=var, angle_mean=mean,
                       subject_points=subject, projected=proj, config=cfg,
                       normals_estimated=normals is None)
