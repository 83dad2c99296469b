"""The wound's frame and the plan view: the recording as a height field along the skin normal.

Clinicians measure a wound looking straight at it: length and width on the skin, depth
perpendicular to it. ``PlanFrame`` is that view: origin and normal ``n`` of the periwound
skin's best-fit plane (``n`` out of the body), in-plane axes ``e1``, ``e2``. ``PlanGrid`` is
the recording seen along ``-n``: for each ``px`` pixel of the plane, the height ``h`` (along
``n``) of the topmost recorded point, its tissue class, and whether anything was seen there.
Points below a pixel's top (the floor of an undermined pocket seen by an oblique view under
the skin edge) are what the plan view cannot see; ``wound.py`` counts them as undermining.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class PlanFrame:
    """An orthonormal frame: ``origin`` (3,), in-plane ``e1``, ``e2`` (3,), normal ``n`` (3,)."""

    origin: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    n: np.ndarray

    @classmethod
    def fit(cls, plane_points: np.ndarray, below: np.ndarray,
            axis: np.ndarray | None = None) -> "PlanFrame":
        """Best-fit plane (least squares, SVD) of ``plane_points`` (k, 3), its normal turned
        away from ``below`` (m, 3; the wound bed lies below the skin); ``e1`` along ``axis``
        projected on the plane when given, else along the plane's direction of largest
        spread of ``below``."""
        c = plane_points.mean(axis=0)
        _, _, vt = np.linalg.svd(plane_points - c, full_matrices=False)
        n = vt[2]
        if np.mean((below - c) @ n) > 0:
            n = -n
        if axis is not None:
            a = np.asarray(axis, float)
            a = a - (a @ n) * n
            if np.linalg.norm(a) < 1e-6:
                raise ValueError("the body axis is perpendicular to the skin")
        else:
            b = below - below.mean(axis=0)
            b = b - np.outer(b @ n, n)
            _, _, vb = np.linalg.svd(b, full_matrices=False)
            a = vb[0]
        e1 = a / np.linalg.norm(a)
        e2 = np.cross(n, e1)
        return cls(c, e1, e2, n)

    def to_uvh(self, points: np.ndarray) -> np.ndarray:
        """(k, 3) points -> (k, 3) plan coordinates (u, v, h), metres."""
        d = np.asarray(points, float) - self.origin
        return np.column_stack((d @ self.e1, d @ self.e2, d @ self.n))

    def to_xyz(self, uvh: np.ndarray) -> np.ndarray:
        uvh = np.asarray(uvh, float)
        return (self.origin + np.outer(uvh[:, 0], self.e1) + np.outer(uvh[:, 1], self.e2)
                + np.outer(uvh[:, 2], self.n))

    def to_dict(self) -> dict:
        return {"origin": self.origin, "e1": self.e1, "e2": self.e2, "normal": self.n}


@dataclass
class PlanGrid:
    """The plan view on a ``px`` grid; arrays are indexed ``[iu, iv]``.

    Attributes
    ----------
    u0, v0 : float
        Plan coordinates of pixel (0, 0)'s corner; pixel centres at ``u0 + (i + 0.5) px``.
    px : float
        Pixel size, metres.
    top : (nu, nv) float
        Height of the topmost point (filled from the nearest pixel within ``fill``), NaN
        where nothing was seen.
    cls : (nu, nv) int8
        Tissue class (or wound flag) of that point, -1 where nothing was seen.
    seen : (nu, nv) bool
    values : (nu, nv, m) float or None
        Per-point values (colours) of the top point, NaN where nothing was seen.
    """

    u0: float
    v0: float
    px: float
    top: np.ndarray
    cls: np.ndarray
    seen: np.ndarray
    values: np.ndarray | None = None
    top_index: np.ndarray | None = None
    """(nu, nv) int: index (into the points given) of each pixel's own top point, -1 where
    no point falls in the pixel (before filling)."""

    @property
    def shape(self) -> tuple[int, int]:
        return self.top.shape

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Pixel-centre coordinates (nu,), (nv,)."""
        nu, nv = self.shape
        return self.u0 + (np.arange(nu) + 0.5) * self.px, self.v0 + (np.arange(nv) + 0.5) * self.px

    def pixel_of(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(iu, iv, inside) of plan points (k, 2)."""
        iu = np.floor((uv[:, 0] - self.u0) / self.px).astype(np.int64)
        iv = np.floor((uv[:, 1] - self.v0) / self.px).astype(np.int64)
        nu, nv = self.shape
        inside = (iu >= 0) & (iu < nu) & (iv >= 0) & (iv < nv)
        return np.clip(iu, 0, nu - 1), np.clip(iv, 0, nv - 1), inside

    def uv_of(self, mask: np.ndarray) -> np.ndarray:
        """Plan coordinates (k, 2) of the centres of the pixels in ``mask``."""
        iu, iv = np.nonzero(mask)
        return np.column_stack((self.u0 + (iu + 0.5) * self.px, self.v0 + (iv + 0.5) * self.px))


def plan_grid(uvh: np.ndarray, cls: np.ndarray, px: float, lo: np.ndarray, hi: np.ndarray,
              fill: float, values: np.ndarray | None = None) -> PlanGrid:
    """The topmost point per pixel of the box ``lo``..``hi`` (2,) in the plane.

    Parameters
    ----------
    uvh : (k, 3) float
        Plan coordinates of the points.
    cls : (k,) int
        Class of each point (0 = skin).
    px : float
        Pixel size, metres.
    fill : float
        Pixels with no point take the nearest pixel's value when it lies within ``fill``
        (metres; a cloud sampled more coarsely than ``px``); farther ones are unseen.
    values : (k, m) float, optional
        Per-point values carried to the grid with the top point (``PlanGrid.values``).
    """
    from scipy import ndimage

    nu = max(1, int(np.ceil((hi[0] - lo[0]) / px)))
    nv = max(1, int(np.ceil((hi[1] - lo[1]) / px)))
    iu = np.floor((uvh[:, 0] - lo[0]) / px).astype(np.int64)
    iv = np.floor((uvh[:, 1] - lo[1]) / px).astype(np.int64)
    ok = (iu >= 0) & (iu < nu) & (iv >= 0) & (iv < nv)
    flat = iu[ok] * nv + iv[ok]
    h = uvh[ok, 2]
    c = np.asarray(cls)[ok]
    order = np.lexsort((h, flat))          # by pixel, then height: the last of a pixel is its top
    src = np.flatnonzero(ok)[order]
    flat, h, c = flat[order], h[order], c[order]
    last = np.r_[flat[1:] != flat[:-1], True] if len(flat) else np.zeros(0, bool)
    top = np.full(nu * nv, np.nan)
    top_c = np.full(nu * nv, -1, np.int8)
    top[flat[last]] = h[last]
    top_c[flat[last]] = c[last]
    vals = None
    if values is not None:
        values = np.asarray(values, float).reshape(len(uvh), -1)
        vals = np.full((nu * nv, values.shape[1]), np.nan)
        vals[flat[last]] = values[src[last]]
        vals = vals.reshape(nu, nv, -1)
    top_i = np.full(nu * nv, -1, np.int64)
    top_i[flat[last]] = src[last]
    top_i = top_i.reshape(nu, nv)
    top, top_c = top.reshape(nu, nv), top_c.reshape(nu, nv)
    hit = np.isfinite(top)
    if not hit.any():
        return PlanGrid(float(lo[0]), float(lo[1]), px, top, top_c, hit, vals, top_i)
    dist, (ju, jv) = ndimage.distance_transform_edt(~hit, return_indices=True)
    seen = dist * px <= fill
    top = np.where(seen, top[ju, jv], np.nan)
    top_c = np.where(seen, top_c[ju, jv], -1).astype(np.int8)
    if vals is not None:
        vals = np.where(seen[..., None], vals[ju, jv], np.nan)
    return PlanGrid(float(lo[0]), float(lo[1]), px, top, top_c, seen, vals, top_i)


def fill_nearest(values: np.ndarray, known: np.ndarray) -> np.ndarray:
    """``values`` with every pixel outside ``known`` set to the nearest known pixel's value."""
    from scipy import ndimage

    if known.all() or not known.any():
        return values.copy()
    _, (ju, jv) = ndimage.distance_transform_edt(~known, return_indices=True)
    return values[ju, jv]
