"""Convex polygons in the plane: the hull of a flattened cluster (Andrew's monotone chain,
compiled: the localize path imports no scipy), and points within a margin of a hull (the
sweep's crop to the localize hull, the placement's keep-out zone, the twin model's table
ring)."""

from __future__ import annotations

import numpy as np

from surfcli.geometry.jit import njit


def convex_hull_xy(xy: np.ndarray) -> np.ndarray:
    """(k,) indices into ``xy`` (n, 2) of its convex hull's vertices, counter-clockwise,
    starting at the smallest (x, y) in lexicographic order. Points on an edge are not
    vertices, and of coincident points the first in that order is; so the vertex set is
    Qhull's (``scipy.spatial.ConvexHull``) for points in general position. Fewer than 3
    indices: the points are collinear (or fewer than 3)."""
    xy = np.ascontiguousarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"xy must be (n, 2), got {xy.shape}")
    if len(xy) < 3:
        return np.arange(len(xy), dtype=np.int64)
    order = np.lexsort((xy[:, 1], xy[:, 0])).astype(np.int64)
    return _monotone_chain(xy, order)


@njit(cache=True, nogil=True, aot="i8[::1](f8[:, ::1], i8[::1])")
def _monotone_chain(xy, order):
    # the lower chain left to right, then the upper one right to left; a point that does
    # not turn left of the last two kept (cross product <= 0) removes the last one
    n = order.shape[0]
    out = np.empty(2 * n, np.int64)
    k = 0
    n_lower = 0
    for jj in range(2 * n - 1):
        i = order[jj] if jj < n else order[2 * n - 2 - jj]
        lowest = 2 if jj < n else n_lower + 1
        while k >= lowest:
            a, b = out[k - 2], out[k - 1]
            cr = ((xy[b, 0] - xy[a, 0]) * (xy[i, 1] - xy[a, 1])
                  - (xy[b, 1] - xy[a, 1]) * (xy[i, 0] - xy[a, 0]))
            if cr > 0.0:
                break
            k -= 1
        out[k] = i
        k += 1
        if jj == n - 1:
            n_lower = k
    return out[:max(k - 1, 1)].copy()


def in_hull_xy(xy: np.ndarray, hull: np.ndarray, margin_m: float) -> np.ndarray:
    """Points whose (x, y) are within ``margin_m`` of the convex, counter-clockwise ``hull``
    (each edge's half-plane pushed out by the margin: a superset of the exact dilation, by at
    most the corners)."""
    hull = np.asarray(hull, float)
    lo, hi = hull.min(0) - margin_m, hull.max(0) + margin_m
    # per column: a row-wise all() over 2 columns costs several times more
    inside = (xy[:, 0] >= lo[0]) & (xy[:, 0] <= hi[0]) & (xy[:, 1] >= lo[1]) & \
        (xy[:, 1] <= hi[1])
    idx = np.flatnonzero(inside)
    if len(hull) < 3 or len(idx) == 0:
        return inside
    e = np.roll(hull, -1, axis=0) - hull
    ok = np.linalg.norm(e, axis=1) > 1e-12
    hull, e = hull[ok], e[ok]
    nrm = np.stack([e[:, 1], -e[:, 0]], 1) / np.linalg.norm(e, axis=1, keepdims=True)  # outward
    # one edge at a time on 1-D arrays: no (n, k, 2) temporary; the same products and sum,
    # (x - hx) nx + (y - hy) ny, as the einsum over the pair, bit for bit
    x, y = xy[idx, 0], xy[idx, 1]
    keep = np.ones(len(idx), bool)
    for k in range(len(hull)):
        d = (x - hull[k, 0]) * nrm[k, 0]
        d += (y - hull[k, 1]) * nrm[k, 1]
        keep &= d <= margin_m
    inside[idx] = keep
    return inside
