"""What the two wound phantoms share: splitting skin from wound at the rim, the rim polyline,
tissue colours and labels, and the wound's ground-truth measures.

Filko §5.4 classifies recorded wound points and §6 judges a recording by whether the whole
wound surface (bed, walls, undermining, tunnels) was captured, so the wound surface is its
own mesh (role ``wound``): the ground truth for completeness. It is cut from the same
triangulated body as the skin, so the two meshes share the rim vertices exactly (no gap, no
overlap) and the rim polyline ``wound_boundary`` is that shared edge loop.

Tissue classes follow the usual red / yellow / black wound-bed scheme: granulation (red,
healing), slough (yellow fibrin) and necrotic tissue (dark eschar), in smooth random patches.
The models of Filko §6 are painted the same way.
"""

from __future__ import annotations

import numpy as np

from surfcli import cores
from surfcli.rig.sim.phantoms.labels import LABELS
from surfcli.rig.sim.phantoms.noise import SmoothNoise3D

TISSUE_RGB = {"wound_granulation": (0.70, 0.13, 0.13), "wound_slough": (0.85, 0.74, 0.40),
              "wound_necrotic": (0.15, 0.09, 0.07), "wound_undermining": (0.45, 0.07, 0.07),
              "wound_tunnel": (0.38, 0.05, 0.05)}
ERYTHEMA_RGB = np.array([0.80, 0.42, 0.38])
WOUND_MATERIAL = dict(ir_albedo=0.5, transparency=0.0, specularity=0.3)
"""A moist bed: darker in the near infrared than skin and glossier (Filko §5.7 sprayed
dulling powder on the model for its reference scan because of exactly this gloss)."""


def split_mesh(v: np.ndarray, t: np.ndarray, mask: np.ndarray):
    """Split a mesh into the triangles ``mask`` selects and the rest.

    Returns
    -------
    (v_in, t_in), (v_out, t_out) : each vertices (k, 3) and triangles (m, 3) int32.
        Vertices on the cut appear in both, with identical coordinates.
    """
    out = []
    for sel in (mask, ~mask):
        tt = t[sel]
        used, inv = np.unique(tt, return_inverse=True)
        out.append((v[used], inv.reshape(-1, 3).astype(np.int32)))
    return out[0], out[1]


def boundary_loop(t: np.ndarray) -> np.ndarray:
    """Vertex indices of the longest boundary loop of an oriented triangle mesh, in order.

    Boundary edges are those used by one triangle; with consistent orientation each has a
    direction, and following it walks the loop (a short Python walk over the rim's
    vertices, not the mesh's).
    """
    e = np.concatenate((t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]))
    key = np.sort(e, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    b = e[cnt[inv.ravel()] == 1]
    nxt = dict(zip(b[:, 0].tolist(), b[:, 1].tolist()))
    best: list[int] = []
    seen: set[int] = set()
    for start in nxt:
        if start in seen:
            continue
        loop, cur = [], start
        while cur in nxt and cur not in seen:
            seen.add(cur)
            loop.append(cur)
            cur = nxt[cur]
        if len(loop) > len(best):
            best = loop
    return np.asarray(best, dtype=np.int64)


def tissue_labels(points: np.ndarray, rng: np.random.Generator, slough: float = 0.25,
                  necrotic: float = 0.08) -> np.ndarray:
    """Granulation / slough / necrotic labels (n,) int32 in smooth patches 1–3 cm across.

    ``slough`` and ``necrotic`` are the approximate area shares (thresholds on unit-variance
    noise at the matching normal quantiles).
    """
    from statistics import NormalDist

    ppf = NormalDist().inv_cdf
    n1 = SmoothNoise3D(rng, (0.015, 0.05), 16)(points)
    n2 = SmoothNoise3D(rng, (0.015, 0.05), 16)(points)
    lab = np.full(len(points), LABELS["wound_granulation"], np.int32)
    lab[n1 > ppf(1 - slough)] = LABELS["wound_slough"]
    if necrotic > 0:
        lab[n2 > ppf(1 - necrotic)] = LABELS["wound_necrotic"]
    return lab


def tissue_colors(labels: np.ndarray, points: np.ndarray, rng) -> np.ndarray:
    """Vertex colours (n, 3) float32 for wound labels, with fine mottling (granulation is
    granular: ±10 % brightness at 3–10 mm)."""
    table = np.zeros((max(LABELS.values()) + 1, 3))
    for name, rgb in TISSUE_RGB.items():
        table[LABELS[name]] = rgb
    mottle = 1 + 0.10 * SmoothNoise3D(rng, (0.003, 0.01), 24)(points)
    return np.clip(table[labels] * mottle[:, None], 0, 1).astype(np.float32)


def periwound(skin_v: np.ndarray, rim: np.ndarray, width: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Mask (n,) of skin vertices within ``width`` of the rim polyline, and the blend weight
    (n,) toward erythema (inflamed periwound skin, redder nearer the rim)."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(rim).query(skin_v, workers=cores.scipy_workers())
    w = np.clip(1 - d / width, 0, 1)
    return d < width, w


def opening_area(rim: np.ndarray) -> float:
    """Area (m²) enclosed by the rim, projected on its best-fit plane."""
    c = rim - rim.mean(axis=0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    uv = c @ vt[:2].T
    x, y = uv[:, 0], uv[:, 1]
    return float(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def cavity_volume(intact_sdf, wounded_sdf, lo, hi, h: float = 0.001) -> float:
    """Volume (m³) of tissue missing from the body: inside the intact body, outside the
    wounded one, counted on an ``h`` grid over the box ``lo``..``hi``."""
    axes = [np.arange(lo[i] + h / 2, hi[i], h) for i in range(3)]
    X, Y = np.meshgrid(axes[0], axes[1], indexing="ij")
    xy = np.column_stack((X.ravel(), Y.ravel()))
    total = 0
    for z in axes[2]:   # one slice at a time: bounded memory
        p = np.column_stack((xy, np.full(len(xy), z)))
        total += int(np.count_nonzero((intact_sdf(p) < 0) & (wounded_sdf(p) > 0)))
    return total * h ** 3
