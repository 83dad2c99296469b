"""The wound's rim (its boundary on the skin) as a closed polyline.

From a plan-view mask (colour or a per-point wound flag) the rim is the 0.5 iso-line of the
mask blurred by one pixel (sub-pixel, not a staircase: a staircase's length overstates a
curve's by up to 4/pi), resampled evenly and smoothed along its length with a Gaussian of
``smoothing`` metres (the colour boundary of a recording is rough at the point spacing),
compensated for the shrinkage a Gaussian causes. A user's polyline (``read_rim``) is taken
as given.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from surfcli.errors import InputError

RIM_KIND = "measure-rim"


def closed_length(poly: np.ndarray) -> float:
    """Length of the closed polyline (k, d) (the last point joins the first)."""
    return float(np.linalg.norm(np.roll(poly, -1, axis=0) - poly, axis=1).sum())


def polygon_area(uv: np.ndarray) -> float:
    """Area enclosed by the closed plane polygon (k, 2) (shoelace)."""
    x, y = uv[:, 0], uv[:, 1]
    return float(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def resample_closed(poly: np.ndarray, step: float) -> np.ndarray:
    """The closed polyline (k, d) resampled at even arc-length ``step`` (at least 16 points)."""
    seg = np.linalg.norm(np.roll(poly, -1, axis=0) - poly, axis=1)
    s = np.r_[0.0, np.cumsum(seg)]
    total = s[-1]
    if not total > 0:
        raise ValueError("degenerate polyline (zero length)")
    m = max(16, int(round(total / step)))
    t = np.arange(m) * total / m
    ext = np.vstack((poly, poly[:1]))
    return np.column_stack([np.interp(t, s, ext[:, j]) for j in range(poly.shape[1])])


def smooth_closed(poly: np.ndarray, sigma_pts: float) -> np.ndarray:
    """Gaussian smoothing along a closed, evenly sampled polyline (sigma in samples), with
    its shrinkage compensated: ``2 G(x) - G(G(x))`` (a plain Gaussian pulls a curve of
    radius R in by sigma^2 / 2R; the compensated filter's pull is of order sigma^4)."""
    from scipy.ndimage import gaussian_filter1d

    if sigma_pts <= 0:
        return poly.copy()
    g1 = gaussian_filter1d(poly, sigma_pts, axis=0, mode="wrap")
    return 2 * g1 - gaussian_filter1d(g1, sigma_pts, axis=0, mode="wrap")


def mask_contour(mask: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The longest closed 0.5 iso-line (k, 2) of ``mask`` (nu, nv) blurred by one pixel, in
    the plan coordinates whose pixel centres are ``u`` (nu,), ``v`` (nv,)."""
    import contourpy
    from scipy.ndimage import gaussian_filter

    z = np.zeros((mask.shape[0] + 2, mask.shape[1] + 2))
    z[1:-1, 1:-1] = mask                 # a zero border: every line closes
    z = gaussian_filter(z, 1.0)
    px = u[1] - u[0] if len(u) > 1 else 1.0
    uu = np.r_[u[0] - px, u, u[-1] + px]
    vv = np.r_[v[0] - px, v, v[-1] + px]
    lines = contourpy.contour_generator(x=uu, y=vv, z=z.T).lines(0.5)
    lines = [ln for ln in lines if len(ln) >= 4]
    if not lines:
        return np.zeros((0, 2))
    best = max(lines, key=lambda ln: closed_length(ln))
    if np.allclose(best[0], best[-1]):
        best = best[:-1]
    return np.asarray(best, float)


def rasterize(uv: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(nu, nv) bool: pixel centres inside the closed polygon ``uv`` (k, 2)."""
    from matplotlib.path import Path as MplPath

    U, V = np.meshgrid(u, v, indexing="ij")
    inside = MplPath(uv).contains_points(np.column_stack((U.ravel(), V.ravel())))
    return inside.reshape(U.shape)


def read_rim(path: str | Path, units: str = "m") -> np.ndarray:
    """A user's rim: a closed 3D polyline (k, 3) in metres.

    Accepted: this stage's own ``measure/rim.json`` (surfcli/measure-rim@1), a JSON object
    ``{"points": [[x, y, z], ...]}`` or a bare JSON list of points, or a text file of one
    ``x y z`` (or ``x,y,z``) per line. The polyline must close: its last point within three
    median segment lengths of its first (a repeated first point is dropped).

    Raises
    ------
    InputError
        Unreadable, not (k, 3) numbers, fewer than 8 points, non-finite, or not closed.
    """
    import json

    from surfcli.runs.clouds import UNITS

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such rim file")
    if units not in UNITS:
        raise InputError(f"unknown units {units!r}", hint="valid: " + ", ".join(UNITS))
    text = path.read_text(errors="replace")
    try:
        if path.suffix.lower() == ".json":
            doc = json.loads(text)
            if isinstance(doc, dict):
                if "schema" in doc and doc["schema"] != f"surfcli/{RIM_KIND}@1":
                    raise InputError(f"{path}: expected schema 'surfcli/{RIM_KIND}@1', "
                                     f"found {doc['schema']!r}")
                if "points" not in doc:
                    raise InputError(f"{path}: a rim JSON object needs 'points'")
                doc = doc["points"]
            pts = np.asarray(doc, dtype=float)
        else:
            rows = [ln.replace(",", " ").split() for ln in text.splitlines()
                    if ln.strip() and not ln.lstrip().startswith("#")]
            pts = np.asarray(rows, dtype=float)
    except InputError:
        raise
    except (ValueError, TypeError) as exc:
        raise InputError(f"{path}: not a polyline of x y z numbers ({exc})") from None
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"{path}: rim points must be (k, 3), got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise InputError(f"{path}: rim has non-finite coordinates")
    pts = pts * UNITS[units]
    if len(pts) >= 2 and np.linalg.norm(pts[-1] - pts[0]) < 1e-9:
        pts = pts[:-1]
    if len(pts) < 8:
        raise InputError(f"{path}: a rim needs at least 8 points, got {len(pts)}")
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    gap = float(np.linalg.norm(pts[-1] - pts[0]))
    med = float(np.median(seg))
    if not med > 0:
        raise InputError(f"{path}: rim points coincide")
    if gap > 3 * med:
        raise InputError(f"{path}: the rim polyline is not closed: its ends are {gap * 1000:.1f} "
                         f"mm apart (segments {med * 1000:.1f} mm)",
                         hint="end it where it starts")
    return pts


def refine_half_way(rim_uv: np.ndarray, feature: np.ndarray, u0: float, v0: float, px: float,
                    plateau: tuple[float, float] = (3.5e-3, 6e-3), max_shift: float = 3e-3,
                    smooth: float = 3e-3, min_contrast: float = 5.0) -> np.ndarray:
    """Move each sample of the closed plan-view rim ``rim_uv`` (k, 2; evenly sampled) along
    its normal to where ``feature`` (nu, nv; e.g. colour difference from the skin) crosses
    half-way between its median inside (``plateau`` metres in from the rim) and outside.

    This is the rim's edge located at half contrast: the recorded colour boundary is blurred
    (the sensor's colour, voxel fusion of views), and a fixed class threshold would place it
    where the threshold sits between the two colours, not where the tissue changes. Shifts
    are limited to ``max_shift``, smoothed along the rim by a Gaussian of ``smooth`` metres,
    and zero where inside and outside differ by less than ``min_contrast``.
    """
    from scipy.ndimage import gaussian_filter1d, map_coordinates

    k = len(rim_uv)
    tang = np.roll(rim_uv, -1, axis=0) - np.roll(rim_uv, 1, axis=0)
    tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-12)
    x, y = rim_uv[:, 0], rim_uv[:, 1]
    ccw = (np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) > 0
    nrm = np.column_stack((tang[:, 1], -tang[:, 0])) * (1 if ccw else -1)   # outward
    step = 0.25 * px
    t = np.arange(-plateau[1], plateau[1] + step / 2, step)
    pts = rim_uv[:, None, :] + t[None, :, None] * nrm[:, None, :]
    ci = (pts[..., 0] - u0) / px - 0.5
    cj = (pts[..., 1] - v0) / px - 0.5
    F = map_coordinates(feature, [ci.ravel(), cj.ravel()], order=1, mode="nearest").reshape(k, -1)
    ins = (t <= -plateau[0])
    outs = (t >= plateau[0])
    f_in = np.median(F[:, ins], axis=1)
    f_out = np.median(F[:, outs], axis=1)
    mid = 0.5 * (f_in + f_out)
    s = F - mid[:, None]
    change = (s[:, :-1] > 0) & (s[:, 1:] <= 0)   # inside above half-way, outside below
    frac = s[:, :-1] / np.where(change, s[:, :-1] - s[:, 1:], 1.0)
    tc = t[:-1][None, :] + frac * step
    cand = np.where(change & (np.abs(tc) <= max_shift), np.abs(tc), np.inf)
    j = np.argmin(cand, axis=1)
    shift = tc[np.arange(k), j]
    ok = np.isfinite(cand[np.arange(k), j]) & (f_in - f_out >= min_contrast)
    shift = np.where(ok, shift, 0.0)
    ds = float(np.mean(np.linalg.norm(np.roll(rim_uv, -1, axis=0) - rim_uv, axis=1)))
    shift = gaussian_filter1d(shift, smooth / max(ds, 1e-12), mode="wrap")
    return rim_uv + shift[:, None] * nrm
