"""Mixed (flying) pixels at depth discontinuities of a depth image.

At a depth discontinuity a pixel's footprint straddles the near and the far surface and the
sensor may return a depth in between: a point floating in the gap, on no surface. Such a
pixel cannot be told from its neighbours by its own value; what marks it is the step to a
neighbour that no measurable surface can produce.

The bound: two neighbouring pixel rays ``delta = step_px / f_px`` apart (step 1 for side
neighbours, sqrt 2 for diagonal ones) meet a plane at incidence ``theta`` at ranges whose
ratio is ``cos(theta) / cos(theta + delta)``. The sensor returns nothing beyond its largest
incidence ``theta_max`` (its grazing dropout reaches 100 % there), so on any surface it
measures two neighbours differ by at most

    ``z (cos(theta_max) / cos(theta_max + delta) - 1) + k sqrt(2) sigma_z(z)``

(``sigma_z``: the sensor's depth noise at ``z``; ``k`` sigmas of the difference of two
noisy pixels). A larger step is a discontinuity, and either pixel of the pair may be the
mixed one. Which one is told by continuation: a true pixel by the gap continues the surface
on its own side (the linear extrapolation of the two pixels behind it along some image
direction meets its depth within the noise), a mixed pixel continues neither side. Pixels
at a discontinuity that continue no surface are dropped; surfaces measured at up to
``theta_max`` keep every pixel, and so do the true pixels on both sides of a gap whose
neighbours behind them are measured.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

_OFFSETS = ((0, 1, 1.0), (1, 0, 1.0), (1, 1, math.sqrt(2.0)), (1, -1, math.sqrt(2.0)))


def step_bound_rel(f_px: float, max_incidence_deg: float, step_px: float = 1.0) -> float:
    """Largest relative depth step between pixels ``step_px`` apart on a plane seen at up
    to ``max_incidence_deg`` (noise-free): ``cos(t) / cos(t + step_px / f_px) - 1``."""
    if not f_px > 0:
        raise ValueError(f"f_px must be > 0, got {f_px}")
    if not 0.0 <= max_incidence_deg < 90.0:
        raise ValueError(f"max_incidence_deg must be in [0, 90), got {max_incidence_deg}")
    t = math.radians(float(max_incidence_deg))
    d = float(step_px) / float(f_px)
    if t + d >= math.pi / 2:
        return math.inf
    return math.cos(t) / math.cos(t + d) - 1.0


def _shift(a: np.ndarray, dv: int, du: int, fill) -> np.ndarray:
    """``out[v, u] = a[v + dv, u + du]`` (``fill`` outside the image)."""
    h, w = a.shape
    out = np.full_like(a, fill)
    out[max(0, -dv):h - max(0, dv), max(0, -du):w - max(0, du)] = \
        a[max(0, dv):h - max(0, -dv), max(0, du):w - max(0, -du)]
    return out


def jump_edge_mask(depth_m: np.ndarray, f_px: float, max_incidence_deg: float,
                   depth_rms: Callable[[np.ndarray], np.ndarray] | None = None,
                   k_sigma: float = 4.0, k_extrapolate: float = 3.0) -> np.ndarray:
    """(h, w) bool: the mixed pixels of a depth image, to be dropped (module docstring).

    A pair of valid 8-neighbours whose depths differ by more than any surface within
    ``max_incidence_deg`` allows (plus ``k_sigma`` sigmas of noise) is a jump. A pixel of a
    jump pair is kept only if it continues a surface: along one of the 8 directions the
    two pixels behind it are valid, without a jump between them or to it, and its depth is
    within ``k_extrapolate`` sigmas of their linear extrapolation (``2 z_1 - z_2``, whose
    noise is ``sqrt(6) sigma``). A mixed pixel, between the near and the far side, continues
    neither; a true pixel next to the gap continues its own side.

    Parameters
    ----------
    depth_m : (h, w) float
        Depth along the optical axis, 0 = no measurement.
    f_px : float
        Focal length, pixels (square pixels).
    max_incidence_deg : float
        The sensor's largest measurable incidence (no depth beyond it).
    depth_rms : callable, optional
        ``sigma_z`` (m) of an array of depths (m); None: noise-free bounds.
    k_sigma, k_extrapolate : float
        Sigmas of noise added to the jump bound and allowed off the extrapolation.
    """
    D = np.asarray(depth_m, dtype=np.float64)
    if D.ndim != 2:
        raise ValueError(f"depth_m must be (h, w), got {D.shape}")
    if not (k_sigma >= 0 and k_extrapolate >= 0):
        raise ValueError(f"k_sigma and k_extrapolate must be >= 0, got {k_sigma}, "
                         f"{k_extrapolate}")
    ok = np.isfinite(D) & (D > 0)
    D = np.where(ok, D, 0.0)
    sig = np.asarray(depth_rms(D), float) if depth_rms is not None else np.zeros_like(D)
    at_jump = np.zeros(D.shape, bool)
    supported = np.zeros(D.shape, bool)
    for dv, du, step in _OFFSETS:
        rel = step_bound_rel(f_px, max_incidence_deg, step)

        def jump(a, b, ok_a, ok_b, s):
            return ok_a & ok_b & (np.abs(a - b) > np.minimum(a, b) * rel
                                  + k_sigma * math.sqrt(2.0) * s)

        for sgn in (1, -1):
            # the neighbour across (p + d) and the two behind (p - d, p - 2d)
            Za, oka = _shift(D, sgn * dv, sgn * du, 0.0), _shift(ok, sgn * dv, sgn * du, False)
            Z1, ok1 = _shift(D, -sgn * dv, -sgn * du, 0.0), _shift(ok, -sgn * dv, -sgn * du,
                                                                    False)
            Z2, ok2 = _shift(D, -2 * sgn * dv, -2 * sgn * du, 0.0), \
                _shift(ok, -2 * sgn * dv, -2 * sgn * du, False)
            across = jump(D, Za, ok, oka, sig)
            behind = ok1 & ok2 & ~jump(D, Z1, ok, ok1, sig) & ~jump(Z1, Z2, ok1, ok2, sig)
            cont = behind & (np.abs(D - (2.0 * Z1 - Z2)) <= k_extrapolate * math.sqrt(6.0)
                             * sig)
            at_jump |= across
            supported |= cont
    return at_jump & ~supported


def sensor_jump_mask(depth_m: np.ndarray, f_px: float, sensor) -> np.ndarray:
    """``jump_edge_mask`` with a sensor model's own figures: its largest measurable
    incidence (``grazing_max_deg``: the grazing dropout reaches 100 % there) and depth noise
    (``expected_depth_rms``, at the reference albedo), ``k_sigma`` 4 (3.2 sigmas on a
    surface of half the reference albedo, whose noise is sqrt(2) times larger)."""
    return jump_edge_mask(depth_m, f_px, float(sensor.params["grazing_max_deg"]),
                          sensor.expected_depth_rms, 4.0, 3.0)
