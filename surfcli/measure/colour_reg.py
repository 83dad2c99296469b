"""The colour camera's registration offset, estimated from the recording's own views, and the
recording re-coloured with it.

A colour image registered to the depth image with a residual error (an external RGB camera
calibrated to the depth sensor by hand, as Filko's; a factory registration's 1-2 px) gives
each depth pixel the colour of a surface point beside it: at ~0.5 mm per pixel, 2-3 px put
the colour 1-1.5 mm off. Seen from one view the colour boundary is displaced; fused over
views from different directions, whose offsets point different ways on the surface, it is
blurred, and a tissue-class threshold on the blurred colour shrinks the wound (the class
needs the wound's full colour).

The offset is the camera's, the same image shift ``(dx, dy)`` in every view (colour at depth
pixel ``(u, v)`` = the scene's at ``(u + dx, v + dy)``). Where views look from different
directions, only the true shift makes the views agree on a surface point's colour: the
estimate is the integer shift, within ``search`` pixels, that minimises the views'
disagreement (the variance across views of the linear-RGB chromaticity, which shading leaves
alone) on the recorded points seen by at least two views. This is photometric consistency,
the criterion of colour-map optimisation (Zhou & Koltun, "Color map optimization for 3D
reconstruction with consumer depth cameras", SIGGRAPH 2014), reduced to one image shift per
camera. One view, or views that differ by a translation only, cannot tell shifts apart: the
recording keeps its colours then.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from surfcli import cores


@dataclass
class View:
    """One recording: depth (h, w) metres (0 = none), colour (h, w, 3) uint8, intrinsics
    (3, 3) and the pose ``base_T_cam`` (4, 4) the recording was fused with."""

    depth: np.ndarray
    color: np.ndarray
    K: np.ndarray
    base_T_cam: np.ndarray


def _chroma(c: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 sRGB -> (..., 2) linear-RGB chromaticity."""
    x = c.astype(np.float32) / 255.0
    lin = np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)
    tot = np.maximum(lin.sum(axis=-1, keepdims=True), 1e-4)
    return (lin / tot)[..., :2]


def _project(points: np.ndarray, view: View, tol: float):
    """Pixel (iu, iv) of each point in ``view`` and whether the view recorded it (its depth
    pixel within ``tol`` of the point's depth)."""
    T = np.linalg.inv(view.base_T_cam)
    p = points @ T[:3, :3].T + T[:3, 3]
    z = p[:, 2]
    h, w = view.depth.shape
    with np.errstate(divide="ignore", invalid="ignore"):
        u = view.K[0, 0] * p[:, 0] / z + view.K[0, 2]
        v = view.K[1, 1] * p[:, 1] / z + view.K[1, 2]
    ok = (z > 0) & np.isfinite(u) & np.isfinite(v)
    iu = np.where(ok, np.rint(u), -1).astype(np.int64)
    iv = np.where(ok, np.rint(v), -1).astype(np.int64)
    ok &= (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h)
    d = np.zeros(len(points))
    d[ok] = view.depth[iv[ok], iu[ok]]
    ok &= (d > 0) & (np.abs(d - z) <= tol)
    return iu, iv, ok


def _sample(view: View, iu, iv, dx: int, dy: int) -> np.ndarray:
    """The colours the scene has at the points' pixels when the recorded colour image is
    ``(dx, dy)`` off: ``color[v - dy, u - dx]`` (edges clamped)."""
    h, w = view.depth.shape
    return view.color[np.clip(iv - dy, 0, h - 1), np.clip(iu - dx, 0, w - 1)]


@dataclass
class Registration:
    """The estimated offset and how much it improved the views' agreement."""

    offset_px: tuple[int, int]
    disagreement_before: float
    disagreement_after: float
    points: int
    views: int
    applied: bool

    def to_dict(self) -> dict:
        return {"offset_px": list(self.offset_px), "applied": self.applied,
                "disagreement_before": self.disagreement_before,
                "disagreement_after": self.disagreement_after,
                "points_in_two_views": self.points, "views": self.views,
                "method": "integer image shift minimising the variance across views of the "
                          "points' linear-RGB chromaticity"}


