"""Point classification (Filko §5.4): edge points on the depth image (Algorithm 1) and core,
outlier and frontier points by surface density (Algorithm 2), kept across cycles.

Classes: ``CORE`` (>= ``min_neighbours`` points within ``radius_m``), ``OUTLIER`` (fewer),
``FRONTIER`` (core points with an outlier in their neighbourhood, re-found every cycle),
``EDGE`` (a depth jump above 15 mm to one of the 8 neighbouring pixels).

Alg. 2's neighbours are counted on a cell grid by default (``DensityGrid``: vectorised, 20-50x
faster than a tree query per point on 1M points; ``ClassifyConfig.density = 'kdtree'``
counts the exact ball).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from surfcli import cores
from surfcli.nbv._blas import one_blas_thread

CORE, OUTLIER, FRONTIER, EDGE = 0, 1, 2, 3
CLASS_NAMES = {CORE: "core", OUTLIER: "outlier", FRONTIER: "frontier", EDGE: "edge"}

_N8 = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


@dataclass
class ClassifyConfig:
    """Algorithms 1 and 2 (Filko §5.4)."""

    edge_threshold_m: float = 0.015
    """Alg. 1 d_thr: depth jump to a neighbour that makes an edge (15 mm, §5.4)."""
    edge_gap_px: int = 3
    """Alg. 1 on missing depth (0): the paper compares with the raw neighbour value. Here an
    invalid neighbour is stepped over, up to this many pixels along the same direction, to
    the next valid one; a hole at least this wide counts as a discontinuity. Isolated
    dropouts (a glossy wound bed) would otherwise each make an edge."""
    radius_m: float = 0.002
    """Alg. 2 r: density neighbourhood radius (2 mm, §5.4)."""
    min_neighbours: int = 60
    """Alg. 2 n_thr: points required within ``radius_m`` (60, §5.4), at the PhoXi M's full
    resolution (2064 x 1544). ``scaled_min_neighbours`` adapts it to other samplings."""
    density: str = "grid"
    """How Alg. 2 counts the points within r: ``grid`` (``DensityGrid``: cells of
    r / ``cells_per_radius``, the ball replaced by the cells whose centres lie within r of
    the point's cell centre; vectorised, ~0.3 s for 1M points) or ``kdtree`` (the exact
    ball, a bounded k-NN query per point, ~6 s for 1M points on 2 cores). docs/nbv.md
    (Speed) gives how far the two agree."""
    cells_per_radius: int = 2
    """Grid cells per r (2: 1 mm cells for r = 2 mm; the 33-cell digital ball has a volume
    of 33 mm^3, the ball 33.5 mm^3)."""


def scaled_min_neighbours(n_paper: int, f_px: float, distance_m: float,
                          f_ref_px: float = 2345.0, distance_ref_m: float = 0.65) -> int:
    """``n_thr`` for a sensor sampling the surface differently from Filko's PhoXi M.

    60 points in a 2 mm disc is a density of 4.8 points/mm^2, what the PhoXi M gives at
    2064 x 1544 (f = 1032 / tan(23.75 deg) = 2345 px) near 650 mm. The density of a frontal view falls with the square
    of the pixel footprint ``distance / f``; the threshold is scaled by the same factor, so
    "dense" still means "as dense as one good frontal view" (a choice: at 1032 x 772, 60
    would make every point of a single view an outlier).
    """
    s = (f_px / distance_m) ** 2 / (f_ref_px / distance_ref_m) ** 2
    return max(3, int(round(n_paper * s)))


def detect_edge_pixels(depth_m: np.ndarray, mask: np.ndarray | None = None,
                       threshold_m: float = 0.015, gap_px: int = 3) -> np.ndarray:
    """Algorithm 1 on a whole depth image, vectorised.

    Parameters
    ----------
    depth_m : (h, w) float
        0 = no measurement.
    mask : (h, w) bool, optional
        The pixels to classify (I_BB: those whose points lie in the volume of interest).
    threshold_m : float
        d_thr.
    gap_px : int
        Invalid neighbours are stepped over up to ``gap_px`` pixels (see ``ClassifyConfig``).

    Returns
    -------
    (h, w) bool: edge pixels (valid, in ``mask``, with a jump above ``threshold_m`` to one
    of the 8 neighbours, or a hole of at least ``gap_px`` pixels next to them).
    """
    D = np.asarray(depth_m, np.float32)
    if D.ndim != 2:
        raise ValueError(f"depth_m must be (h, w), got {D.shape}")
    h, w = D.shape
    valid = D > 0
    todo = valid if mask is None else valid & mask
    edge = np.zeros((h, w), bool)
    if not todo.any():
        return edge
    # work on the bounding rectangle of the pixels to classify (plus the gap)
    vs, us = np.nonzero(todo)
    g = max(1, gap_px)
    v0, v1 = max(vs.min() - g, 0), min(vs.max() + g + 1, h)
    u0, u1 = max(us.min() - g, 0), min(us.max() + g + 1, w)
    sub = D[v0:v1, u0:u1]
    P = np.pad(sub, g, constant_values=-1.0)  # -1: outside the image, never an edge
    H, W = sub.shape
    centre = sub
    out = np.zeros_like(sub, bool)
    for dv, du in _N8:
        found = np.zeros_like(sub, bool)
        for k in range(1, g + 1):
            nb = P[g + k * dv:g + k * dv + H, g + k * du:g + k * du + W]
            hit = (nb > 0) & ~found
            out |= hit & (np.abs(centre - nb) > threshold_m)
            found |= hit | (nb < 0)  # stop at the first valid pixel or at the border
        # every step invalid (a hole at least g wide), inside the image
        if gap_px > 0:
            out |= ~found
    edge[v0:v1, u0:u1] = out
    return edge & todo


@dataclass
class PointClasses:
    """The classified analysis cloud, kept across cycles (Alg. 2's C, O, E lists).

    Attributes
    ----------
    points : (n, 3) float64
        Every point of the aligned recordings near the volume of interest (base frame).
    recording : (n,) int32
        Which recording each point came from.
    in_voi : (n,) bool
        Inside the volume of interest (only these are classified).
    label : (n,) int8
        ``CORE``, ``OUTLIER`` or ``EDGE`` for points in the volume; -1 outside.
    frontier : (n,) bool
        This cycle's frontier points (a subset of the core ones).
    """

    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    recording: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    in_voi: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    label: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int8))
    frontier: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    def classes(self) -> np.ndarray:
        """(n,) int8 with ``FRONTIER`` applied over ``label``."""
        c = self.label.copy()
        c[self.frontier] = FRONTIER
        return c

    def counts(self) -> dict[str, int]:
        c = self.classes()[self.in_voi]
        return {CLASS_NAMES[k]: int(np.sum(c == k)) for k in CLASS_NAMES}

    def moved(self, corrections: np.ndarray) -> None:
        """Apply per-recording rigid corrections (k, 4, 4) after a re-alignment."""
        for r, T in enumerate(corrections):
            m = self.recording == r
            if m.any():
                self.points[m] = self.points[m] @ T[:3, :3].T + T[:3, 3]


class DensityGrid:
    """Alg. 2's neighbour counts on a cell grid, vectorised (no tree, no per-point query).

    The points are binned into cubic cells of side ``h = radius / R`` (R =
    ``cells_per_radius``); the ball of radius r about a point is replaced by the *digital
    ball*: the cells whose centres lie within r (R cells) of the centre of the point's own
    cell (33 cells for R = 2). Every point of a cell gets the same count. A counted point
    lies within r + sqrt(3) h of the point, and every point within r - sqrt(3) h is counted;
    docs/nbv.md (Speed) gives how often the classes agree with the exact ball's.

    Layout: cells are grouped in blocks of R x R x R (a block is r wide), so the digital
    ball of any cell lies inside the 3 x 3 x 3 blocks around its own. Blocks are numbered
    through a dense table over the bounding box (or, for a huge box, a sorted key array
    and binary searches); each block keeps the indices of its 27 neighbours; the ball sums
    of all R^3 cells of a block are one product of its (27 R^3)-vector of neighbourhood
    cell counts with a fixed 0/1 matrix.

    Parameters
    ----------
    points : (n, 3) float
    radius : float
        r (m).
    cells_per_radius : int
        R.
    max_dense_blocks : int
        Up to this many blocks (of r) in the bounding box, blocks are numbered through a
        dense table (5 bytes a block: 42 MB for 8.4M blocks, e.g. a 0.69 x 0.66 x 0.12 m
        box at r = 2 mm is 6.9M); beyond it through a sort of the block keys. Both give the
        same blocks and counts.
    """

    def __init__(self, points: np.ndarray, radius: float, cells_per_radius: int = 2,
                 max_dense_blocks: int = 1 << 23):
        P = np.asarray(points, np.float64).reshape(-1, 3)
        R = int(max(1, cells_per_radius))
        self.n, self.R, self.R3, self.radius = len(P), R, R ** 3, float(radius)
        self.h = float(radius) / R
        self._W = _ball_weights(R)
        self._lut_j, self._lut_t = _ball_lut(R)
        if self.n == 0:
            self.keys = np.zeros(0, np.int64)
            self.block, self.cell = np.zeros(0, np.int64), np.zeros(0, np.int64)
            self.nb = np.zeros((0, 27), np.int64)
            return
        # per-column reductions (a strided (n, 3) reduction is ~10x slower)
        lo = np.array([P[:, a].min() for a in range(3)])
        span = np.array([P[:, a].max() for a in range(3)]) - lo
        if np.any(span / self.h >= 2 ** 30):
            raise ValueError("point cloud too large for the density grid")
        I = ((P - lo) * (1.0 / self.h)).astype(np.int32)  # cell indices >= 0
        if R & (R - 1) == 0:                              # a power of two: shifts
            B = I >> (R.bit_length() - 1)
            sub = I & (R - 1)
        else:
            B = I // R
            sub = I - B * R
        B += 1                                            # neighbours at -1 stay >= 0
        dims = np.array([int(B[:, a].max()) + 2 for a in range(3)], np.int64)
        if float(np.prod(dims.astype(np.float64))) >= 2.0 ** 62:
            raise ValueError("point cloud too large for the density grid")
        key = (B[:, 0].astype(np.int64) * dims[1] + B[:, 1]) * dims[2] + B[:, 2]
        self.cell = ((sub[:, 0] * R + sub[:, 1]) * R + sub[:, 2]).astype(np.int64)
        nblk = int(np.prod(dims))
        if nblk <= max_dense_blocks:
            # dense block table over the bounding box: no sort
            occ = np.zeros(nblk, bool)
            occ[key] = True
            self.keys = np.flatnonzero(occ)               # (M,) sorted block keys
            ids = np.empty(nblk, np.int32)
            ids[self.keys] = np.arange(len(self.keys), dtype=np.int32)
            self.block = ids[key].astype(np.int64)        # (n,) block of each point
            M = len(self.keys)
            self.nb = np.empty((M, 27), np.int32)         # (M, 27); M = no block there
            for j, (dx, dy, dz) in enumerate(_OFFSETS):
                q = self.keys + ((dx * dims[1] + dy) * dims[2] + dz)
                self.nb[:, j] = np.where(occ[q], ids[q], np.int32(M))
            return
        ibits = max(1, int(self.n - 1).bit_length())
        if float(nblk) < 2.0 ** (62 - ibits):
            # sort (key, index) packed in one int64: a plain sort, ~2x faster than argsort
            packed = np.sort((key << ibits) | np.arange(self.n, dtype=np.int64))
            order = packed & ((1 << ibits) - 1)
            ks = packed >> ibits
        else:
            order = np.argsort(key, kind="stable")
            ks = key[order]
        first = np.empty(self.n, bool)
        first[0] = True
        np.not_equal(ks[1:], ks[:-1], out=first[1:])
        self.keys = ks[first]                             # (M,) sorted block keys
        block = np.empty(self.n, np.int64)
        block[order] = np.cumsum(first) - 1
        self.block = block                                # (n,) block of each point
        self.nb = self._neighbour_blocks(dims)            # (M, 27); M = no block there

    @property
    def n_blocks(self) -> int:
        return len(self.keys)

    def _neighbour_blocks(self, dims: np.ndarray) -> np.ndarray:
        """(M, 27) indices of the 27 blocks around each block (M where there is none), in
        the order of ``_OFFSETS``: one binary search per (dx, dy) column for key - 1; then
        key - 1, key and key + 1 can only be among the next three sorted entries."""
        K = self.keys
        M = len(K)
        Kx = np.append(K, -1)                             # sentinel, never a key
        nb = np.full((M, 27), M, np.int64)
        j = 0
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                q = K + (dx * dims[1] + dy) * dims[2]
                i = np.searchsorted(K, q - 1)
                for dz in (-1, 0, 1):
                    want = q + dz
                    hit = nb[:, j]
                    for s in range(dz + 2):               # want is in i .. i + dz + 1
                        ii = np.minimum(i + s, M)
                        m = Kx[ii] == want
                        hit[m] = ii[m]
                    j += 1
        return nb

    def cell_counts(self, mask: np.ndarray | None = None) -> np.ndarray:
        """(M + 1, R^3) float32 point counts per cell (only the points in ``mask`` (n,)
        bool); the last block row is zero (the missing neighbour). Exact below 2^24."""
        idx = self.block * self.R3 + self.cell
        if mask is not None:
            idx = idx[mask]
        c = np.bincount(idx, minlength=(self.n_blocks + 1) * self.R3)
        return c.astype(np.float32).reshape(-1, self.R3)

    @one_blas_thread()
    def ball_sums(self, C: np.ndarray, chunk: int = 4096) -> np.ndarray:
        """(M, R^3): for every cell, the sum of the cell counts ``C`` (``cell_counts``) over
        its digital ball: each block's gathered (27 R^3) neighbourhood times the
        (27 R^3, R^3) 0/1 ball matrix, in chunks of blocks so that the gathered
        neighbourhoods stay in cache."""
        W = self._W.astype(C.dtype)
        M = self.n_blocks
        out = np.empty((M, self.R3), C.dtype)
        for s in range(0, M, chunk):
            X = C[self.nb[s:s + chunk]].reshape(-1, 27 * self.R3)
            out[s:s + chunk] = X @ W
        return out

    def counts(self, mask: np.ndarray | None = None) -> np.ndarray:
        """(n,) int64: the points (of ``mask``, default all) in each point's digital ball,
        the point itself included."""
        S = self.ball_sums(self.cell_counts(mask))
        return np.rint(S[self.block, self.cell]).astype(np.int64)

    def any_near(self, flag: np.ndarray, query: np.ndarray) -> np.ndarray:
        """(m,) bool for the points ``query`` (indices): does a point with ``flag`` (n,)
        bool lie in their digital ball? The ball is symmetric, so this marks the digital
        balls of the flagged cells (few: outliers) and looks the query cells up."""
        query = np.asarray(query, np.int64)
        if len(query) == 0 or not np.any(flag):
            return np.zeros(len(query), bool)
        fc = np.unique(self.block[flag] * self.R3 + self.cell[flag])
        fb, fs = fc // self.R3, fc % self.R3
        mark = np.zeros((self.n_blocks + 1) * self.R3, bool)
        for o in range(self._lut_j.shape[1]):
            mark[self.nb[fb, self._lut_j[fs, o]] * self.R3 + self._lut_t[fs, o]] = True
        return mark[self.block[query] * self.R3 + self.cell[query]]


_OFFSETS = [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)]


def _ball_lut(R: int) -> tuple[np.ndarray, np.ndarray]:
    """(R^3, b) neighbour block (index into ``_OFFSETS``) and cell of the b cells of the
    digital ball of each cell s of a block (b = 33 for R = 2)."""
    o = np.array([(x, y, z) for x in range(-R, R + 1) for y in range(-R, R + 1)
                  for z in range(-R, R + 1) if x * x + y * y + z * z <= R * R])
    sc = np.array([(x, y, z) for x in range(R) for y in range(R) for z in range(R)])
    g = sc[:, None, :] + o[None]                                       # (R^3, b, 3)
    blk = np.floor_divide(g, R)                                        # -1, 0, 1
    t = g - blk * R
    j = ((blk[..., 0] + 1) * 3 + blk[..., 1] + 1) * 3 + blk[..., 2] + 1
    return j.astype(np.int64), ((t[..., 0] * R + t[..., 1]) * R + t[..., 2]).astype(np.int64)


def _ball_weights(R: int) -> np.ndarray:
    """(27 R^3, R^3) 0/1: cell t of neighbour block j lies in the digital ball of cell s
    (centre distance <= R cells)."""
    sc = np.array([(x, y, z) for x in range(R) for y in range(R) for z in range(R)])
    W = np.zeros((27, R ** 3, R ** 3))
    for j, o in enumerate(_OFFSETS):
        d = np.asarray(o) * R + sc[:, None, :] - sc[None, :, :]       # (t, s, 3)
        W[j] = np.sum(d * d, axis=2) <= R * R
    return W.reshape(27 * R ** 3, R ** 3)


def classify_points(state: PointClasses, new_points: np.ndarray, new_in_voi: np.ndarray,
                    new_edge: np.ndarray, recording: int,
                    config: ClassifyConfig | None = None, tree=None) -> PointClasses:
    """Algorithm 2 (with Algorithm 1's edge labels of the new recording), incrementally.

    Parameters
    ----------
    state : PointClasses
        The classes so far (modified and returned).
    new_points : (m, 3) float
        The new recording's points near the volume (aligned, base frame).
    new_in_voi : (m,) bool
    new_edge : (m,) bool
        Alg. 1 edge points of the new recording (E += DE).
    recording : int
    config : ClassifyConfig
    tree : scipy cKDTree of all points (old and new), optional (``density = 'kdtree'``).

    Notes
    -----
    As in Alg. 2: the new in-volume points that are not edges, together with the old
    outliers, are (re)classified by their neighbour count in the whole cloud; old core
    points stay core; then every core point with an outlier within r becomes frontier (the
    frontier is found anew each cycle, so last cycle's frontier points are core again first).
    An old outlier's count grows with new neighbours; an old core point never turns back.
    Only the new points and the old outliers are (re)classified; their counts are over the
    whole cloud (one ``DensityGrid`` per cycle, O(n)), since the new points change the old
    outliers' counts and a re-alignment moves the old points.
    """
    cfg = config or ClassifyConfig()
    if cfg.density not in ("grid", "kdtree"):
        raise ValueError(f"density must be 'grid' or 'kdtree', got {cfg.density!r}")
    new_points = np.asarray(new_points, np.float64).reshape(-1, 3)
    m = len(new_points)
    n0 = len(state.points)
    lab_new = np.full(m, -1, np.int8)
    lab_new[new_in_voi & new_edge] = EDGE
    state.points = np.concatenate([state.points, new_points])
    state.recording = np.concatenate([state.recording, np.full(m, recording, np.int32)])
    state.in_voi = np.concatenate([state.in_voi, np.asarray(new_in_voi, bool)])
    state.label = np.concatenate([state.label, lab_new])
    old_out = np.flatnonzero(state.label[:n0] == OUTLIER)
    new_pts = n0 + np.flatnonzero(new_in_voi & ~new_edge)
    P = np.concatenate([new_pts, old_out])
    if cfg.density == "grid":
        grid = DensityGrid(state.points, cfg.radius_m, cfg.cells_per_radius)
        if len(P):
            # ">= n_thr neighbours within r", the point itself not counted
            cnt = grid.counts()[P]
            state.label[P] = np.where(cnt >= cfg.min_neighbours + 1, CORE, OUTLIER)
        front = np.zeros(len(state.points), bool)
        core = np.flatnonzero(state.label == CORE)
        front[core[grid.any_near(state.label == OUTLIER, core)]] = True
        state.frontier = front
        return state
    from scipy.spatial import cKDTree

    tree = tree or cKDTree(state.points)
    if len(P):
        # ">= n_thr neighbours within r" (the point itself not counted) is "the
        # (n_thr + 1)-th nearest point, itself included, lies within r": one bounded k-NN
        # query, the same classes as counting the whole ball (query_ball_point) but ~1.8x
        # faster at the PhoXi M's ~80 points per 2 mm ball (bench_nbv)
        k = cfg.min_neighbours + 1
        if k > len(state.points):
            state.label[P] = OUTLIER
        else:
            d, _ = tree.query(state.points[P], k=k, workers=cores.scipy_workers(),
                              distance_upper_bound=np.nextafter(cfg.radius_m, np.inf))
            d = d.reshape(len(P), k)
            state.label[P] = np.where(np.isfinite(d[:, -1]), CORE, OUTLIER)
    state.frontier = _frontier(state, tree, cfg.radius_m)
    return state


def _frontier(state: PointClasses, tree, radius_m: float) -> np.ndarray:
    """Core points in the neighbourhood of an outlier (Alg. 2, last loop), as one batch
    nearest-outlier query per core point (the same set: a core point is frontier iff some
    outlier lies within r of it)."""
    from scipy.spatial import cKDTree

    front = np.zeros(len(state.points), bool)
    out = np.flatnonzero(state.label == OUTLIER)
    core = np.flatnonzero(state.label == CORE)
    if len(out) == 0 or len(core) == 0:
        return front
    d, _ = cKDTree(state.points[out]).query(state.points[core], k=1,
                                             distance_upper_bound=radius_m,
                                             workers=cores.scipy_workers())
    front[core[np.isfinite(d)]] = True
    return front
