"""``measure/measure.png``: the depth map below the skin model, with the rim."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_measure_figure(m, path: str | Path, title: str = "") -> Path:
    """Draw ``m`` (a ``WoundMeasurement``): depth (mm) in the plan view, the rim, the unseen
    pixels hatched grey; written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from surfcli.runs.atomic import atomic_path

    g = m.grid
    u, v = g.centres()
    ext = [v[0] * 1000, v[-1] * 1000, u[0] * 1000, u[-1] * 1000]
    fig, ax = plt.subplots(figsize=(6.4, 5.2), dpi=110)
    im = ax.imshow(m.depth * 1000, origin="lower", extent=ext, cmap="viridis")
    unseen = np.where(m.mask & ~g.seen, 1.0, np.nan)
    ax.imshow(unseen, origin="lower", extent=ext, cmap="Greys", vmin=0, vmax=2, alpha=0.8)
    r = np.vstack((m.rim_uv, m.rim_uv[:1])) * 1000
    ax.plot(r[:, 1], r[:, 0], "r-", lw=1.2, label="rim")
    ax.set_xlabel("v (mm, plan view)")
    ax.set_ylabel("u (mm)")
    ax.set_aspect("equal")
    q = m.measures
    ax.set_title(f"{title} depth below the skin model: max {q['max_depth']['value'] * 1000:.1f} "
                 f"mm, volume {q['volume']['value'] * 1e6:.1f} ml", fontsize=9)
    fig.colorbar(im, ax=ax, label="depth (mm)")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path
