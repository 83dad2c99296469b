"""Hypotheses from frontier points (Filko §5.5, Algorithm 3), and the k-means they use.

A hypothesis is a camera pose ``base_T_cam`` with where it came from: the frontier cluster or
DPlane, its size N_h, and the point it looks at (for the sphere-slice search of §5.6).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from surfcli import cores
from surfcli.geometry.curvature import least_axes
from surfcli.nbv._blas import one_blas_thread
from surfcli.nbv.voi import camera_looking_along


@one_blas_thread()
def kmeans(X: np.ndarray, k: int, seed: int = 0, iterations: int = 50,
           tol: float = 1e-9, max_points: int | None = None
           ) -> tuple[np.ndarray, np.ndarray]:
    """Lloyd's k-means with k-means++ seeding (Arthur & Vassilvitskii 2007), deterministic
    for a seed. scikit-learn is not a dependency; this is the small part of it needed here.

    Parameters
    ----------
    X : (n, d) float
    k : int
        Clusters; clipped to the number of distinct rows.
    max_points : int, optional
        Fit the centres on a seeded random subset of this many rows when there are more
        (at least 8 per cluster are kept), then label every row by its nearest centre (a
        centre no row is nearest to is dropped). None: all rows (the exact Lloyd's).

    Returns
    -------
    centres : (k', d) float64
    labels : (n,) int64
    """
    X = np.asarray(X, np.float64)
    if X.ndim != 2 or len(X) == 0:
        raise ValueError(f"X must be (n >= 1, d), got {X.shape}")
    if max_points is not None and len(X) > max(int(max_points), 8 * k):
        m = max(int(max_points), 8 * int(k))
        sub = np.random.default_rng(seed).choice(len(X), m, replace=False)
        C, _ = kmeans(X[np.sort(sub)], k, seed, iterations, tol)
        x2 = np.sum(X * X, axis=1)[:, None]
        C = _means(X, _nearest(X, C, x2), C)  # one Lloyd update on all rows
        labels = _nearest(X, C, x2)
        keep = np.bincount(labels, minlength=len(C)) > 0
        remap = np.cumsum(keep) - 1
        return C[keep], remap[labels]
    n = len(X)
    k = int(max(1, min(k, len(np.unique(X, axis=0)))))
    rng = np.random.default_rng(seed)
    C = np.empty((k, X.shape[1]))
    C[0] = X[rng.integers(n)]
    d2 = np.sum((X - C[0]) ** 2, axis=1)
    for j in range(1, k):
        s = d2.sum()
        i = int(rng.choice(n, p=d2 / s)) if s > 0 else int(rng.integers(n))
        C[j] = X[i]
        d2 = np.minimum(d2, np.sum((X - C[j]) ** 2, axis=1))
    labels = np.zeros(n, np.int64)
    x2 = np.sum(X * X, axis=1)[:, None]
    for _ in range(iterations):
        labels = _nearest(X, C, x2)
        newC = _means(X, labels, C)
        shift = float(np.max(np.sum((newC - C) ** 2, axis=1)))
        C = newC
        if shift <= tol:
            break
    keep = np.bincount(labels, minlength=k) > 0
    remap = np.cumsum(keep) - 1
    return C[keep], remap[labels]


def _nearest(X: np.ndarray, C: np.ndarray, x2: np.ndarray | None = None,
             chunk: int = 8192) -> np.ndarray:
    """Index of the nearest row of C for each row of X: argmin of |c|^2 - 2 x.c (|x|^2 does
    not change the argmin; ``x2`` is accepted for the callers' convenience), by GEMM in
    row chunks so the (chunk, k) block stays in cache."""
    c2 = np.sum(C * C, axis=1)[None]
    out = np.empty(len(X), np.int64)
    Ct = -2.0 * C.T
    for s in range(0, len(X), chunk):
        D = X[s:s + chunk] @ Ct
        D += c2
        out[s:s + chunk] = np.argmin(D, axis=1)
    return out


def _means(X: np.ndarray, labels: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Per-cluster means of X (a cluster without rows keeps its centre in C)."""
    k = len(C)
    cnt = np.bincount(labels, minlength=k)
    S = np.stack([np.bincount(labels, weights=X[:, a], minlength=k)
                  for a in range(X.shape[1])], axis=1)
    return np.where(cnt[:, None] > 0, S / np.maximum(cnt, 1)[:, None], C)


def n_clusters(n: int, min_c: int, step_c: int) -> int:
    """noc = min_c + |F| / step_c (Alg. 3, 4), at most n."""
    return int(min(n, min_c + n // max(step_c, 1)))


@dataclass
class Hypothesis:
    """A candidate view.

    Attributes
    ----------
    base_T_cam : (4, 4) float64
    source : str
        ``frontier``, ``dplane`` or ``sphere`` (a nearby pose of §5.6).
    size : int
        N_h: frontier points in the cluster, or edge points of the DPlane (0 for sphere).
    target : (3,) float64
        The point it looks at (the pose's position + d_rec along its optical axis).
    parent : int
        For ``sphere`` poses, the index of the hypothesis they stand in for; else -1.
    dplane : int
        For ``dplane`` hypotheses, the DPlane's id; else -1.
    """

    base_T_cam: np.ndarray
    source: str
    size: int
    target: np.ndarray
    parent: int = -1
    dplane: int = -1
    score: float = float("nan")
    n_visible: int = 0
    distance_m: float = float("nan")
    status: str = "not checked"
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"source": self.source, "size": int(self.size), "parent": self.parent,
                "dplane": self.dplane, "score": _r(self.score), "n_visible": self.n_visible,
                "distance_m": _r(self.distance_m), "status": self.status,
                "position": self.base_T_cam[:3, 3].tolist(),
                "view_direction": self.base_T_cam[:3, 2].tolist(),
                "target": self.target.tolist(), "base_T_cam": self.base_T_cam.tolist()}


def _r(x: float, nd: int = 6):
    return None if not np.isfinite(x) else round(float(x), nd)


@dataclass
class FrontierHypothesisConfig:
    """Algorithm 3 (Filko §5.5)."""

    min_clusters: int = 1
    """min_c: the paper gives no value; one cluster at least."""
    step_clusters: int = 200
    """step_c: one more cluster per this many frontier points (the paper gives no value)."""
    min_frontier_points: int = 20
    """Fewer frontier points than this make no hypothesis (a choice: isolated flying pixels
    among dense core points otherwise keep the loop going; 20 points at the coarse PhoXi
    sampling cover ~6 mm^2)."""
    seed: int = 0
    max_kmeans_points: int | None = 2048
    """The k-means of Alg. 3 fits its centres on a seeded random subset of at most this
    many sub-hypotheses (at least 8 per cluster), then assigns all of them (N_h = the full
    cluster sizes) and takes one mean update on all; noc still comes from all |F| points.
    None: fit on all (the exact Lloyd's). Not in the paper: bounds the work on large
    frontiers (40k frontier points of an uncropped 1M-point cloud took 7 s)."""


def sub_hypotheses(points: np.ndarray, normals: np.ndarray, d_rec: float) -> np.ndarray:
    """Alg. 3's sub-hypotheses: (n, 7) features [position, quaternion (x, y, z, w), w >= 0]
    of the poses ``d_rec`` along each normal looking back at the point."""
    T = camera_looking_along(points + d_rec * normals, -normals)
    q = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    q = np.where(q[:, 3:4] < 0, -q, q)  # one sign per rotation, so close poses are close
    return np.column_stack((T[:, :3, 3], q))


def frontier_hypotheses(points: np.ndarray, normals: np.ndarray, d_rec: float,
                        config: FrontierHypothesisConfig | None = None,
                        n_total: int | None = None) -> tuple[list[Hypothesis], np.ndarray]:
    """Algorithm 3: one pose per frontier point, clustered by k-means over position +
    quaternion; the cluster centres (quaternion renormalised) are the hypotheses.

    Parameters
    ----------
    points, normals : (n, 3) float
        Frontier points and their unit normals (outward, toward where they were seen from).
    d_rec : float
        Recording distance (m).
    n_total : int, optional
        |F| when ``points`` is a random subset of the frontier (``NbvConfig.
        max_frontier_points``): noc is computed from it and each N_h scaled by
        n_total / len(points).

    Returns
    -------
    hypotheses : list of Hypothesis
    labels : (n,) int
        Each frontier point's cluster (-1 when too few points for any hypothesis).
    """
    cfg = config or FrontierHypothesisConfig()
    n = len(points)
    nt = n if n_total is None else max(int(n_total), n)
    if nt < max(cfg.min_frontier_points, 1) or n == 0:
        return [], np.full(n, -1)
    SH = sub_hypotheses(np.asarray(points, float), np.asarray(normals, float), d_rec)
    C, labels = kmeans(SH, n_clusters(nt, cfg.min_clusters, cfg.step_clusters), cfg.seed,
                       max_points=cfg.max_kmeans_points)
    sizes = np.bincount(labels, minlength=len(C))
    if nt != n:
        sizes = np.rint(sizes * (nt / n)).astype(np.int64)
    Rm = Rotation.from_quat(C[:, 3:] / np.linalg.norm(C[:, 3:], axis=1)[:, None]).as_matrix()
    out = []
    for j, c in enumerate(C):
        T = np.eye(4)
        T[:3, :3] = Rm[j]
        T[:3, 3] = c[:3]
        out.append(Hypothesis(T, "frontier", int(sizes[j]), c[:3] + d_rec * T[:3, 2]))
    return out, labels


def points_near(points: np.ndarray, queries: np.ndarray, radius_m: float,
                max_cells: int = 1 << 22, rings: int = 2) -> np.ndarray:
    """Indices of a superset of the ``points`` within ``radius_m`` of some of the
    ``queries``: those in a query's cell of a grid of cells >= ``radius_m`` / ``rings``, or
    within ``rings`` cells of it. O(n) masks (a dense boolean grid over the queries'
    bounding box, at most ``max_cells`` cells), no sort and no tree."""
    P = np.asarray(points, float).reshape(-1, 3)
    Q = np.asarray(queries, float).reshape(-1, 3)
    if len(P) == 0 or len(Q) == 0:
        return np.zeros(0, np.int64)
    lo, hi = Q.min(axis=0) - radius_m, Q.max(axis=0) + radius_m
    ext = hi - lo
    g = int(max(1, rings))
    cell = max(radius_m / g, float(np.cbrt(np.prod(ext) / max_cells)) * 1.01)
    g = int(np.ceil(radius_m / cell - 1e-9))                # rings that cover radius_m
    dims = np.maximum(np.ceil(ext / cell).astype(np.int64), 1) + 2 * g
    G = np.zeros(tuple(dims), bool)
    iq = np.minimum(((Q - lo) / cell).astype(np.int64), dims - 2 * g - 1) + g
    uq = np.unique(iq, axis=0) if len(iq) > 64 else iq
    r = np.arange(-g, g + 1)
    for dx in r:
        for dy in r:
            for dz in r:
                G[uq[:, 0] + dx, uq[:, 1] + dy, uq[:, 2] + dz] = True
    # the cell of every point; those outside the box are clipped onto its border cells
    # (a superset is all the callers need)
    ip = np.floor((P - lo) * (1.0 / cell)).astype(np.int64) + g
    np.clip(ip, 0, dims - 1, out=ip)
    return np.flatnonzero(G[ip[:, 0], ip[:, 1], ip[:, 2]])


def estimate_normals(points: np.ndarray, query: np.ndarray, viewpoints: np.ndarray,
                     k: int = 24, crop_m: float = 0.0035) -> np.ndarray:
    """Unit normals (m, 3) at ``query`` from the ``k`` nearest ``points`` (PCA), turned toward
    ``viewpoints`` (m, 3) (the camera that recorded each query point).

    On a large cloud the tree is built only over the points within ``crop_m`` of some
    query (``points_near``); a query whose k-th neighbour there is farther than ``crop_m``
    is asked again with twice the crop, and so on, up to all points. The neighbours are
    exactly the k nearest either way (a tree of all 1M points of the benchmark cloud took
    0.6 s of a 1.2 s step; at 3.5 mm hardly a query goes round again)."""
    from scipy.spatial import cKDTree

    query = np.asarray(query, float).reshape(-1, 3)
    points = np.asarray(points, float).reshape(-1, 3)
    if len(query) == 0:
        return np.zeros((0, 3))
    k = int(min(k, len(points)))
    idx = np.zeros((len(query), k), np.int64)
    todo = np.arange(len(query))
    crop = crop_m if crop_m and len(points) > 4 * len(query) and len(points) > 50_000 \
        else None
    while len(todo):
        if crop is None or crop > 0.05:
            _, j = cKDTree(points).query(query[todo], k=k, workers=cores.scipy_workers())
            idx[todo] = j.reshape(-1, k)
            break
        sel = points_near(points, query[todo], crop)
        if len(sel) >= k:
            d, j = cKDTree(points[sel]).query(query[todo], k=k, workers=cores.scipy_workers(),
                                              distance_upper_bound=crop)
            d, j = d.reshape(-1, k), j.reshape(-1, k)
            ok = np.isfinite(d[:, -1])
            idx[todo[ok]] = sel[j[ok]]
            todo = todo[~ok]
        crop *= 2.0
    n = least_axes(points[idx])
    flip = np.einsum("ni,ni->n", n, viewpoints - query) < 0
    n[flip] = -n[flip]
    return n
