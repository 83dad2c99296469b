"""Start and end points of the RGB-D sweep (RUS paper §III-D, Fig. 4).

"We flatten the selected cluster point cloud along the z axis and find the 2D convex hull
for the flattened point cloud. A covariance matrix is computed for the flattened point cloud
[...]. The largest eigen vector corresponds to the direction of the PA. We extend the PA
vector in both directions from the centroid of the flattened point cloud. The intersection
points of the PA with the edges of the 2D convex hull are found."

Conventions where the paper is silent (``docs/localize.md``): the axis is a unit vector
with a non-negative x component (positive y when x is 0), the start point is the intersection
behind the centroid and the end point the one ahead of it along the axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class SweepEndpoints:
    """The principal axis of a flattened cluster and its two hull intersections (2D).

    Attributes
    ----------
    hull : (k, 2) float64
        Convex hull vertices, counter-clockwise.
    centroid : (2,) float64
        Mean of the flattened points.
    axis : (2,) float64
        Unit principal axis (largest eigenvector of the 2x2 covariance).
    start, end : (2,) float64
        Intersections of the line centroid + t·axis with the hull, t < 0 and t > 0.
    eigenvalues : (2,) float64
        Covariance eigenvalues, largest first (m²).
    """

    hull: np.ndarray
    centroid: np.ndarray
    axis: np.ndarray
    start: np.ndarray
    end: np.ndarray
    eigenvalues: np.ndarray

    @property
    def length(self) -> float:
        """Distance from start to end (m)."""
        return float(np.linalg.norm(self.end - self.start))


def convex_hull_2d(xy: np.ndarray) -> np.ndarray:
    """(k, 2) counter-clockwise convex hull of (n, 2) points
    (:func:`surfcli.geometry.hull.convex_hull_xy`: Qhull's vertices for points in general
    position, starting at the smallest (x, y)).

    Raises
    ------
    ValueError
        Fewer than 3 points, or all points on a line.
    """
    from surfcli.geometry.hull import convex_hull_xy

    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"xy must be (n, 2), got {xy.shape}")
    if len(xy) < 3:
        raise ValueError(f"a 2D hull needs at least 3 points, got {len(xy)}")
    if not np.isfinite(xy).all():
        raise ValueError("xy must be finite")
    v = convex_hull_xy(xy)
    if len(v) < 3:
        raise ValueError("the flattened points are collinear: no 2D hull")
    return xy[v]


def principal_axis_2d(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centroid (2,), unit axis (2,), eigenvalues (2,) largest first) of (n, 2) points,
    with the sign convention of the module docstring."""
    c = xy.mean(axis=0)
    cov = np.cov((xy - c).T, bias=True)
    w, v = np.linalg.eigh(cov)
    u = v[:, 1]
    if u[0] < -1e-12 or (abs(u[0]) <= 1e-12 and u[1] < 0):
        u = -u
    return c, u / np.linalg.norm(u), w[::-1]


def line_hull_intersections(hull: np.ndarray, point: np.ndarray,
                            direction: np.ndarray) -> tuple[float, float]:
    """Parameters (t_min <= 0 <= t_max) where ``point + t·direction`` crosses the boundary
    of the convex polygon ``hull`` (k, 2); ``point`` must lie inside it."""
    p0 = hull
    e = np.roll(hull, -1, axis=0) - hull
    # point + t d = p0 + s e  ->  solve with 2D cross products
    def cross(a, b):
        return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]

    denom = cross(direction, e)
    w = p0 - point
    ok = np.abs(denom) > 1e-15
    t = np.full(len(hull), np.nan)
    s = np.full(len(hull), np.nan)
    t[ok] = cross(w[ok], e[ok]) / denom[ok]
    s[ok] = cross(w[ok], direction) / denom[ok]
    hit = ok & (s >= -1e-9) & (s <= 1 + 1e-9)
    if not hit.any():
        raise ValueError("the line does not cross the hull")
    return float(np.min(t[hit])), float(np.max(t[hit]))


def sweep_endpoints(xy: np.ndarray) -> SweepEndpoints:
    """§III-D on flattened points ``xy`` (n, 2): hull, principal axis through the centroid
    and its two intersections with the hull.

    Raises
    ------
    ValueError
        Fewer than 3 points or collinear points (no hull).
    """
    xy = np.asarray(xy, dtype=np.float64)
    hull = convex_hull_2d(xy)
    c, u, w = principal_axis_2d(xy)
    t0, t1 = line_hull_intersections(hull, c, u)
    return SweepEndpoints(hull, c, u, c + t0 * u, c + t1 * u, w)