def estimate_offset(points: np.ndarray, views: list[View], search: int = 4,
                    tol: float = 0.002, min_gain: float = 0.5, min_points: int = 500,
                    sample: int = 60000, seed: int = 0) -> tuple[Registration, list]:
    """The colour registration offset of ``views`` on ``points`` (k, 3), base frame.

    Returns the ``Registration`` and the per-view projections of the points projected. The
    disagreement is evaluated on a seeded sample of at most ``sample`` of the points seen
    in two views or more, drawn from at most ``4 sample`` points projected. The offset is
    applied (``applied``) when it lowers the disagreement by at least ``min_gain`` (a share
    of the unshifted disagreement) on at least ``min_points`` such points; else the offset
    is (0, 0). The default, a half: the
    re-coloured recording is fused from the stored frames, whose JPEG colour keeps chroma
    at half resolution (4:2:0), a blur that a raw fused colour does not have; the offset is
    corrected when its own blur (the disagreement it removes) is the larger part of the
    views' disagreement, not where the views agree anyway (views from nearly one
    direction, on which the offset is one sideways shift of the colour).
    """
    rng = np.random.default_rng(seed)
    if len(points) > 4 * sample:      # project a seeded subset: most points are seen twice
        points = points[np.sort(rng.choice(len(points), 4 * sample, replace=False))]
    proj = [_project(points, v, tol) for v in views]
    seen = np.sum([ok for _, _, ok in proj], axis=0) if proj else np.zeros(len(points))
    multi = seen >= 2
    n_multi = int(multi.sum())
    if n_multi > sample:
        keep = rng.choice(np.flatnonzero(multi), sample, replace=False)
        multi = np.zeros(len(points), bool)
        multi[keep] = True
    if len(views) < 2 or n_multi < min_points:
        return Registration((0, 0), float("nan"), float("nan"), n_multi, len(views),
                            False), proj
    n_eval = int(multi.sum())
    # per view: its chromaticity image padded by ``search`` (a shifted pixel stays inside),
    # flattened per channel, and the flat index of each evaluated point's pixel in it
    per_view = []
    for view, (iu, iv, ok) in zip(views, proj):
        okm = ok[multi]
        ch = np.pad(_chroma(view.color), ((search, search), (search, search), (0, 0)),
                    mode="edge")
        wp = ch.shape[1]
        base = (iv[multi][okm] + search) * wp + iu[multi][okm] + search
        per_view.append((np.flatnonzero(okm), base, wp, ch[..., 0].ravel(), ch[..., 1].ravel()))

    def disagreement(dx, dy):
        s = np.zeros((n_eval, 2))
        s2 = np.zeros(n_eval)
        cnt = np.zeros(n_eval)
        for pos, base, wp, c0, c1 in per_view:
            k = base - dy * wp - dx
            a0, a1 = c0[k].astype(np.float64), c1[k].astype(np.float64)
            s[pos, 0] += a0
            s[pos, 1] += a1
            s2[pos] += a0 * a0 + a1 * a1
            cnt[pos] += 1
        var = s2 / cnt - np.sum((s / cnt[:, None]) ** 2, axis=1)
        return float(np.mean(var))

    scores = {(dx, dy): disagreement(dx, dy) for dx in range(-search, search + 1)
              for dy in range(-search, search + 1)}
    best = min(scores, key=scores.get)
    before = scores[(0, 0)]
    applied = best != (0, 0) and scores[best] <= (1.0 - min_gain) * before
    off = best if applied else (0, 0)
    return Registration(off, before, scores[off], n_multi, len(views), applied), proj


def recolour(points: np.ndarray, colors: np.ndarray, views: list[View],
             offset: tuple[int, int], voxel: float) -> np.ndarray:
    """(k, 3) uint8: the colours of ``points`` (a voxel-fused cloud of ``views``, voxel edge
    ``voxel``) when the views are fused again with each depth pixel's colour taken
    ``offset`` pixels back (``estimate_offset``): the same fusion (mean colour of the samples
    in a voxel), registered colours. Each point takes the colour of the re-fused voxel
    centre nearest to it within half a voxel; a point without one keeps its colour."""
    from scipy.spatial import cKDTree

    from surfcli.registration.composite import fuse_points

    P, C = [], []
    for view in views:
        v, u = np.nonzero(view.depth > 0)
        z = view.depth[v, u].astype(np.float64)
        K = view.K
        pc = np.column_stack(((u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z))
        T = view.base_T_cam
        P.append(pc @ T[:3, :3].T + T[:3, 3])
        C.append(_sample(view, u, v, *offset))
    out = np.asarray(colors).copy()
    if not P:
        return out
    fused = fuse_points(np.concatenate(P), np.concatenate(C), voxel)
    d, j = cKDTree(fused.points).query(points, distance_upper_bound=0.5 * voxel,
                                       workers=cores.scipy_workers())
    ok = np.isfinite(d)
    out[ok] = fused.colors[j[ok]]
    return out


def read_nbv_views(run) -> list[View]:
    """The NBV recordings of ``run`` (``nbv/cycle_*/recording.npz``) at the poses the final
    cloud was fused with (``nbv/transforms.json``); [] when there are none."""
    import json

    from surfcli.runs import layout
    from surfcli.runs.frames import read_frame

    tpath = run.path(layout.NBV_TRANSFORMS)
    if not tpath.is_file():
        return []
    doc = json.loads(tpath.read_text())
    views = []
    for rec in doc.get("recordings", []):
        f = run.path(layout.nbv_cycle(int(rec["index"]), layout.NBV_CYCLE_RECORDING))
        if not f.is_file():
            continue
        fr = read_frame(f)
        if fr.color is None:
            continue
        views.append(View(fr.depth_m, fr.color, fr.K, np.asarray(rec["base_T_cam"], float)))
    return views


def register_recording(run, points: np.ndarray, colors: np.ndarray, seed: int = 0):
    """The NBV recording's colours (``points``, ``colors``: its final cloud) re-fused from
    its views with the colour camera's estimated registration offset, and the
    ``Registration``; the colours unchanged when the run has fewer than two views or no
    offset improves their agreement (``Registration.applied`` False)."""
    return register_views(points, colors, read_nbv_views(run), _final_voxel(run), seed)


def register_views(points: np.ndarray, colors: np.ndarray, views: list[View], voxel: float,
                   seed: int = 0):
    """``register_recording`` on ``views`` (the recordings as stored, at the poses the
    cloud was fused with, voxel edge ``voxel``): the NBV loop's completeness check calls it
    on its recordings in memory."""
    if len(views) < 2:
        return colors, Registration((0, 0), float("nan"), float("nan"), 0, len(views), False)
    reg, _ = estimate_offset(points, views, seed=seed)
    if reg.applied:
        colors = recolour(points, colors, views, reg.offset_px, voxel)
    return colors, reg


def _final_voxel(run) -> float:
    """The voxel edge the run's NBV final cloud was fused at (its config, else 1 mm)."""
    import json

    try:
        v = float(json.loads(run.config_path("nbv").read_text())["config"]["final_voxel_m"])
    except (OSError, ValueError, KeyError, TypeError):
        return 0.001
    return v if v > 0 else 0.001
