"""Candidate views from unknown space (not in Filko): a voxel map of the volume of interest
with free / occupied / unknown cells carved by the recordings' rays, hypotheses at the
frontier between free and unknown space, and views scored by the unknown cells they can see.

Why: Filko's hypotheses come from the recorded surface (frontier points, DPlanes at depth
jumps). On a cavity whose walls overhang its opening, one view down the opening records a
surface of uniform density (no frontier) whose depth jumps face the camera that saw them,
so nothing represents the walls under the rim and the loop stops after one view. The cells
under the rim are never crossed by a ray: they stay unknown, and a view whose lines of sight
reach them through the opening is what the next recording needs (the volumetric
information-gain idea of NBV planning in general; here only the count of unknown cells
reached, no probabilistic occupancy).

The map is a grid over the volume of interest grown laterally by ``margin_m`` (what lies
under the rim is outside a box of the opening). A ray from the camera centre to each
recorded point (every ``ray_stride_px``-th pixel) marks the cells it crosses before the
point free and the point's cell occupied (occupied wins). Frontier cells: free cells with an
unknown 6-neighbour. Candidate views: for the largest frontier clusters, a hemisphere of
directions about the scene's up axis at d_rec, aimed at the cluster's centre. Gain of a
view: the unknown cells next to the frontier inside its frustum whose line of sight from the
camera centre is free of what is known (``occlusion.KnownScene``: the support, the fused
model, the collider's patient surface), i.e. the unknown cells its rays reach before an
occupied one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from surfcli.nbv.voi import OrientedBox, camera_looking_along

UNKNOWN, FREE, OCCUPIED = 0, 1, 2


@dataclass
class UnknownSpaceConfig:
    """Unknown-space candidate views (``surfcli/nbv/unknown_space.py``)."""

    enabled: bool = False
    """Plan from unknown space when Filko's hypotheses give no view (they stop the loop);
    off by default (measured in docs/nbv.md)."""
    voxel_m: float = 0.003
    """Cell size of the map."""
    margin_m: float = 0.03
    """Lateral growth of the volume of interest for the map (undermining and overhang reach
    under the rim, clinically up to a few cm)."""
    ray_stride_px: int = 3
    """Pixel stride of the carving rays."""
    clusters: int = 4
    """Frontier clusters that get candidate views (largest first)."""
    polar_deg: tuple[float, ...] = (0.0, 15.0, 30.0, 45.0, 60.0)
    """Candidate view directions: polar angles from the scene's up axis."""
    azimuths: int = 12
    max_target_cells: int = 3000
    """Unknown cells next to the frontier scored per view (a seeded subset beyond this)."""
    min_gain_cells: int = 30
    """A view that reaches fewer unknown cells is not taken (the volume is as known as this
    method can make it)."""


