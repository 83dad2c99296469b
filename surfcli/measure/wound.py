"""``measure_wound``: the measures wound care charts, from a recorded (coloured) cloud.

Steps (docs/measure.md gives each definition and its clinical convention):

1. wound points: the tissue colour classes (``tissue.py``), a per-point wound flag, or the
   user's rim; the largest connected patch is the wound;
2. frame: the best-fit plane of the skin 5-15 mm around it, normal out of the body
   (``PlanFrame``); plan view along the normal (``plan_grid``);
3. rim: the wound region's boundary in the plan view (``rim.py``), lifted onto the skin model;
   (steps 1-3 are ``wound_bed``; its ``WoundBed.seen_share`` of the bed inside the rim is
   what ``measure`` and the NBV loop both call a scan complete by, ``missing`` their lines);
4. skin model: the intact skin over the wound, a quadric surface (``skin.py``) fitted to the
   plan-view heights of the periwound ring ``ring_inner_mm``..``ring_outer_mm`` outside the
   rim;
5. depth map = skin model - recorded surface, inside the rim; volume its integral; bed area
   the recorded surface's area inside the rim; undermining from wound points the plan view
   does not see (under the skin beyond the rim, seen by an oblique view).

Uncertainties (1 sigma-like, stated so that a repeat recording's change stays within them):
``sigma_h`` is the skin model's RMS residual on periwound pixels it was not fitted to (sensor
noise plus model misfit), ``dr`` the rim's position uncertainty (``rim_sigma_spacing`` times
the point spacing: the colour boundary lies between two samples), and the unseen share of the
bed is counted against each area and volume. The volume also counts the edge of a drop at the
rim (``dr`` plus one point spacing, times the depth right inside the rim). Bridged bed surface
is missing, not a note, when the recording's views left deep unknown space in reach of the
arm (``unseen_audit``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from surfcli import cores
from surfcli.errors import NoAnswerError
from surfcli.nbv.detection import ColorDetectorConfig
from surfcli.nbv.unknown_space import UnseenConfig


@dataclass
class MeasureConfig:
    """How ``measure`` finds the rim and models the skin (docs/measure.md)."""

    pixel_mm: float | None = None
    """Plan-view pixel, mm (default: half the cloud's median point spacing, at least 0.25)."""
    ring_inner_mm: float = 5.0
    """The periwound ring the skin model is fitted to starts this far outside the rim (the
    rim's rounded edge and erythema are left out)."""
    ring_outer_mm: float = 15.0
    """... and ends this far outside it (close enough that the skin's curvature is the
    wound's; the paper is silent, this is the choice)."""
    skin_points: int = 20000
    """Ring pixels the skin quadric is fitted to (a seeded sample; a third of them are held
    out to measure its residual)."""
    rim_smoothing_mm: float = 1.5
    """Gaussian smoothing of the rim along its length (colour boundary roughness)."""
    close_mm: float = 3.0
    """Morphological closing of the plan-view wound region (a disc of this radius): bridges
    notches where the bed's colour is not classified (specular highlights, shadowed edges);
    concavities of the rim sharper than this are lost."""
    rim_half_way: bool = False
    """Colour rim: move it to where the colour is half-way between bed and skin (the
    recorded boundary is blurred; a class threshold alone biases it toward one side)."""
    rim_sigma_spacing: float = 0.5
    """Rim position uncertainty, in point spacings."""
    depth_smoothing_mm: float = 0.5
    """The depth map is smoothed by this Gaussian before its maximum is taken (noise)."""
    hidden_tol_mm: float = 3.0
    """A wound point this far below the plan view's top surface, outside the rim, is under
    the skin: undermining or tunnel."""
    undermining_reach_mm: float = 60.0
    """... counted only this close to the rim."""
    max_unseen_depth_mm: float = UnseenConfig.max_unseen_depth_mm
    """Bridged bed surface is a wall a view could still record (``missing``) when the
    recording's views left unknown space thicker than this over the opening, part of it
    in reach of the arm's views; thinner, it is a pocket's mouth (a note). The NBV loop's
    own completeness threshold (``nbv.unknown_space.UnseenConfig``)."""
    min_seen_bed: float = UnseenConfig.min_bed_seen
    """Less of the bed inside the rim seen than this share (or of the rim recorded): the
    scan is incomplete (``missing``). The NBV loop's own threshold
    (``nbv.unknown_space.UnseenConfig.min_bed_seen``), so both say complete alike."""
    min_wound_points: int = 200
    """Fewer wound points than this: no wound (exit 1)."""
    colour: ColorDetectorConfig = field(default_factory=ColorDetectorConfig)
    """Tissue colour thresholds (CIELAB), the detector's."""
    seed: int = 0
    """Seeds the sample of ring pixels the spline is fitted to."""


MEASURE_NAMES = ("perimeter", "opening_area", "opening_area_projected", "bed_area", "length",
                 "width", "max_depth", "mean_depth", "volume", "undermined_volume",
                 "undermining_extent")


@dataclass
class WoundMeasurement:
    """What ``measure_wound`` found.

    Attributes
    ----------
    rim_xyz : (k, 3) float
        The rim, closed (the last point joins the first), in the cloud's frame.
    measures : dict
        name -> {value, unit, uncertainty, seen_fraction, method}.
    depth : (nu, nv) float
        Depth map (m, NaN outside the rim) in the plan view; ``grid``, ``frame`` describe it.
    """

    frame: Any
    grid: Any
    rim_xyz: np.ndarray
    rim_uv: np.ndarray
    rim_source: str
    measures: dict[str, dict]
    tissue: dict[str, Any]
    complete: bool
    missing: list[str]
    notes: list[str]
    skin_model: str
    depth: np.ndarray
    mask: np.ndarray
    sigma_h: float
    spacing: float
    body_axis: str
    wound_points: np.ndarray
    bed: Any = None
    """The bed area's triangles (``BedTriangles``), or None."""

    def body(self) -> dict[str, Any]:
        return {"complete": self.complete, "missing": self.missing,
                "skin_model": self.skin_model, "measures": self.measures,
                "tissue": self.tissue, "body_axis": self.body_axis, "notes": self.notes,
                "frame": self.frame.to_dict(), "noise": {"skin_model_rms_m": self.sigma_h,
                                                          "point_spacing_m": self.spacing}}


def _m(value, unit, unc, seen, method) -> dict:
    return {"value": float(value), "unit": unit, "uncertainty": float(unc),
            "seen_fraction": None if seen is None else float(seen), "method": method}


def _largest_patch(points: np.ndarray, radius: float) -> np.ndarray:
    """Indices of the largest connected patch of ``points`` (neighbours within ``radius``)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray")
    n = len(points)
    g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    return np.flatnonzero(lab == np.bincount(lab).argmax())


@dataclass
class WoundBed:
    """The rim and the plan view of a recorded wound (``wound_bed``): what ``measure_wound``
    measures on, and the bed's seen share."""

    points: np.ndarray
    spacing: float
    """Median point spacing of the cloud (m)."""
    px: float
    """Plan-view pixel (m)."""
    classes: np.ndarray
    source: str
    flag: np.ndarray
    frame: Any
    keep: np.ndarray
    """The cloud's points inside the plan view's box."""
    uvh_k: np.ndarray
    """Those points in the plan frame (u, v, height)."""
    grid: Any
    mask: np.ndarray
    """Plan-view pixels inside the rim."""
    rim_uv: np.ndarray
    rim_uv_rough: np.ndarray
    rim_uv_wide: np.ndarray
    wound_points: np.ndarray

    @property
    def seen_share(self) -> float:
        """Share of the plan-view pixels inside the rim that hold a recorded point (the bed
        seen along the skin normal)."""
        return float((self.mask & self.grid.seen).sum() / self.mask.sum())

    @property
    def rim_seen_share(self) -> float:
        """Share of the rim's samples on plan-view pixels that hold a recorded point."""
        iu, iv, inside = self.grid.pixel_of(self.rim_uv)
        return float(np.mean(inside & self.grid.seen[iu, iv]))

    def missing(self, min_seen: float) -> list[str]:
        """What the recording left unseen of the bed and the rim, when their seen shares
        are below ``min_seen`` (``MeasureConfig.min_seen_bed``): ``measure``'s lines, and
        the NBV loop's ``incomplete: ...``."""
        out = []
        seen_bed, rim_seen = self.seen_share, self.rim_seen_share
        if seen_bed < min_seen:
            out.append(f"{100 * (1 - seen_bed):.1f} % of the wound bed inside the rim was not "
                       "seen (occluded, or an opening such as a tunnel's); depth and volume "
                       "there are interpolated")
        if rim_seen < min_seen:
            out.append(f"{100 * (1 - rim_seen):.1f} % of the rim lies where nothing was "
                       "recorded")
        return out

    def unseen_targets(self, step_m: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
        """Points (k, 3) and unit normals (k, 3), in the cloud's frame, on the plan-view
        pixels inside the rim that hold no recorded point, one per ``step_m`` lattice cell:
        each at the height of the nearest recorded top (the surface ``measure_wound``
        interpolates the depth map on), its normal the plan frame's (out of the body, the
        direction the plan view looks along)."""
        from surfcli.measure.planview import fill_nearest

        g = self.grid
        un = self.mask & ~g.seen
        if not un.any() or not g.seen.any():
            return np.zeros((0, 3)), np.zeros((0, 3))
        top = fill_nearest(np.where(g.seen, g.top, np.nan), g.seen)
        iu, iv = np.nonzero(un)
        k = max(1, int(round(step_m / self.px)))
        cell = (iu // k) * (g.shape[1] // k + 1) + iv // k
        _, first = np.unique(cell, return_index=True)
        iu, iv = iu[first], iv[first]
        uv = np.column_stack((g.u0 + (iu + 0.5) * g.px, g.v0 + (iv + 0.5) * g.px))
        xyz = self.frame.to_xyz(np.column_stack((uv, top[iu, iv])))
        n = np.broadcast_to(np.asarray(self.frame.n, float), xyz.shape).copy()
        return xyz, n


def wound_bed(points: np.ndarray, colors: np.ndarray | None = None, *,
              wound: np.ndarray | None = None, rim: np.ndarray | None = None,
              body_axis: np.ndarray | None = None,
              config: MeasureConfig | None = None) -> "WoundBed":
    """Steps 1-3 of ``measure_wound``: the wound patch, its plan frame and plan view, and the
    rim with the plan-view pixels it encloses (``WoundBed``; its ``seen_share`` is the
    bed's seen share that ``measure`` calls the scan incomplete by, and that the NBV loop
    stops by). Parameters and errors as ``measure_wound``'s."""
    from scipy import ndimage
    from scipy.spatial import cKDTree

    from surfcli.measure import rim as rimlib
    from surfcli.measure.planview import PlanFrame, plan_grid
    from surfcli.measure.tissue import tissue_classes
    from surfcli.runs.clouds import median_spacing

    cfg = config or MeasureConfig()
    points = np.asarray(points, float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (n, 3), got {points.shape}")
    spacing = median_spacing(points, seed=cfg.seed)
    if not spacing > 0:
        raise NoAnswerError("measure failed: the cloud's points coincide")
    px = cfg.pixel_mm / 1000 if cfg.pixel_mm else max(0.25e-3, 0.5 * spacing)
    classes = (tissue_classes(colors, cfg.colour) if colors is not None
               else np.zeros(len(points), np.int8))
    source = "polyline" if rim is not None else "mask" if wound is not None else "colour"
    if source == "colour" and colors is None:
        raise NoAnswerError("measure failed: the cloud has no colours and no wound mask or "
                            "rim was given, so the rim cannot be found")
    flag = (np.asarray(wound).astype(bool) if wound is not None else classes > 0)
    inner, outer = cfg.ring_inner_mm / 1000, cfg.ring_outer_mm / 1000

    # 1-2. the wound patch and its frame
    if rim is None:
        w_idx = np.flatnonzero(flag)
        if len(w_idx) < cfg.min_wound_points:
            raise NoAnswerError(f"rim not found: {len(w_idx)} wound-coloured points (at least "
                                f"{cfg.min_wound_points} needed); is there a wound in view?")
        patch = w_idx[_largest_patch(points[w_idx], 3.0 * spacing)]
        if len(patch) < cfg.min_wound_points:
            raise NoAnswerError(f"rim not found: the largest wound patch has {len(patch)} "
                                "points")
        wpts = points[patch]
        skin_idx = np.flatnonzero(~flag)
        d, _ = cKDTree(wpts).query(points[skin_idx], distance_upper_bound=outer + 1e-3,
                                   workers=cores.scipy_workers())
        ring_pts = points[skin_idx[(d >= inner) & (d <= outer)]]
        if len(ring_pts) < 50:
            ring_pts = _ring_above(points[skin_idx], wpts, inner, outer)
    else:
        # the points the rim encloses, seen along its own plane's normal, are the bed (it
        # orients the skin normal); the ring is outside the rim in that plane
        from matplotlib.path import Path as MplPath

        d, _ = cKDTree(rim).query(points, distance_upper_bound=outer + 1e-3,
                                  workers=cores.scipy_workers())
        rc = rim.mean(axis=0)
        _, _, rvt = np.linalg.svd(rim - rc, full_matrices=False)
        near = np.flatnonzero(d <= outer)
        inside = MplPath((rim - rc) @ rvt[:2].T).contains_points((points[near] - rc) @ rvt[:2].T)
        ring_pts = points[near[~inside & (d[near] >= inner)]]
        below = points[near[inside]]
        wpts = below if len(below) > 10 else rim
    if len(ring_pts) < 50:
        raise NoAnswerError(f"rim not found: only {len(ring_pts)} skin points recorded "
                            f"{cfg.ring_inner_mm:g}-{cfg.ring_outer_mm:g} mm around the wound")
    frame = _oriented(PlanFrame.fit(ring_pts, wpts, body_axis), ring_pts, wpts)
    wuv = frame.to_uvh(wpts)
    margin = outer + 0.012
    lo = wuv[:, :2].min(axis=0) - margin
    hi = wuv[:, :2].max(axis=0) + margin
    uvh = frame.to_uvh(points)
    floor = wuv[:, 2].min() - 0.02
    keep = np.all((uvh[:, :2] >= lo) & (uvh[:, :2] <= hi), axis=1) & (uvh[:, 2] > floor)
    uvh_k = uvh[keep]
    mark = (flag.astype(np.int8) if source == "mask" else classes)[keep]
    chroma = None if colors is None else _chromaticity(np.asarray(colors)[keep])
    grid = plan_grid(uvh_k, mark, px, lo, hi, fill=1.5 * spacing, values=chroma)
    u, v = grid.centres()

    # 3. the rim
    if rim is None:
        wmask = grid.seen & (grid.cls > 0)
        if px < spacing:   # a pixel finer than the samples: remove single-pixel speckle
            wmask = ndimage.binary_opening(wmask)
        lab, nlab = ndimage.label(wmask)
        if nlab == 0:
            raise NoAnswerError("rim not found: no wound region in the plan view")
        iu, iv, inside = grid.pixel_of(wuv[:, :2])
        votes = np.bincount(lab[iu[inside], iv[inside]], minlength=nlab + 1)
        votes[0] = 0
        region0 = lab == votes.argmax()
        r_close = max(1, int(round(cfg.close_mm / 1000 / px)))
        step = min(px, 0.5e-3)

        min_occ = np.pi * (2 * spacing / px) ** 2
        sizes = np.bincount(lab.ravel(), minlength=nlab + 1)

        def closed_region(r):
            reg = ndimage.binary_closing(region0, structure=_disk(r))
            occ = _occluded_next_to(reg, grid.seen, min_occ)
            # the wound's lip beyond an occluded wall: wound-coloured patches that an
            # occluded patch separates from the bed (the rim's rounded edge seen from
            # above, the wall under it seen by no view) join the region through it
            beyond = np.unique(lab[ndimage.binary_dilation(occ, structure=np.ones((3, 3)))
                                   & ~reg])
            beyond = beyond[(beyond > 0) & (sizes[beyond] >= min_occ)]
            if len(beyond):
                reg = ndimage.binary_closing(region0 | np.isin(lab, beyond),
                                             structure=_disk(r))
                occ = _occluded_next_to(reg, grid.seen, min_occ)
            return ndimage.binary_fill_holes(reg | occ)

        region = closed_region(r_close)
        contour = rimlib.mask_contour(region, u, v)
        if len(contour) < 8:
            raise NoAnswerError("rim not found: the wound region has no closed boundary")
        rim_uv = rimlib.resample_closed(contour, step)
        if source == "colour" and grid.values is not None and cfg.rim_half_way:
            rim_uv = _refine_rim(rim_uv, grid, region, step, cfg)
        rim_uv_rough = rimlib.smooth_closed(rim_uv, 0.5e-3 / step)
        rim_uv = rimlib.smooth_closed(rim_uv, cfg.rim_smoothing_mm / 1000 / step)
        # the rim with notches up to twice as wide bridged: where the wound's colour class
        # is borderline (a shaded wall), whether a notch is the wound's edge is uncertain
        wide = rimlib.mask_contour(closed_region(2 * r_close), u, v)
        rim_uv_wide = (rimlib.smooth_closed(rimlib.resample_closed(wide, step),
                                            cfg.rim_smoothing_mm / 1000 / step)
                       if len(wide) >= 8 else rim_uv)
    else:
        rim_uv = rimlib.resample_closed(frame.to_uvh(rim)[:, :2], min(px, 0.5e-3))
        rim_uv_rough = rim_uv_wide = rim_uv
    mask = rimlib.rasterize(rim_uv, u, v)
    if mask.sum() < 16:
        raise NoAnswerError("rim not found: the rim encloses almost nothing "
                            f"({mask.sum()} plan-view pixels)")
    if np.any(mask[[0, -1], :]) or np.any(mask[:, [0, -1]]):
        raise NoAnswerError("rim not found: the wound region reaches the edge of the "
                            "recording's plan view (the rim was not recorded all round)")
    return WoundBed(points=points, spacing=spacing, px=px, classes=classes, source=source,
                    flag=flag, frame=frame, keep=keep, uvh_k=uvh_k, grid=grid, mask=mask,
                    rim_uv=rim_uv, rim_uv_rough=rim_uv_rough, rim_uv_wide=rim_uv_wide,
                    wound_points=wpts)


def measure_wound(points: np.ndarray, colors: np.ndarray | None = None, *,
                  wound: np.ndarray | None = None, rim: np.ndarray | None = None,
                  body_axis: np.ndarray | None = None,
                  unseen_audit: dict | None = None,
                  config: MeasureConfig | None = None) -> WoundMeasurement:
    """Measure the wound in a recorded cloud.

    Parameters
    ----------
    points : (n, 3) float
        The recording (metres), skin around the wound included.
    colors : (n, 3) uint8, optional
        Recorded colours: the rim's source when neither ``wound`` nor ``rim`` is given, and
        the tissue classes.
    wound : (n,) bool, optional
        A per-point wound flag (a segmentation) as the rim's source.
    rim : (k, 3) float, optional
        A closed rim polyline (``rim.read_rim``) as the rim's source.
    body_axis : (3,) float, optional
        Head-to-toe direction: length is measured along it, width across it.
    unseen_audit : dict, optional
        The recording's unknown-space audit (``nbv.unknown_space.unseen_audit``: from its
        views' rays, the unknown space beside the free space they crossed, ``unseen_depth_mm``
        over the opening, and ``reachable_share``, the part of it that views the arm can
        take would see): with it, surface bridged under the rim is told apart into walls a
        view could still record and a pocket's mouth none can (``missing``).

    Raises
    ------
    NoAnswerError
        No wound (too few wound points), no skin around it, or a rim that cannot be traced:
        nothing trustworthy to measure.
    """
    from scipy import ndimage

    from surfcli.measure import rim as rimlib
    from surfcli.measure.skin import QuadricSkin
    from surfcli.measure.planview import fill_nearest
    from surfcli.measure.tissue import CLASS_NAMES, thresholds_text

    cfg = config or MeasureConfig()
    b = wound_bed(points, colors, wound=wound, rim=rim, body_axis=body_axis, config=cfg)
    points, spacing, px, classes, source, flag = (b.points, b.spacing, b.px, b.classes,
                                                  b.source, b.flag)
    frame, keep, uvh_k, grid, mask, wpts = b.frame, b.keep, b.uvh_k, b.grid, b.mask, \
        b.wound_points
    rim_uv, rim_uv_rough, rim_uv_wide = b.rim_uv, b.rim_uv_rough, b.rim_uv_wide
    inner, outer = cfg.ring_inner_mm / 1000, cfg.ring_outer_mm / 1000

    is_skin = grid.cls == 0 if source != "polyline" else np.ones(grid.shape, bool)
    rng = np.random.default_rng(cfg.seed)

    def fit_skin(mask):
        """The skin quadric on the ring inner..outer outside ``mask``: (model, sigma_h,
        ring, n_ring, dist_out, n_fit, n_check)."""
        dist_out = ndimage.distance_transform_edt(~mask) * px
        ring = grid.seen & is_skin & (dist_out >= inner) & (dist_out <= outer)
        n_ring = int(ring.sum())
        if n_ring < 50:
            raise NoAnswerError(f"rim not found: only {n_ring} periwound pixels seen "
                                f"{cfg.ring_inner_mm:g}-{cfg.ring_outer_mm:g} mm outside the "
                                "rim, too few for the skin model")
        ring_uv = grid.uv_of(ring)
        ring_h = grid.top[ring]
        order = np.random.default_rng(cfg.seed).permutation(n_ring)[:cfg.skin_points]
        n_fit = max(20, (2 * len(order)) // 3)
        fit_i, chk_i = order[:n_fit], order[n_fit:]
        if len(chk_i) < 20:
            chk_i = order
        model = QuadricSkin.fit(ring_uv[fit_i], ring_h[fit_i])
        # held-out residual, robust as the fit is: the skin's own outliers (a fold, a wall
        # pixel in the ring) beyond 3 RMS are not the model's noise
        res = model.height(ring_uv[chk_i]) - ring_h[chk_i]
        rms0 = float(np.sqrt(np.mean(res ** 2)))
        sig = float(np.sqrt(np.mean(res[np.abs(res) <= 3 * rms0] ** 2))) if rms0 > 0 else 0.0
        return model, sig, ring, n_ring, dist_out, len(fit_i), len(chk_i)


    # 4. the skin model
    model, sigma_h, ring, n_ring, dist_out, n_fit, n_chk = fit_skin(mask)
    skin = model.height
    # skin heights on the rim's neighbourhood (mask dilated by a band for the area integrals)
    band = max(3, int(np.ceil(1.5e-3 / px)))
    region = ndimage.binary_dilation(mask, structure=_disk(band))
    S = fill_nearest(_skin_on_region(skin, grid, region), region)
    rim_h = skin(rim_uv)
    rim_xyz = frame.to_xyz(np.column_stack((rim_uv, rim_h)))

    # 5. depth, areas, volume
    known = grid.seen
    top = fill_nearest(np.where(known, grid.top, np.nan), known) if known.any() else grid.top
    D = S - top
    D_in = np.where(mask, D, np.nan)
    seen_bed = b.seen_share
    A_px = px * px
    A_plan = float(mask.sum()) * A_px
    volume = float(np.nansum(D_in)) * A_px
    sig_px = cfg.depth_smoothing_mm / 1000 / px
    Ds = ndimage.gaussian_filter(np.where(region, D, 0.0), sig_px) if sig_px > 0 else D
    sel = mask & known
    max_depth = float(Ds[sel].max()) if sel.any() else float("nan")
    mean_depth = volume / A_plan

    def area_factor(H):
        gu, gv = np.gradient(H, px)
        return np.sqrt(1.0 + gu * gu + gv * gv)

    a_bed = area_factor(np.where(mask, top, S))   # tissue shares' weights
    a_skin = area_factor(S)
    bed_tris = _bed_triangles(uvh_k, grid, mask, region, A_plan, sigma_h, spacing)
    bed_area, bed_gap = ((bed_tris.area_m2, bed_tris.bridged_m2) if bed_tris is not None
                         else (float("nan"), float("nan")))
    A_poly = rimlib.polygon_area(rim_uv)
    opening_area = A_poly * float(a_skin[mask].mean())
    c3 = rim_xyz - rim_xyz.mean(axis=0)
    _, _, vt = np.linalg.svd(c3, full_matrices=False)
    rim_plane = c3 @ vt[:2].T
    opening_proj = rimlib.polygon_area(rim_plane)
    perimeter = rimlib.closed_length(rim_xyz)
    rough_perimeter = rimlib.closed_length(frame.to_xyz(np.column_stack(
        (rim_uv_rough, skin(rim_uv_rough)))))
    wide_perimeter = rimlib.closed_length(frame.to_xyz(np.column_stack(
        (rim_uv_wide, skin(rim_uv_wide)))))
    wide_area = rimlib.polygon_area(rim_uv_wide)
    length, width, axis_used = _length_width(rim_xyz, vt, body_axis)

    rim_seen = b.rim_seen_share
    iu, iv, inside = grid.pixel_of(rim_uv)
    # where the rim runs along unrecorded pixels (an occluded wall taken into the wound),
    # it could lie anywhere from there in to the nearest recorded wound pixel: that
    # distance is its position's uncertainty there (the strip it sweeps, ``rim_strip``)
    near_unseen = ndimage.binary_dilation(~known, iterations=max(1, int(round(spacing / px))))
    to_wound = ndimage.distance_transform_edt(~(known & (grid.cls > 0) & mask)) * px \
        if source != "polyline" else np.zeros(grid.shape)
    e_rim = np.where(inside & near_unseen[iu, iv], to_wound[iu, iv], 0.0)
    ds_rim = np.linalg.norm(np.roll(rim_uv, -1, axis=0) - rim_uv, axis=1)
    rim_strip = float(np.sum(ds_rim * e_rim))

    # undermining: wound points under the plan view's top surface beyond the rim
    w_keep = (flag[keep] if source != "polyline" else classes[keep] > 0)
    iu, iv, inside = grid.pixel_of(uvh_k[:, :2])
    hidden = (w_keep & inside & ~mask[iu, iv] & known[iu, iv]
              & (uvh_k[:, 2] < grid.top[iu, iv] - cfg.hidden_tol_mm / 1000)
              & (dist_out[iu, iv] <= cfg.undermining_reach_mm / 1000))
    if hidden.any():
        flat = iu[hidden] * grid.shape[1] + iv[hidden]
        hh = uvh_k[hidden, 2]
        hmax = np.full(grid.top.size, -np.inf)
        hmin = np.full(grid.top.size, np.inf)
        np.maximum.at(hmax, flat, hh)
        np.minimum.at(hmin, flat, hh)
        cols = np.unique(flat)
        und_vol = float(np.sum(hmax[cols] - hmin[cols])) * A_px
        und_area = len(cols) * A_px
        und_ext = float(dist_out[iu[hidden], iv[hidden]].max())
    else:
        und_vol = und_area = und_ext = 0.0

    # the skin model's own sensitivity: the quadric fitted to the inner half of the ring
    # only; how much depth and volume move is counted in their uncertainty (on a shallow
    # wound the interpolated skin, not the noise, dominates)
    ring2 = ring & (dist_out <= 0.5 * (inner + outer))
    if ring2.sum() >= 50:
        o2 = rng.permutation(int(ring2.sum()))[:cfg.skin_points]
        model2 = QuadricSkin.fit(grid.uv_of(ring2)[o2], grid.top[ring2][o2])
        S2 = _skin_on_region(model2.height, grid, mask)
        D2 = np.where(mask, S2 - top, np.nan)
        dv_model = abs(float(np.nansum(D2)) * A_px - volume)
        d2s = ndimage.gaussian_filter(np.where(mask, S2 - top, 0.0), sig_px) if sig_px > 0 \
            else D2
        dd_model = abs(float(d2s[sel].max()) - max_depth) if sel.any() else 0.0
    else:
        dv_model = dd_model = 0.0
    # uncertainties; the rim's: its stated floor, or twice its roughness (RMS distance of
    # the lightly smoothed rim from the smoothed one), whichever is larger
    jitter = (float(np.sqrt(np.mean(np.sum((rim_uv_rough - rim_uv) ** 2, axis=1))))
              if rim is None else 0.0)   # both smoothed from one resampling: same samples
    dr = max(cfg.rim_sigma_spacing * max(spacing, px), 2.0 * jitter)
    unseen = 1.0 - seen_bed
    u_perim = (2 * np.pi * dr + 1.5 * abs(rough_perimeter - perimeter)
               + abs(wide_perimeter - perimeter))
    u_open = perimeter * dr + rim_strip + abs(wide_area - A_poly)
    u_bed = ((perimeter * dr + rim_strip) * max(1.0, bed_area / max(opening_area, 1e-12))
             + bed_gap
             + unseen * bed_area)
    seen_bed_area = seen_bed * (1.0 - bed_gap / bed_area) if bed_area > 0 else seen_bed
    # the rim's and the wall's top edge's position times the depth the bed reaches right
    # inside them: on a bowl the depth at the rim is small, under a vertical lip (an
    # undercut wall, a punched-out edge) it is the whole cavity's. A drop's edge is located
    # to within one sample of the recording (a mixed pixel or a fused voxel straddling it
    # lies on either side), on top of the colour rim's ``dr``
    iu_r, iv_r, in_r = grid.pixel_of(rim_uv)
    reach = max(1, int(np.ceil(3 * spacing / px)))
    d_near = ndimage.maximum_filter(np.where(sel, np.maximum(D, 0.0), 0.0),
                                    footprint=_disk(reach))
    d_rim = np.where(in_r, d_near[iu_r, iv_r], max(mean_depth, 0.0))
    u_edge = float(np.sum(ds_rim * (dr + spacing) * d_rim))
    u_vol = (A_plan * sigma_h + u_edge + rim_strip * max(mean_depth, 0.0)
             + unseen * volume
             + dv_model)
    u_maxd = 2.0 * sigma_h + px + dd_model
    u_meand = sigma_h + u_vol / A_plan
    meas = {
        "perimeter": _m(perimeter, "m", u_perim, rim_seen,
                        "length of the closed rim polyline on the skin model (3D)"),
        "opening_area": _m(opening_area, "m2", u_open, rim_seen,
                           "area of the skin model's surface inside the rim (the spanning "
                           "surface)"),
        "opening_area_projected": _m(opening_proj, "m2", u_open, rim_seen,
                                     "area enclosed by the rim projected on its best-fit plane"),
        "bed_area": {**_m(bed_area, "m2", u_bed, seen_bed_area,
                          "area of the wound surface inside the rim seen along the skin "
                          "normal: floor and walls, and across an undercut wall's mouth "
                          "the face from its lip down to the floor (the surface that closes "
                          "the volume)"),
                     "bridged_m2": float(bed_gap)},
        "length": _m(length, "m", 3 * dr + float(e_rim.max()), rim_seen,
                     "longest extent of the rim" + (" along the body axis" if axis_used
                                                    else " (the body axis is unknown)")),
        "width": _m(width, "m", 3 * dr + float(e_rim.max()), rim_seen,
                    "extent of the rim perpendicular to the length, in the rim's plane"),
        "max_depth": _m(max_depth, "m", u_maxd, seen_bed,
                        "largest depth of the recorded bed below the skin model, along the "
                        "skin normal"),
        "mean_depth": _m(mean_depth, "m", u_meand, seen_bed,
                         "volume divided by the plan-view area inside the rim"),
        "volume": _m(volume, "m3", u_vol, seen_bed,
                     "between the skin model and the recorded bed inside the rim (the open "
                     "cavity; undermining not included)"),
        "undermined_volume": _m(und_vol, "m3", und_vol + und_area * 2 * sigma_h, None,
                                "lower bound: in each plan-view column beyond the rim, between "
                                "the highest and lowest wound surface seen under the skin"),
        "undermining_extent": _m(und_ext, "m", und_ext + dr if und_ext > 0 else 0.0, None,
                                 "farthest wound surface seen under the skin beyond the rim, "
                                 "measured in the plane from the rim (a lower bound: what no "
                                 "view saw into is not counted; the uncertainty is the "
                                 "value itself)"),
    }
    # tissue shares of the seen bed area
    weights = a_bed * A_px
    tis = {}
    tot = 0.0
    for k, name in CLASS_NAMES.items():
        tis[name] = float(weights[sel & (grid.cls == k)].sum()) if source != "mask" else 0.0
        tot += tis[name]
    tissue = {name: (tis[name] / tot if tot > 0 else None) for name in CLASS_NAMES.values()}
    tissue["classified_share"] = (tot / float(weights[sel].sum())) if sel.any() else 0.0
    tissue["thresholds"] = thresholds_text(cfg.colour)

    missing, notes = b.missing(cfg.min_seen_bed), []
    audit = unseen_audit or {}
    deep_unseen = (unseen_audit is not None and bed_area > 0 and bed_gap > 0.02 * bed_area
                   and float(audit.get("unseen_depth_mm") or 0.0) > cfg.max_unseen_depth_mm
                   and float(audit.get("reachable_share") or 0.0) > 0.0)
    if deep_unseen:
        missing.append(
            f"{100 * seen_bed_area:.0f} % of the bed surface was recorded: "
            f"{bed_gap * 1e4:.1f} cm^2 ({100 * bed_gap / bed_area:.0f} %) spans surface no "
            f"view recorded, and the views left {float(audit.get('volume_cm3', 'nan')):.1f} "
            f"cm^3 of unknown space beside it ({float(audit['unseen_depth_mm']):.1f} mm over "
            f"the opening, more than {cfg.max_unseen_depth_mm:g} mm), "
            f"{100 * float(audit['reachable_share']):.0f} % of which views the arm can take "
            "would see: walls under an overhanging rim that an oblique view through the "
            "opening would record; bed area, volume and depth are of the open cavity seen "
            "from above")
    if bed_area > 0 and bed_gap > 0.02 * bed_area and not deep_unseen:
        notes.append(f"{bed_gap * 1e4:.1f} cm^2 of the bed area ({100 * bed_gap / bed_area:.0f} "
                     "%) spans surface no view recorded (a wall seen by no view, or the mouth "
                     "of an undermined pocket under its flap): its area is the plan view's "
                     "span across it, and it is outside the bed's seen share")
    if und_area > 0:
        notes.append(f"wound surface seen under the skin beyond the rim over "
                     f"{und_area * 1e4:.2f} cm^2, up to {und_ext * 1000:.1f} mm from the rim "
                     "(undermining or a tunnel): only what a view saw into is measured, so its "
                     "extent and volume are lower bounds")
    else:
        notes.append("no wound surface was seen under the skin beyond the rim: no undermining "
                     "seen (a probe, not a camera, rules it out)")
    skin_model = (f"quadric surface (least squares, 3-sigma outliers refitted out) over the "
                  f"periwound ring {cfg.ring_inner_mm:g}-{cfg.ring_outer_mm:g} mm outside the "
                  f"rim ({n_fit} of {n_ring} ring pixels; RMS residual "
                  f"{sigma_h * 1000:.3f} mm on {n_chk} held out)")
    return WoundMeasurement(
        frame=frame, grid=grid, rim_xyz=rim_xyz, rim_uv=rim_uv, rim_source=source,
        measures=meas, tissue=tissue, complete=not missing, missing=missing, notes=notes,
        skin_model=skin_model, depth=D_in, mask=mask, sigma_h=sigma_h, spacing=spacing,
        body_axis="known" if body_axis is not None else "unknown", wound_points=wpts,
        bed=bed_tris)


def _occluded_next_to(region: np.ndarray, seen: np.ndarray, min_px: float) -> np.ndarray:
    """Unseen plan-view pixels that belong to the wound: each connected unseen patch of at
    least ``min_px`` pixels (smaller ones are the sampling's gaps, not an occlusion) that
    touches ``region`` and does not reach the plan view's edge, when at least a third of
    the seen pixels around it are the wound's. Such a patch lies between the wound and the
    skin: a wall or a bed no view saw into (occluded under the rim), not skin (the skin
    around a wound is recorded up to the rim; a patch of unrecorded skin touches the wound,
    if at all, along a small share of its border)."""
    from scipy import ndimage

    lab, n = ndimage.label(~seen)
    if n == 0:
        return np.zeros_like(region)
    edge = np.unique(np.r_[lab[0], lab[-1], lab[:, 0], lab[:, -1]])
    border = ndimage.binary_dilation(~seen) & seen            # seen pixels next to unseen
    # each border pixel's unseen neighbour patch (the largest label among its 8 neighbours)
    near = ndimage.maximum_filter(lab, size=3)
    b_lab = near[border]
    total = np.bincount(b_lab, minlength=n + 1)
    wound = np.bincount(b_lab, weights=region[border].astype(float), minlength=n + 1)
    size = np.bincount(lab.ravel(), minlength=n + 1)
    ok = (wound >= total / 3.0) & (wound > 0) & (size >= min_px)
    ok[0] = False
    ok[edge] = False
    return ok[lab]


def _refine_rim(rim_uv, grid, region, step, cfg) -> np.ndarray:
    """The colour rim located at half contrast (``rim.refine_half_way``) of the colour
    difference from the periwound skin's median colour, in linear-RGB chromaticity: shading
    (the bed's walls and the rim's rounded edge are lit at grazing angles) scales all three
    channels and leaves chromaticity alone, where it moves CIELAB chroma below the class
    thresholds."""
    from scipy import ndimage

    from surfcli.measure import rim as rimlib
    from surfcli.measure.planview import fill_nearest

    dist = ndimage.distance_transform_edt(~region) * grid.px
    ring = grid.seen & (grid.cls == 0) & (dist >= cfg.ring_inner_mm / 1000) & \
        (dist <= cfg.ring_outer_mm / 1000)
    if ring.sum() < 20:
        return rim_uv
    skin_lab = np.median(grid.values[ring], axis=0)
    F = np.linalg.norm(grid.values - skin_lab, axis=2)
    known = np.isfinite(F)
    F = fill_nearest(np.where(known, F, 0.0), known)
    out = rimlib.refine_half_way(rim_uv, F, grid.u0, grid.v0, grid.px, min_contrast=0.02)
    return rimlib.resample_closed(out, step)


def _ring_above(skin: np.ndarray, wpts: np.ndarray, inner: float, outer: float) -> np.ndarray:
    """The periwound ring when the wound points seen are a deep bed with no skin near them
    in 3D (a narrow opening over a deep cavity): skin points within ``inner``..``outer`` of
    the patch in the plane of the patch's own best fit, above it."""
    from scipy.spatial import cKDTree

    c = wpts.mean(axis=0)
    _, _, vt = np.linalg.svd(wpts - c, full_matrices=False)
    n = vt[2]
    w2 = (wpts - c) @ vt[:2].T
    s2 = (skin - c) @ vt[:2].T
    d, _ = cKDTree(w2).query(s2, distance_upper_bound=outer + 1e-3, workers=cores.scipy_workers())
    hs = (skin - c) @ n
    for sign in (1.0, -1.0):   # the skin lies above the bed: try both sides of the plane
        sel = (d >= inner) & (d <= outer) & (sign * hs > 0.002)
        if sel.sum() >= 50:
            return skin[sel]
    return skin[:0]


def _oriented(frame, ring_pts: np.ndarray, wound_pts: np.ndarray):
    """``frame`` with its normal out of the body: the wound lies below the skin around it.
    On a convex limb the periwound ring's plane lies below a shallow wound's centre, so the
    test is against a quadratic surface fitted to the ring (its curvature), not the plane."""
    from surfcli.measure.planview import PlanFrame

    r = frame.to_uvh(ring_pts)
    w = frame.to_uvh(wound_pts)

    def design(q):
        u, v = q[:, 0], q[:, 1]
        return np.column_stack((np.ones_like(u), u, v, u * u, u * v, v * v))

    coef, *_ = np.linalg.lstsq(design(r), r[:, 2], rcond=None)
    if np.mean(w[:, 2] - design(w) @ coef) <= 0:
        return frame
    return PlanFrame(frame.origin, frame.e1, -frame.e2, -frame.n)


class BedTriangles(NamedTuple):
    """The bed area's triangles: ``tri`` (k, 3, 3) in the wound frame (u, v, h), ``area``
    (k,) their areas, ``gap`` (k,) the unrecorded share of each, ``scale`` the factor that
    makes their plan area the rim's; ``delaunay`` the plan triangulation they are taken from
    and ``kept`` the indices of its simplices that they are."""
    tri: np.ndarray
    area: np.ndarray
    gap: np.ndarray
    scale: float
    delaunay: object
    kept: np.ndarray

    @property
    def area_m2(self) -> float:
        """The bed area: the triangles' areas, scaled to the rim's plan area."""
        return float(self.area.sum() * self.scale)

    @property
    def bridged_m2(self) -> float:
        """The part of it over unrecorded surface (``bridged_m2`` of measure.json)."""
        return float((self.area * self.gap).sum() * self.scale)


def _bed_triangles(uvh, grid, mask, region, A_plan, sigma_h, spacing) -> BedTriangles | None:
    """The triangles of the recorded surface inside the rim: the plan view's top points (each
    pixel's own, at its recorded position) triangulated in the plane (Delaunay) and lifted
    to their heights; the triangles with a vertex inside the rim are summed. A steep
    wall's points are the tops of their pixels along the rim, so the triangles between them
    and the bed span the wall (a height field smoothed or sampled on the pixel grid would
    lose it). Unseen plan area inside the rim counts at the seen part's area ratio.

    The tops are first raised to their upper envelope: each takes the highest top within
    1.5 spacings in the plan. On a near-vertical wall the pixels' tops are points at any
    height of the wall (which of the wall's points falls in which pixel is the sampling's
    chance), and the triangles between them fold up and down the wall into a saw-tooth
    (+26 % on the pressure ulcer's 3 cm walls); raised, a wall's pixels carry its top edge
    and the triangles from it to the bed span the wall once. Elsewhere the envelope shifts
    a slope sideways by at most 1.5 spacings, which leaves its area. The heights are then
    averaged over neighbours within 2.5 point spacings whose height differs by less than 3
    ``sigma_h`` (the skin model's residual) plus a 45 degree slope, twice: the sensor's
    noise would otherwise add its roughness to the area (+18 % for 0.2 mm noise at 0.5 mm
    spacing), and a wall's step is kept."""
    from scipy.spatial import Delaunay, cKDTree

    sel = region & (grid.top_index >= 0)
    p = uvh[grid.top_index[sel]].copy()
    if len(p) < 3:
        return None
    # the upper envelope: each top takes the highest top within 1.5 spacings (a wall's
    # pixel whose own top is a point part-way down the wall joins the wall's top)
    pr = cKDTree(p[:, :2]).query_pairs(1.5 * spacing, output_type="ndarray")
    if len(pr):
        hz = p[:, 2].copy()
        np.maximum.at(hz, pr[:, 0], p[pr[:, 1], 2])
        np.maximum.at(hz, pr[:, 1], p[pr[:, 0], 2])
        p[:, 2] = hz
    pairs = cKDTree(p[:, :2]).query_pairs(2.5 * spacing, output_type="ndarray")
    if len(pairs) and sigma_h > 1e-3 * spacing:     # noise to average
        i, j = pairs[:, 0], pairs[:, 1]
        ok = np.abs(p[i, 2] - p[j, 2]) < 3 * sigma_h + 2.5 * spacing   # up to 45 deg slopes
        i, j = i[ok], j[ok]
        n = len(p)
        cnt = 1 + np.bincount(i, minlength=n) + np.bincount(j, minlength=n)
        for _ in range(2):
            p[:, 2] = (p[:, 2] + np.bincount(i, p[j, 2], n) + np.bincount(j, p[i, 2], n)) / cnt
    dl = Delaunay(p[:, :2])
    tri = dl.simplices
    iu, iv, inside = grid.pixel_of(p[:, :2])
    vin = inside & mask[iu, iv]
    kept = np.flatnonzero(vin[tri].any(axis=1))
    t = p[tri[kept]]   # a wall's triangles reach from the bed to the rim
    area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
    # plan area of the kept triangles vs the rim's: long triangles over unseen gaps count
    # too, so scale to the plan area of the rim's pixels that were seen
    tp = t[:, :, :2]
    plan = 0.5 * np.abs((tp[:, 1, 0] - tp[:, 0, 0]) * (tp[:, 2, 1] - tp[:, 0, 1])
                        - (tp[:, 1, 1] - tp[:, 0, 1]) * (tp[:, 2, 0] - tp[:, 0, 0]))
    scale = A_plan / max(plan.sum(), 1e-12)
    # surface farther than two spacings from every recorded point was not recorded (an
    # unseen wall, the mouth of an undercut); a seen wall's points lie along its triangles
    # (only their tops are vertices). The unrecorded share of a triangle is that of its
    # centre, or for a triangle longer than two spacings (one that spans from a lip to
    # the floor below it, partly along the recorded lip) that of 12 points of the
    # barycentric lattice of step 1/4 on it
    tree = cKDTree(uvh)
    d, _ = tree.query(t.mean(axis=1), workers=cores.scipy_workers())
    gap = (d > 2 * spacing).astype(float)
    edge = np.linalg.norm(t - np.roll(t, 1, axis=1), axis=2).max(axis=1)
    long = edge > 2 * spacing
    if long.any():
        ij = [(i, j) for i in range(5) for j in range(5 - i)]
        W = np.array([(i / 4, j / 4, 1 - (i + j) / 4) for i, j in ij
                      if max(i, j, 4 - i - j) < 4])                  # the 12 non-vertices
        S = np.einsum("wk,nkd->nwd", W, t[long])
        ds, _ = tree.query(S.reshape(-1, 3), workers=cores.scipy_workers())
        gap[long] = np.mean(ds.reshape(len(S), -1) > 2 * spacing, axis=1)
    return BedTriangles(t, area, gap, float(scale), dl, kept)


def _skin_on_region(skin, grid, region) -> np.ndarray:
    """The skin model on the pixels of ``region`` (NaN elsewhere): evaluated on a lattice
    of at most 1 mm over the region's box and interpolated by cubic splines (a spline's
    evaluation costs its centres per point; the skin is smooth at 1 mm)."""
    from scipy.ndimage import map_coordinates

    iu, iv = np.nonzero(region)
    k = max(1, int(np.floor(1e-3 / grid.px)))
    i0, j0 = max(iu.min() - 2 * k, 0), max(iv.min() - 2 * k, 0)
    i1, j1 = iu.max() + 2 * k, iv.max() + 2 * k
    ci = np.arange(i0, i1 + k, k)
    cj = np.arange(j0, j1 + k, k)
    CI, CJ = np.meshgrid(ci, cj, indexing="ij")
    uv = np.column_stack((grid.u0 + (CI.ravel() + 0.5) * grid.px,
                          grid.v0 + (CJ.ravel() + 0.5) * grid.px))
    coarse = skin(uv).reshape(CI.shape)
    out = np.full(grid.shape, np.nan)
    out[iu, iv] = map_coordinates(coarse, [(iu - i0) / k, (iv - j0) / k], order=3,
                                  mode="nearest")
    return out


def _chromaticity(colors: np.ndarray) -> np.ndarray:
    """(n, 3) uint8 sRGB -> (n, 2) linear-RGB chromaticity (r, g shares of r + g + b)."""
    c = colors.astype(np.float32) / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    tot = np.maximum(lin.sum(axis=1, keepdims=True), 1e-4)
    return (lin / tot)[:, :2]


def _length_width(rim_xyz: np.ndarray, vt: np.ndarray, body_axis) -> tuple[float, float, bool]:
    """Length and width of the rim in its best-fit plane (rows of ``vt``): the longest
    extent (or the extent along ``body_axis``) and the extent perpendicular to it."""
    from scipy.spatial import ConvexHull

    q = (rim_xyz - rim_xyz.mean(axis=0)) @ vt[:2].T
    if body_axis is not None:
        a = np.asarray(body_axis, float) @ vt[:2].T
        d = a / np.linalg.norm(a)
    else:
        hull = q[ConvexHull(q).vertices]
        diff = hull[:, None, :] - hull[None, :, :]
        dist = np.einsum("ijk,ijk->ij", diff, diff)
        i, j = np.unravel_index(np.argmax(dist), dist.shape)
        d = (hull[i] - hull[j]) / np.sqrt(dist[i, j])
    perp = np.array([-d[1], d[0]])
    along, across = q @ d, q @ perp
    return (float(along.max() - along.min()), float(across.max() - across.min()),
            body_axis is not None)


def _disk(r: int) -> np.ndarray:
    y, x = np.mgrid[-r:r + 1, -r:r + 1]
    return x * x + y * y <= r * r
