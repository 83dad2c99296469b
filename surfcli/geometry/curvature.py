"""Curvature as PCL defines it: the surface variation of the local covariance.

PCL's ``NormalEstimation`` (``computePointNormal`` → ``solvePlaneParameters``) reports, for
each point, ``curvature = λ0 / (λ0 + λ1 + λ2)`` where λ0 ≤ λ1 ≤ λ2 are the eigenvalues of
the covariance of the point's neighbourhood (Pauly, Gross and Kobbelt 2002, "surface
variation"). It is 0 on a plane and at most 1/3 (isotropic scatter). The RUS paper's Eq. 1
sums it per cluster (§III-C).
"""

from __future__ import annotations

import numpy as np

from surfcli import cores


def surface_variation(points: np.ndarray, neighbours: np.ndarray,
                      compiled: bool = True, k: int | None = None) -> np.ndarray:
    """PCL curvature of each point from its neighbourhood.

    Parameters
    ----------
    points : (n, 3) float
        Positions (metres; the value is scale-free).
    neighbours : (n, k) int
        Indices of each point's neighbourhood (the point itself included, as PCL's k-search
        includes it), k >= 3.

    compiled : bool
        Form the covariances by the compiled loop (:mod:`surfcli.geometry.curvature_jit`,
        the same values bit for bit) rather than by numpy.
    k : int, optional
        Use the first ``k`` columns of ``neighbours`` (all when None): the same result as
        ``neighbours[:, :k]``, without copying a wider list.

    Returns
    -------
    (n,) float64
        λ0 / (λ0 + λ1 + λ2) in [0, 1/3]; 0 where the neighbourhood is a single point.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (n, 3), got {points.shape}")
    neighbours = np.asarray(neighbours)
    if neighbours.ndim != 2 or neighbours.shape[0] != len(points):
        raise ValueError(f"neighbours must be ({len(points)}, k), got {neighbours.shape}")
    k = neighbours.shape[1] if k is None else int(k)
    if not 1 <= k <= neighbours.shape[1]:
        raise ValueError(f"k must be in [1, {neighbours.shape[1]}], got {k}")
    if len(points) == 0:
        return np.zeros(0)
    out = np.empty(len(points))
    if compiled:
        from surfcli.geometry.curvature_jit import covariances

        all_cov = covariances(points, neighbours, k=k)
    chunk = 1 << 15  # (chunk, k, 3) temporaries stay a few tens of MB
    for lo in range(0, len(points), chunk):
        if compiled:
            cov = all_cov[lo:lo + chunk]
        else:
            nb = points[neighbours[lo:lo + chunk, :k]]
            nb = nb - nb.mean(axis=1, keepdims=True)
            cov = np.einsum("nki,nkj->nij", nb, nb) / nb.shape[1]
        lam = np.linalg.eigvalsh(cov)  # ascending
        lam = np.clip(lam, 0.0, None)
        total = lam.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            out[lo:lo + chunk] = np.where(total > 0, lam[:, 0] / total, 0.0)
    return out


def least_axes(nb: np.ndarray) -> np.ndarray:
    """(q, 3) unit least principal axis of each neighbour set ``nb`` (q, k, 3): the normal
    of the least-squares plane through it (Rusu 2009; unoriented)."""
    d = nb - nb.mean(axis=1, keepdims=True)
    _, vec = np.linalg.eigh(np.einsum("qki,qkj->qij", d, d))
    return vec[:, :, 0]


def curvature_knn(points: np.ndarray, k: int = 50) -> np.ndarray:
    """PCL curvature over each point's ``k`` nearest neighbours (one batched KD-tree
    query). See :func:`surface_variation`."""
    from scipy.spatial import cKDTree

    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (n, 3), got {points.shape}")
    k = max(1, min(int(k), len(points)))
    if len(points) == 0:
        return np.zeros(0)
    _, idx = cKDTree(points).query(points, k=k, workers=cores.scipy_workers())
    return surface_variation(points, idx.reshape(len(points), -1))