class VoxelMap:
    """Free / occupied / unknown cells over an oriented box (base frame)."""

    def __init__(self, box: OrientedBox, voxel_m: float):
        self.box = box
        self.voxel = float(voxel_m)
        self.shape = tuple(int(n) for n in np.maximum(np.ceil(2 * box.half_size / voxel_m),
                                                      1).astype(int))
        self.state = np.zeros(self.shape, np.int8)

    def _index(self, local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ijk = np.floor((local + self.box.half_size) / self.voxel).astype(np.int64)
        ok = np.all((ijk >= 0) & (ijk < np.array(self.shape)), axis=1)
        return ijk, ok

    def centres(self, ijk: np.ndarray) -> np.ndarray:
        """Base-frame centres of cells (n, 3) int."""
        loc = (np.asarray(ijk) + 0.5) * self.voxel - self.box.half_size
        return self.box.centre + loc @ self.box.axes.T

    def integrate(self, origin: np.ndarray, points: np.ndarray, chunk: int = 4096) -> None:
        """Carve the rays ``origin`` -> ``points`` (n, 3) base frame: cells crossed before a
        point free, the point's cell occupied."""
        o = self.box.local(np.asarray(origin, float)[None])[0]
        P = self.box.local(points)
        h = self.box.half_size
        occ_ijk, ok = self._index(P)
        step = self.voxel / 2
        for s in range(0, len(P), chunk):
            p = P[s:s + chunk]
            d = p - o
            L = np.linalg.norm(d, axis=1)
            # the part of each ray inside the box (slab test), ending a cell before the point
            with np.errstate(divide="ignore", invalid="ignore"):
                t1, t2 = (-h - o) / d, (h - o) / d
            t_in = np.nanmax(np.minimum(t1, t2), axis=1).clip(0, None)
            t_out = np.minimum(np.nanmin(np.maximum(t1, t2), axis=1),
                               1.0 - self.voxel / np.maximum(L, 1e-9))
            keep = t_out > t_in
            if not keep.any():
                continue
            p, d, L, t_in, t_out = p[keep], d[keep], L[keep], t_in[keep], t_out[keep]
            n = np.ceil((t_out - t_in) * L / step).astype(np.int64) + 1
            ray = np.repeat(np.arange(len(p)), n)
            first = np.repeat(np.cumsum(n) - n, n)
            k = np.arange(len(ray)) - first
            t = t_in[ray] + np.minimum(k * step / L[ray], t_out[ray] - t_in[ray])
            q = o + t[:, None] * d[ray]
            ijk, inside = self._index(q)
            ijk = ijk[inside]
            self.state[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = np.maximum(
                self.state[ijk[:, 0], ijk[:, 1], ijk[:, 2]], FREE)
        oi = occ_ijk[ok]
        self.state[oi[:, 0], oi[:, 1], oi[:, 2]] = OCCUPIED

    def frontier(self) -> np.ndarray:
        """(n, 3) int: free cells with an unknown 6-neighbour (inside the grid)."""
        return np.argwhere((self.state == FREE) & _next_to(self.state == UNKNOWN))

    def unknown_near_frontier(self) -> np.ndarray:
        """(n, 3) int: unknown cells with a free 6-neighbour and no occupied one (what the
        next view should see: space beyond the free space's border, e.g. under a rim; an
        unknown cell next to a recorded surface is most likely the tissue behind it)."""
        return np.argwhere((self.state == UNKNOWN) & _next_to(self.state == FREE)
                           & ~_next_to(self.state == OCCUPIED))

    def counts(self) -> dict:
        return {name: int(np.count_nonzero(self.state == v))
                for name, v in (("unknown", UNKNOWN), ("free", FREE), ("occupied", OCCUPIED))}


def _next_to(mask: np.ndarray) -> np.ndarray:
    """Cells with a 6-neighbour in ``mask``."""
    out = np.zeros_like(mask)
    for ax in range(3):
        sl_a = [slice(None)] * 3
        sl_b = [slice(None)] * 3
        sl_a[ax], sl_b[ax] = slice(1, None), slice(None, -1)
        out[tuple(sl_a)] |= mask[tuple(sl_b)]
        out[tuple(sl_b)] |= mask[tuple(sl_a)]
    return out


def build_map(frames_and_poses, voi: OrientedBox, config: UnknownSpaceConfig) -> VoxelMap:
    """The map of ``voi`` (grown by ``margin_m`` laterally) from (frame, base_T_cam) pairs."""
    c = config
    half = voi.half_size.copy()
    half[:2] += c.margin_m
    vm = VoxelMap(OrientedBox(voi.centre, voi.axes, half), c.voxel_m)
    for f, T in frames_and_poses:
        d = np.asarray(f.depth_m, float)[::c.ray_stride_px, ::c.ray_stride_px]
        v, u = np.nonzero(d > 0)
        z = d[v, u]
        x = (u * c.ray_stride_px - f.K[0, 2]) * z / f.K[0, 0]
        y = (v * c.ray_stride_px - f.K[1, 2]) * z / f.K[1, 1]
        P = np.column_stack((x, y, z)) @ T[:3, :3].T + T[:3, 3]
        vm.integrate(T[:3, 3], P)
    return vm


def frontier_clusters(vm: VoxelMap, k: int) -> list[tuple[np.ndarray, int]]:
    """Connected frontier components (26-connected), largest first: (centre (3,) base frame,
    cells) for the ``k`` largest."""
    from scipy import ndimage

    mask = np.zeros(vm.shape, bool)
    f = vm.frontier()
    if not len(f):
        return []
    mask[f[:, 0], f[:, 1], f[:, 2]] = True
    lab, n = ndimage.label(mask, structure=np.ones((3, 3, 3), bool))
    sizes = np.bincount(lab[mask])
    order = np.argsort(-sizes[1:], kind="stable")[:k] + 1
    out = []
    for lbl in order:
        ijk = np.argwhere(lab == lbl)
        out.append((vm.centres(ijk).mean(axis=0), int(len(ijk))))
    return out


def candidate_views(targets: np.ndarray, up: np.ndarray, distance_m: float,
                    config: UnknownSpaceConfig) -> tuple[np.ndarray, np.ndarray]:
    """(m, 4, 4) poses at ``distance_m`` from each target (t, 3), on ``polar_deg`` x
    ``azimuths`` directions about ``up``, aimed at it; and (m,) the target index."""
    up = np.asarray(up, float) / np.linalg.norm(up)
    a = np.cross(up, [1.0, 0, 0]) if abs(up[0]) < 0.9 else np.cross(up, [0, 1.0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    dirs = [up]
    for p in np.radians([x for x in config.polar_deg if x > 0]):
        for az in np.linspace(0, 2 * np.pi, config.azimuths, endpoint=False):
            dirs.append(np.cos(p) * up + np.sin(p) * (np.cos(az) * a + np.sin(az) * b))
    D = np.array(dirs)
    T, idx = [], []
    for i, t in enumerate(np.asarray(targets, float).reshape(-1, 3)):
        T.append(camera_looking_along(t + distance_m * D, -D))
        idx.append(np.full(len(D), i))
    return np.concatenate(T), np.concatenate(idx)


def unknown_gain(base_T_cam: np.ndarray, cells: np.ndarray, cam, known=None,
                 end_tolerance_m: float = 0.0, chunk: int = 64) -> np.ndarray:
    """(h,) int: cells (n, 3) base frame inside each pose's frustum whose line of sight
    from the camera centre ``known`` does not block (``KnownScene.occluded``; a hit closer
    than ``end_tolerance_m`` to the cell does not count: the cell's own half-width)."""
    return unknown_seen(base_T_cam, cells, cam, known, end_tolerance_m, chunk).sum(axis=1)


def unknown_seen(base_T_cam: np.ndarray, cells: np.ndarray, cam, known=None,
                 end_tolerance_m: float = 0.0, chunk: int = 64) -> np.ndarray:
    """(h, n) bool: which of the cells (n, 3) each pose reaches (``unknown_gain``)."""
    T = np.asarray(base_T_cam, float).reshape(-1, 4, 4)
    cells = np.asarray(cells, float).reshape(-1, 3)
    out = np.zeros((len(T), len(cells)), bool)
    if not len(cells):
        return out
    fx, fy, cx, cy = cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]
    for s in range(0, len(T), chunk):
        Ts = T[s:s + chunk]
        # camera coordinates (h, n, 3); a cell has no surface normal, so frustum and range
        # only (no incidence test)
        q = np.einsum("hji,hnj->hni", Ts[:, :3, :3], cells[None] - Ts[:, None, :3, 3])
        z = q[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u, v = fx * q[..., 0] / z + cx, fy * q[..., 1] / z + cy
        vis = (z >= cam.min_range_m) & (z <= cam.max_range_m) & (u >= 0) & (u < cam.width) \
            & (v >= 0) & (v < cam.height)
        if known is not None:
            vis = known.filter_visible(Ts, cells, vis, end_tolerance_m)
        out[s:s + chunk] = vis
    return out


@dataclass
class UnseenConfig:
    """The check at the end of a run of what the recordings left unseen (``unseen_audit``).
    Not in the paper: Filko's loop ends when no hypothesis is left, which on a wound whose
    walls overhang its opening happens after the first view with most of the wall unseen."""

    enabled: bool = True
    max_unseen_depth_mm: float = 2.0
    """A run is reported incomplete when the unseen space at the border of the free space
    in its volume of interest, spread over the volume's opening (its lateral area), is
    thicker than this: a volume in cm^3 alone would grow with the wound's size. Measured
    (UR5e + phoxi-m, 3 mm cells, docs/nbv.md "Completeness"): the venous ulcer after its one
    view 0.24-1.2 cm^3, the undercut wound after its one view ~11 cm^3."""
    min_bed_seen: float = 0.98
    """A run is reported incomplete when less than this share of the wound bed inside the
    rim was seen, computed on the fused model as ``surfcli measure`` computes it
    (``measure.wound.WoundBed.seen_share``), and the rim's share recorded likewise
    (``rim_seen_share``); ``measure`` calls the scan incomplete by the same threshold
    (``MeasureConfig.min_seen_bed``)."""
    bed_views: bool = True
    """When the bed's (or rim's) seen share is below ``min_bed_seen`` where the loop would
    stop, plan views aimed at the unseen bed (``loop._plan_bed``) within ``max_views``;
    False: only report it."""


def unseen_audit(frames_and_poses, voi: OrientedBox, config: UnknownSpaceConfig, cam,
                 known, reach, up: np.ndarray, distance_m: float, seed: int = 0,
                 reach_above_mm: float | None = None) -> dict:
    """What the recordings left unseen in the volume of interest, and whether the arm could
    see it: the map of ``voi`` itself (no lateral margin), its unknown cells beside free
    space (``VoxelMap.unknown_near_frontier``: space beyond what the rays crossed, e.g. under
    a rim), and, over the candidate views about its frontier clusters that ``reach``
    accepts (``candidate_views``), which of those cells any view's lines of sight reach
    past the known surfaces (``unknown_seen``). With ``reach_above_mm`` the reach part runs
    only when the unseen depth exceeds it (``reachable_share`` None otherwise: the run is
    complete and the views are not needed). JSON-able."""
    from dataclasses import replace

    c = replace(config, margin_m=0.0)
    vm = build_map(frames_and_poses, voi, c)
    cells = vm.unknown_near_frontier()
    area = 4.0 * float(voi.half_size[0] * voi.half_size[1])
    vol = len(cells) * c.voxel_m ** 3
    out = {"voxel_m": c.voxel_m, "cells": int(len(cells)),
           "volume_cm3": round(vol * 1e6, 3), "opening_cm2": round(area * 1e4, 2),
           "unseen_depth_mm": round(1000 * vol / max(area, 1e-12), 3), "counts": vm.counts(),
           "views_checked": 0, "reachable_cells": 0, "reachable_share": None}
    if not len(cells) or (reach_above_mm is not None
                          and out["unseen_depth_mm"] <= reach_above_mm):
        return out
    if len(cells) > c.max_target_cells:
        rng = np.random.default_rng(seed)
        cells = cells[np.sort(rng.choice(len(cells), c.max_target_cells, replace=False))]
    clusters = frontier_clusters(vm, c.clusters)
    if not clusters:
        return out
    T, _ = candidate_views(np.array([x for x, _ in clusters]), up, distance_m, c)
    ok, _ = reach.check(T)
    T = T[np.asarray(ok, bool)]
    out["views_checked"] = int(len(T))
    if len(T):
        seen = unknown_seen(T, vm.centres(cells), cam, known).any(axis=0)
        out["reachable_cells"] = int(round(seen.mean() * out["cells"]))
        out["reachable_share"] = round(float(seen.mean()), 4)
    else:
        out["reachable_share"] = 0.0
    return out
