"""Top-view figure of ``localize`` in the manner of the RUS paper's Fig. 3 and Fig. 4.

Three panels, all seen from above (+z of the output frame, x to the right, y up):
(a) the single-instance cloud in its own colours (Fig. 3a); (b) the clusters of the region
growing, each in its own colour, ineligible ones faded, the selected one outlined (Fig. 3b,
3c); (c) the selected cluster with its centroid, principal axis (red) and 2D convex hull
(green), and the sweep's start and end points (Fig. 4a, 4b).

matplotlib runs on the Agg backend; the PNG is written atomically.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from surfcli.runs.atomic import atomic_path

if TYPE_CHECKING:
    from surfcli.rus.localize import LocalizeResult

_MAX_DRAWN = 60000  # points per panel; more only slows drawing down


def _subsample(n: int, keep: int = _MAX_DRAWN) -> np.ndarray:
    if n <= keep:
        return np.arange(n)
    return np.linspace(0, n - 1, keep).astype(np.int64)


def cluster_palette(n: int) -> np.ndarray:
    """(n, 3) float RGB colours, distinct for neighbouring labels (tab20, then golden-angle
    hues)."""
    import matplotlib

    base = np.array(matplotlib.colormaps["tab20"].colors)
    if n <= len(base):
        return base[:n]
    from matplotlib.colors import hsv_to_rgb

    h = (np.arange(n) * 0.618033988749895) % 1.0
    extra = hsv_to_rgb(np.column_stack([h, np.full(n, 0.65), np.full(n, 0.9)]))
    extra[:len(base)] = base
    return extra


def draw_localize_figure(result: "LocalizeResult", path: str | Path, title: str | None = None,
                         dpi: int = 110) -> Path:
    """Draw the figure of ``result`` into ``path`` (PNG) and return the path."""
    path = Path(path)
    with atomic_path(path) as tmp:
        _render(result, tmp, title, dpi)
    return path


def localize_figure_png(localize_dir: str | Path, dpi: int = 110) -> bytes:
    """The PNG bytes of the figure of a finished ``localize`` step, drawn from its
    ``clusters.ply`` and ``localize.json`` (for ``report`` when the step ran without
    ``--figure``). The same panels as :func:`draw_localize_figure`."""
    import io
    from types import SimpleNamespace

    from surfcli.runs.clouds import read_cloud
    from surfcli.runs.jsonio import read_json

    d = Path(localize_dir)
    doc = read_json(d / "localize.json", "localize", 1)
    cloud = read_cloud(d / "clusters.ply")
    labels = np.asarray(cloud.attributes["label"]).astype(np.int64)
    subject = np.asarray(cloud.attributes["subject"]).astype(bool)
    arr = lambda k: np.asarray(doc[k], float)  # noqa: E731
    result = SimpleNamespace(
        points=cloud.points, colors=cloud.colors, labels=labels, subject_mask=subject,
        n_clusters=int(doc["n_clusters"]), subject_label=int(doc["subject_label"]),
        clusters=[SimpleNamespace(eligible=bool(c["eligible"])) for c in doc["clusters"]],
        hull=arr("hull").reshape(-1, 2), centroid=arr("centroid"), axis=arr("axis"),
        start=arr("start"), end=arr("end"), sweep_length=float(doc["sweep_length_m"]),
        frame=doc["frame"], config=SimpleNamespace(voxel_m=float(doc["config"]["voxel_m"])))
    buf = io.BytesIO()
    _render(result, buf, None, dpi)
    return buf.getvalue()


def _render(result, out, title: str | None, dpi: int) -> None:
    """Draw the three panels of ``result`` into ``out`` (a path or a binary file) as PNG."""
    # A bare Figure (no pyplot): Agg renders it, and no global figure manager holds it.
    from matplotlib.figure import Figure

    pts, labels = result.points, result.labels
    idx = _subsample(len(pts))
    xy = pts[idx, :2]
    fig = Figure(figsize=(15, 5.2), dpi=dpi)
    axes = fig.subplots(1, 3)
    size = max(0.6, min(6.0, 25000.0 / max(len(idx), 1)))  # marker area, pt²

    ax = axes[0]
    ax.scatter(xy[:, 0], xy[:, 1], c=result.colors[idx] / 255.0, s=size, linewidths=0)
    ax.set_title(f"(a) cloud after the {result.config.voxel_m * 1000:g} mm voxel grid "
                 f"({len(pts):,} points)", fontsize=9)

    ax = axes[1]
    pal = cluster_palette(max(result.n_clusters, 1))
    lab = labels[idx]
    col = np.full((len(idx), 4), (0.75, 0.75, 0.75, 0.5))
    ok = lab >= 0
    col[ok, :3] = pal[lab[ok]]
    col[ok, 3] = 1.0
    eligible = np.array([c.eligible for c in result.clusters], bool)
    faded = ok & ~eligible[np.maximum(lab, 0)]
    col[faded, 3] = 0.25
    ax.scatter(xy[:, 0], xy[:, 1], c=col, s=size, linewidths=0)
    hull = np.vstack([result.hull, result.hull[:1]])
    ax.plot(hull[:, 0], hull[:, 1], "k-", lw=1.0)
    ax.set_title(f"(b) {result.n_clusters} clusters (faded: not eligible); "
                 f"selected {result.subject_label} outlined", fontsize=9)

    ax = axes[2]
    sub = result.subject_mask[idx]
    ax.scatter(xy[~sub, 0], xy[~sub, 1], c="0.85", s=size, linewidths=0)
    ax.scatter(xy[sub, 0], xy[sub, 1], c=result.colors[idx][sub] / 255.0, s=size * 2,
               linewidths=0)
    ax.plot(hull[:, 0], hull[:, 1], "-", color="tab:green", lw=1.8, label="2D convex hull")
    half = 0.6 * result.sweep_length
    c, u = result.centroid[:2], result.axis[:2]
    line = np.array([c - half * u, c + half * u])
    ax.plot(line[:, 0], line[:, 1], "-", color="tab:red", lw=1.5, label="principal axis")
    ax.plot(*c, "kx", ms=8, mew=2, label="centroid")
    ax.plot(*result.start[:2], "^", color="tab:blue", ms=9, label="start")
    ax.plot(*result.end[:2], "s", color="tab:purple", ms=8, label="end")
    lo = result.hull.min(axis=0)
    hi = result.hull.max(axis=0)
    pad = 0.15 * max(float(np.max(hi - lo)), 0.02)
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.legend(loc="upper right", fontsize=7, framealpha=0.8)
    ax.set_title(f"(c) subject: {int(result.subject_mask.sum()):,} points, sweep "
                 f"{result.sweep_length * 100:.1f} cm", fontsize=9)

    for ax in axes:
        ax.set_aspect("equal", adjustable="datalim" if ax is not axes[2] else "box")
        ax.set_xlabel(f"x ({result.frame} frame, m)", fontsize=8)
        ax.set_ylabel("y (m)", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.suptitle(title or f"localize: top view of the {result.frame} frame (z up)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(out, format="png")
