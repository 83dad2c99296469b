"""Points within a margin of a convex polygon in the plane (the sweep's crop to the localize
hull, the placement's keep-out zone, the twin model's table ring)."""

from __future__ import annotations

import numpy as np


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
