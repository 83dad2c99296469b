"""2D alpha shapes (concave hulls) and convex hulls of projected point clouds.

The RUS paper's Metric 2 (§III-F-2, Eq. 3) divides the area of the 2D concave hull of the
projected cluster, computed "with alpha shapes", by the area of its 2D convex hull. Here the
alpha shape is the classic Delaunay filtration: triangulate the projected points and keep the
triangles whose circumradius is below a radius ``r`` (the "alpha" of the literature, stated
as a length here to avoid the 1/alpha ambiguity). Delaunay triangles never overlap, so the
area of the alpha shape is the sum of the kept triangles' areas: no polygon clipping, no
shapely.

A hole is seen when no point lies inside it: every Delaunay triangle that spans a hole has a
circumcircle free of points, so a hole whose inscribed circle is wider than ``r`` removes (at
least) its own area. The radius therefore sets the size of the smallest hole the metric sees,
and must sit above the largest empty circle of a hole-free sample of the same density:
``default_alpha_radius`` takes it as a multiple of the median nearest-neighbour spacing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from surfcli import cores
from surfcli.errors import InputError

DEFAULT_RADIUS_FACTOR = 4.0
"""Alpha radius / median nearest-neighbour spacing. A regular grid needs > 0.71 (its Delaunay
triangles have circumradius s/sqrt(2)); a Poisson (fully random) sample of density rho has
Delaunay triangles of circumradius r with P(R > r) ~ (1 + x + x^2/2) e^-x, x = pi rho r^2, and
its median NN spacing is 0.47/sqrt(rho): factor 3 leaves ~5% of such triangles out, factor 4
about 0.1%. Depth-camera clouds lie between the two; 4 keeps a hole-free cloud at Metric 2 ~ 1
and still sees holes wider than ~8 spacings (``docs/score.md``)."""


@dataclass
class AlphaShape:
    """The alpha shape of a 2D point set.

    Attributes
    ----------
    points : (n, 2) float64
        The points that were triangulated (after any subsampling).
    triangles : (m, 3) int64
        Delaunay triangles kept (circumradius < ``radius``), indices into ``points``.
    all_triangles : (M, 3) int64
        Every Delaunay triangle.
    kept : (M,) bool
        Which Delaunay triangles are kept.
    area : float
        Area of the alpha shape (m^2).
    radius : float
        The circumradius bound (m).
    spacing : float
        Median nearest-neighbour distance of ``points`` (m).
    """

    points: np.ndarray
    triangles: np.ndarray
    all_triangles: np.ndarray
    kept: np.ndarray
    area: float
    radius: float
    spacing: float
    _delaunay: object = None

    def contains(self, query: np.ndarray, nearest: int = 12) -> np.ndarray:
        """(k,) bool: which of the (k, 2) query points lie inside the alpha shape."""
        from scipy.spatial import cKDTree

        query = _check_2d(query, "query")
        inside = np.zeros(len(query), bool)
        if len(query) == 0 or len(self.triangles) == 0:
            return inside
        # Every point of a triangle lies within its circumradius (< radius) of one of its
        # vertices, so points farther than the radius from every vertex are outside. The rest
        # are tested against the kept triangles with the nearest centroids (barycentric
        # coordinates, vectorised). Kept triangles are small and rarely skinny, so the
        # triangle holding a point is among its `nearest` centroids; scipy's
        # Delaunay.find_simplex and matplotlib's trapezoid map are exact but 10-100x slower
        # here (seconds for a 300k composite).
        d, _ = cKDTree(self.points).query(query, k=1, distance_upper_bound=self.radius,
                                          workers=cores.scipy_workers())
        near = np.flatnonzero(np.isfinite(d))
        if len(near) == 0:
            return inside
        tri = self.points[self.triangles]  # (m, 3, 2)
        ctree = cKDTree(tri.mean(axis=1))
        hit = _in_nearest_triangles(tri, ctree, query[near], nearest)
        # The few misses of the nearest-centroid search (0.1% at 12) are caught by a wider
        # search for the points not found yet (none missed at 40 in the tests).
        retry = ~hit
        if retry.any() and nearest < len(tri):
            hit[retry] = _in_nearest_triangles(tri, ctree, query[near[retry]],
                                               max(40, 3 * nearest))
        inside[near] = hit
        return inside


def _in_nearest_triangles(tri: np.ndarray, ctree, q: np.ndarray, k: int) -> np.ndarray:
    """(n,) bool: whether each (n, 2) point lies in one of the ``k`` triangles of ``tri``
    ((m, 3, 2)) with the nearest centroids (barycentric test, vectorised)."""
    k = min(k, len(tri))
    _, cand = ctree.query(q, k=k, workers=cores.scipy_workers())
    cand = np.asarray(cand).reshape(len(q), k)
    a, b, c = tri[cand, 0], tri[cand, 1], tri[cand, 2]  # (n, k, 2)
    v0, v1, v2 = c - a, b - a, q[:, None, :] - a
    d00 = np.einsum("qki,qki->qk", v0, v0)
    d01 = np.einsum("qki,qki->qk", v0, v1)
    d11 = np.einsum("qki,qki->qk", v1, v1)
    d20 = np.einsum("qki,qki->qk", v2, v0)
    d21 = np.einsum("qki,qki->qk", v2, v1)
    den = d00 * d11 - d01 * d01
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (d11 * d20 - d01 * d21) / den
        v = (d00 * d21 - d01 * d20) / den
    eps = 1e-9
    return ((u >= -eps) & (v >= -eps) & (u + v <= 1 + eps) & (den > 0)).any(axis=1)


def _check_2d(points: np.ndarray, what: str = "points") -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(f"{what} must be (n, 2), got {points.shape}")
    return points


def check_not_degenerate(points2d: np.ndarray, what: str = "projection") -> None:
    """Refuse fewer than 3 points or points on (nearly) one line: no area to measure.

    Raises
    ------
    InputError
        With the ratio of the principal extents when the points are collinear.
    """
    points2d = _check_2d(points2d)
    if len(points2d) < 3:
        raise InputError(f"{what}: {len(points2d)} points span no area (at least 3 needed)")
    c = points2d - points2d.mean(axis=0)
    s = np.linalg.svd(c[:: max(1, len(c) // 100_000)], compute_uv=False)
    if s[0] == 0 or s[1] / s[0] < 1e-6:
        raise InputError(f"{what}: the points are collinear (degenerate 2D projection, "
                         f"extent ratio {s[1] / s[0] if s[0] else 0:.1e}); no area to measure",
                         hint="a cloud seen edge-on, or a single scan line")


def project_2d(points: np.ndarray, method: str = "z") -> tuple[np.ndarray, np.ndarray | None]:
    """Project (n, 3) points to (n, 2); also the projection's basis, so that other points can
    be projected the same way (``apply_projection``).

    ``"z"`` drops z: the top view in the base frame (z up), as the RUS paper flattens its
    cluster "along the z axis" (§III-D) and shows its concavity from the top (Fig. 6); the
    basis is None. ``"pca"`` projects onto the best-fit plane (the two largest principal
    axes, from at most ~100k of the points), for a surface that is not seen from above (a
    wound on a flank); the basis is (3, 3): the centroid, then the two axes.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (n, 3), got {points.shape}")
    if method == "z":
        return points[:, :2].copy(), None
    if method != "pca":
        raise ValueError(f"unknown projection {method!r} (valid: z, pca)")
    c = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points[:: max(1, len(points) // 100_000)] - c,
                             full_matrices=False)
    basis = np.vstack([c, vt[:2]])
    return apply_projection(points, basis), basis


def apply_projection(points: np.ndarray, basis: np.ndarray | None) -> np.ndarray:
    """(n, 2): ``points`` projected with a basis from ``project_2d`` (None: drop z)."""
    if basis is None:
        return points[:, :2].copy()
    return (points - basis[0]) @ basis[1:].T


def grid_subsample_2d(points2d: np.ndarray, cell: float) -> np.ndarray:
    """Indices of one point (the first) per square cell of side ``cell``; sorted."""
    points2d = _check_2d(points2d)
    if cell <= 0 or len(points2d) == 0:
        return np.arange(len(points2d))
    q = np.floor((points2d - points2d.min(axis=0)) / cell).astype(np.int64)
    key = q[:, 0] * (int(q[:, 1].max()) + 1) + q[:, 1]
    _, first = np.unique(key, return_index=True)
    return np.sort(first)


def median_spacing(points2d: np.ndarray, max_samples: int = 20_000, seed: int = 0) -> float:
    """Median distance from a point to its nearest other point (m), over at most
    ``max_samples`` seeded query points. Exact duplicates are ignored."""
    from scipy.spatial import cKDTree

    points2d = _check_2d(points2d)
    tree = cKDTree(points2d)
    if len(points2d) > max_samples:
        q = points2d[np.random.default_rng(seed).choice(len(points2d), max_samples,
                                                        replace=False)]
    else:
        q = points2d
    d, _ = tree.query(q, k=2, workers=cores.scipy_workers())
    d = d[:, 1]
    d = d[d > 0]
    return float(np.median(d)) if d.size else 0.0


def default_alpha_radius(spacing: float, factor: float = DEFAULT_RADIUS_FACTOR) -> float:
    """The alpha radius from the data's spacing: ``factor * spacing`` (see
    ``DEFAULT_RADIUS_FACTOR``)."""
    return factor * spacing


def circumradii(points2d: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Circumradius and area of each (m, 3) triangle of (n, 2) points; a degenerate
    triangle has radius ``inf``."""
    a, b, c = (points2d[triangles[:, i]] for i in range(3))
    la = np.hypot(*(b - c).T)
    lb = np.hypot(*(c - a).T)
    lc = np.hypot(*(a - b).T)
    area = 0.5 * np.abs((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1])
                        - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(area > 0, la * lb * lc / (4.0 * area), np.inf)
    return r, area


def alpha_shape(points2d: np.ndarray, radius: float | None = None,
                radius_factor: float = DEFAULT_RADIUS_FACTOR, seed: int = 0) -> AlphaShape:
    """The alpha shape of (n, 2) points: Delaunay triangles with circumradius < ``radius``.

    Parameters
    ----------
    points2d : (n, 2) float
    radius : float, optional
        Circumradius bound (m). Default: ``radius_factor`` times the median nearest-neighbour
        spacing.
    radius_factor : float
    seed : int
        Seed of the spacing estimate's subsample.

    Raises
    ------
    InputError
        Fewer than 3 points, or collinear points.
    """
    from scipy.spatial import Delaunay, QhullError

    points2d = _check_2d(points2d)
    check_not_degenerate(points2d)
    spacing = median_spacing(points2d, seed=seed)
    if radius is None:
        radius = default_alpha_radius(spacing, radius_factor)
    if not radius > 0:
        raise InputError(f"alpha radius must be > 0, got {radius}")
    try:
        tri = Delaunay(points2d)
    except QhullError as exc:
        raise InputError(f"projection: Delaunay triangulation failed (degenerate points: "
                         f"{str(exc).splitlines()[0]})") from None
    simplices = tri.simplices.astype(np.int64)
    r, area = circumradii(points2d, simplices)
    kept = r < radius
    return AlphaShape(points=points2d, triangles=simplices[kept], all_triangles=simplices,
                      kept=kept, area=float(area[kept].sum()), radius=float(radius),
                      spacing=spacing, _delaunay=tri)


def convex_hull(points2d: np.ndarray) -> tuple[float, np.ndarray]:
    """Area (m^2) of the 2D convex hull and its (h, 2) vertices in counter-clockwise order.

    Raises
    ------
    InputError
        Fewer than 3 points, or collinear points.
    """
    from scipy.spatial import ConvexHull, QhullError

    points2d = _check_2d(points2d)
    check_not_degenerate(points2d)
    try:
        hull = ConvexHull(points2d)
    except QhullError as exc:
        raise InputError(f"projection: convex hull failed (degenerate points: "
                         f"{str(exc).splitlines()[0]})") from None
    return float(hull.volume), points2d[hull.vertices]  # in 2D, .volume is the area
