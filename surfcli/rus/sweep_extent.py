"""How much of the subject the RGB-D sweep covers, and in how many reachable pieces.

The RUS paper sweeps from one hull intersection of the principal axis to the other (§III-D):
the whole subject. Its phantom is a training torso that ends above the knee; an adult lying
on the table is longer than a UR3e (0.5 m reach) can sweep from one base. What the later
steps need is the clinical region: ``usplan`` scans from the inguinal fold along the chosen
thigh (§III-H), and registration needs some surface beyond it. So:

- **The clinical region** (``clinical_region``): along localize's sweep line, from the
  inguinal fold (``fold_cranial_m`` cranial of the crotch, where the inguinal ligament
  reaches the ASIS) to mid-thigh (half way from the crotch to the legs' distal end, at
  least ``min_distal_m`` beyond the crotch: usplan's 15 cm RoI and its start), each end
  widened by ``margin_m`` for registration, clipped to the subject. The crotch and the legs'
  end come from the subject cloud alone (``roi.find_leg_split``), never from ground truth;
  the split's direction must pass ``anatomy.check_direction`` (else no region).
- **The extent** (``choose_extent``): ``subject`` (the paper's), ``region``, or ``auto``:
  the subject when a sweep over it is reachable (so results on a body that fits do not
  change), else the region.
- **Segments**: when one straight sweep over the region is reachable only over a height
  range narrower than ``min_span_m`` (its farthest pose caps the whole sweep), the path is
  cut into ``k`` overlapping segments (``overlap_m``), each with the highest constant
  height the arm reaches over it. From one fixed base a pose unreachable at the lowest
  height stays unreachable in any segment: that case is the placement's
  (``plan-placement``), not the segments'. One Eq. 6 profile runs over the whole
  path (nλ from 0 to 1 over the region, the paper's formula unchanged); each segment's
  poses are clipped to its own height range; the segments are swept one after the other
  from one base, so all frames are in one base frame and the union is composited and
  scored as one reconstruction (Eq. 5). A segment that is unreachable even at the lowest
  height means the base is in the wrong place: ``plan-placement`` says where to put it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from surfcli.errors import InputError, UnreachableError
from surfcli.rus.sweep_segments import segment_bounds

EXTENTS = ("auto", "subject", "region")


@dataclass
class RegionConfig:
    """The clinical region of the RUS sweep (module docstring)."""

    side: str = "left"
    """The leg whose femoral vessels usplan covers (the region's distal end is its
    mid-thigh)."""
    fold_cranial_m: float = 0.10
    """How far cranial of the crotch the inguinal fold reaches (the ASIS end of the inguinal
    ligament lies ~10 cm cranial of the pubic tubercle)."""
    min_distal_m: float = 0.20
    """The region reaches at least this far beyond the crotch (usplan's 0.15 m RoI plus the
    probe's start)."""
    margin_m: float = 0.05
    """Registration margin added at both ends (frames overlapping surface beyond the
    region)."""
    overlap_m: float = 0.05
    """Overlap of neighbouring segments when the region is split."""
    max_segments: int = 4
    """At most this many segments."""
    min_span_m: float = 0.08
    """A single sweep whose reachable height range is narrower than this is split into
    segments, so the segments nearer the base keep a wider range."""

    def check(self) -> "RegionConfig":
        if self.side not in ("left", "right"):
            raise InputError(f"unknown side {self.side!r}", hint="valid: left, right")
        for k in ("fold_cranial_m", "min_distal_m", "margin_m", "overlap_m"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v >= 0):
                raise InputError(f"{k} must be >= 0, got {v}")
        if self.max_segments < 1:
            raise InputError("max_segments must be >= 1")
        return self


@dataclass
class ClinicalRegion:
    """The region on localize's sweep line (capture's base frame, metres).

    Attributes
    ----------
    start, end : (3,) float
        The region's ends on the line from localize's start to its end (same order).
    t0_m, t1_m : float
        Their distances from localize's start along the line.
    subject_length_m : float
        Length of localize's sweep (start to end).
    crotch, legs_end : (3,) float
        The crotch (bifurcation) and the legs' distal end, projected onto the line.
    """

    start: np.ndarray
    end: np.ndarray
    t0_m: float
    t1_m: float
    subject_length_m: float
    crotch: np.ndarray
    legs_end: np.ndarray

    @property
    def length_m(self) -> float:
        return self.t1_m - self.t0_m

    def summary(self) -> dict[str, Any]:
        return {"start": self.start.tolist(), "end": self.end.tolist(),
                "length_m": round(self.length_m, 4), "from_start_m": round(self.t0_m, 4),
                "to_start_m": round(self.t1_m, 4),
                "subject_length_m": round(self.subject_length_m, 4),
                "crotch": self.crotch.tolist(), "legs_end": self.legs_end.tolist()}


def clinical_region(subject_points: np.ndarray, start, end,
                    config: RegionConfig = RegionConfig()) -> ClinicalRegion:
    """The clinical region (module docstring) on the line ``start`` -> ``end`` (3,) each.

    Parameters
    ----------
    subject_points : (n, 3) float
        localize's subject cluster, the same frame as ``start`` / ``end`` (z up).

    Raises
    ------
    NoAnswerError
        The legs cannot be told apart in the subject (``roi.find_leg_split``), or the
        split's proximal/distal direction is contradicted or unconfirmed
        (``anatomy.check_direction``: the region would lie at the wrong end).
    """
    from surfcli.rus.anatomy import check_direction, direction_evidence
    from surfcli.rus.roi import find_leg_split

    config.check()
    s, e = np.asarray(start, float), np.asarray(end, float)
    d = e[:2] - s[:2]
    L = float(np.linalg.norm(d))
    if L < 1e-6:
        raise InputError("localize's start and end coincide: no sweep line")
    d /= L
    split = find_leg_split(np.asarray(subject_points, float))
    check_direction(direction_evidence(np.asarray(subject_points, float), split))
    crotch = split.to_cloud(np.array([split.u_bifurcation, split.split_v(split.u_bifurcation),
                                      0.0]))
    legs_end = split.to_cloud(np.array([split.u_end, split.split_v(split.u_end), 0.0]))
    tc = float((crotch[:2] - s[:2]) @ d)
    te = float((legs_end[:2] - s[:2]) @ d)
    sign = 1.0 if te >= tc else -1.0          # the legs lie toward +t or -t on the line
    distal = max(config.min_distal_m, 0.5 * abs(te - tc))
    a = tc - sign * (config.fold_cranial_m + config.margin_m)
    b = tc + sign * (distal + config.margin_m)
    t0, t1 = sorted((a, b))
    t0, t1 = max(0.0, t0), min(L, t1)
    at = lambda t: np.array([s[0] + t * d[0], s[1] + t * d[1], s[2]])  # noqa: E731
    return ClinicalRegion(at(t0), at(t1), t0, t1, L, at(tc), at(te))


@dataclass
class ExtentChoice:
    """What ``choose_extent`` decided."""

    extent: str
    """``subject`` or ``region``."""
    task: Any
    """The ``SweepTask`` to optimise (start/end, height range and segments set)."""
    reason: str
    region: ClinicalRegion | None = None

    def summary(self) -> dict[str, Any]:
        t = self.task
        segs = [{"from_m": round(a, 4), "to_m": round(b, 4), "height_max_m": round(h, 4)}
                for a, b, h in (t.segments or ())]
        return {"extent": self.extent, "reason": self.reason,
                "length_m": round(math.dist(t.start_xy, t.end_xy), 4),
                "start_xy": list(t.start_xy), "end_xy": list(t.end_xy),
                "segments": len(segs) or 1, "segment_ranges": segs,
                "height_profile": "one Eq. 6 profile over the whole path" +
                                  (", clipped per segment" if segs else ""),
                "region": None if self.region is None else self.region.summary()}


def choose_extent(task, reacher, sensor_min_range_m: float, extent: str, region_fn,
                  config: RegionConfig = RegionConfig()) -> ExtentChoice:
    """The sweep to optimise (module docstring).

    Parameters
    ----------
    task : SweepTask
        localize's whole-subject sweep in the scene frame (its height range is replaced).
    reacher : rus.optimize.Reacher
    extent : ``auto``, ``subject`` or ``region``
    region_fn : callable
        ``() -> (region, (start, end))``: the clinical region (localize's frame) and its
        ends (3,) in the scene frame, or ``(None, None)`` when it cannot be found (then only
        ``subject`` is possible); called only when the region is needed.

    Raises
    ------
    UnreachableError
        Neither the chosen extent nor its segments can be reached from the placement.
    """
    from surfcli.rus.optimize import default_height_range

    if extent not in EXTENTS:
        raise InputError(f"unknown sweep extent {extent!r}", hint="valid: " + ", ".join(EXTENTS))
    if extent in ("auto", "subject"):
        try:
            hr = default_height_range(task, reacher, sensor_min_range_m)
            return ExtentChoice("subject", replace(task, height_range_m=hr),
                                "the whole subject (RUS §III-D)" if extent == "subject" else
                                "auto: a sweep over the whole subject is reachable")
        except UnreachableError:
            if extent == "subject":
                raise
            region, region_scene = region_fn()
            if region_scene is None:
                raise
    else:
        region, region_scene = region_fn()
    if region_scene is None:
        raise InputError("sweep extent 'region' needs the clinical region, and the legs "
                         "could not be told apart in localize's subject")
    s, e = region_scene
    rtask = replace(task, start_xy=(float(s[0]), float(s[1])),
                    end_xy=(float(e[0]), float(e[1])), segments=None)
    why = ("auto: the whole subject is out of reach; " if extent == "auto" else "") + \
        "the clinical region (inguinal fold to mid-thigh, with registration margins)"
    first_err, single = None, None
    try:
        hr = default_height_range(rtask, reacher, sensor_min_range_m)
        single = ExtentChoice("region", replace(rtask, height_range_m=hr), why, region)
        if hr[1] - hr[0] >= config.min_span_m:
            return single
    except UnreachableError as exc:
        first_err = exc
    length = math.dist(rtask.start_xy, rtask.end_xy)
    for k in range(2, config.max_segments + 1):
        segs, lo = [], None
        try:
            for d0, d1 in segment_bounds(length, k, config.overlap_m):
                sxy, exy = (np.asarray(rtask.start_xy), np.asarray(rtask.end_xy))
                u = (exy - sxy) / length
                piece = replace(rtask, start_xy=tuple(sxy + d0 * u), end_xy=tuple(sxy + d1 * u))
                plo, phi = default_height_range(piece, reacher, sensor_min_range_m)
                lo = plo
                segs.append((d0, d1, phi))
        except UnreachableError:
            continue
        hi = max(h for _, _, h in segs)
        if single is not None and hi <= single.task.height_range_m[1] + 1e-9:
            continue  # no segment reaches higher than the one sweep: nothing gained
        return ExtentChoice("region", replace(rtask, height_range_m=(lo, hi),
                                              segments=tuple(segs)),
                            why + f"; one sweep is out of reach, split into {k} segments "
                                  f"overlapping {config.overlap_m:g} m", region)
    if single is not None:
        return single
    raise UnreachableError(f"the {reacher.robot} cannot reach the clinical region "
                           f"({length:.2f} m) from its placement, also in "
                           f"{config.max_segments} segments ({first_err.message})",
                           hint="run 'surfcli plan-placement RUN_DIR' for a placement that "
                                "reaches it")
