"""Interactive figures of ``report.html``: Plotly figure specifications built as plain dicts.

The figures are written as Plotly JSON (``{"data", "layout", "config"}``) and drawn in the
page by the plotly.js bundle that ships with the ``plotly`` Python package (embedded once,
``surfcli.report.html``). Building dicts instead of ``plotly.graph_objects`` keeps the
report fast and its bytes deterministic; large arrays are written as Plotly's base64 typed
arrays (``{"dtype": "f4", "bdata": ...}``, plotly.js >= 3), about a third of the size of
decimal text.

Frames: every 3D figure is drawn in one frame, said in its axis titles: the frame of the
reconstruction for RUS runs (the scene frame for the simulator's free mount; ``usplan``'s
probe poses are mapped into it with the ``base_T_scene`` that ``usplan`` planned with), and
the robot base frame for wound runs (``nbv/final.ply`` and ``nbv/transforms.json``).
"""

from __future__ import annotations

import base64
from typing import Any

import numpy as np

# A qualitative palette (Tableau 10): epochs, recordings.
PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
           "#7f7f7f", "#bcbd22", "#17becf"]
_PURPLE, _GREEN, _RED = "#8e44ad", "#16a34a", "#dc2626"
_FONT = {"family": "system-ui, -apple-system, 'Segoe UI', Roboto, Helvetica, Arial, "
                   "sans-serif", "size": 13, "color": "#1f2933"}
CONFIG = {"displaylogo": False, "responsive": True, "scrollZoom": True}
_HEX = np.array([f"{i:02x}" for i in range(256)])


def typed(values: Any, dtype: str = "f4") -> dict[str, str]:
    """A Plotly base64 typed array of ``values`` (1-D; little-endian ``f4``, ``f8``, ``i4``...)."""
    a = np.ascontiguousarray(np.asarray(values, dtype=np.dtype(dtype).newbyteorder("<")))
    return {"dtype": dtype, "bdata": base64.b64encode(a.tobytes()).decode("ascii")}


def hex_colors(colors: np.ndarray) -> list[str]:
    """(n, 3) uint8 sRGB to ``#rrggbb`` strings, vectorised through a lookup table."""
    c = np.asarray(colors, np.uint8)
    return np.char.add(np.char.add(np.char.add("#", _HEX[c[:, 0]]), _HEX[c[:, 1]]),
                       _HEX[c[:, 2]]).tolist()


def subsample(n: int, keep: int, seed: int = 0) -> np.ndarray:
    """Sorted indices of at most ``keep`` of ``n`` items, the same every time (seeded)."""
    if n <= keep:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, keep, replace=False))


def segments(starts: np.ndarray, ends: np.ndarray) -> tuple[list, list, list]:
    """x, y, z lists of line segments separated by gaps (``None``) for one lines trace."""
    s, e = np.asarray(starts, float), np.asarray(ends, float)
    k = len(s)
    if k == 0:
        return [], [], []
    xyz = np.full((k, 3, 3), np.nan)
    xyz[:, 0], xyz[:, 1] = s, e
    flat = xyz.reshape(-1, 3).round(5)
    out = [[None if np.isnan(v) else float(v) for v in flat[:, j]] for j in range(3)]
    return out[0], out[1], out[2]


def _layout2d(xtitle: str, ytitle: str, height: int = 380) -> dict[str, Any]:
    axis = {"gridcolor": "#e4e7eb", "zerolinecolor": "#cbd2d9", "linecolor": "#9aa5b1",
            "ticks": "outside", "tickcolor": "#9aa5b1"}
    return {"height": height, "margin": {"l": 70, "r": 20, "t": 30, "b": 55},
            "font": _FONT, "paper_bgcolor": "white", "plot_bgcolor": "white",
            "hovermode": "closest", "legend": {"orientation": "h", "y": 1.12, "x": 0},
            "xaxis": {**axis, "title": {"text": xtitle}},
            "yaxis": {**axis, "title": {"text": ytitle}}}


def _scene_layout(frame: str, height: int = 640,
                  eye: tuple[float, float, float] = (-0.95, -1.35, 0.95)) -> dict[str, Any]:
    ax = {"backgroundcolor": "#f8fafc", "gridcolor": "#d9e2ec", "zerolinecolor": "#bcccdc",
          "showbackground": True}
    return {"height": height, "margin": {"l": 0, "r": 0, "t": 10, "b": 0}, "font": _FONT,
            "paper_bgcolor": "white",
            "legend": {"x": 0.01, "y": 0.99, "bgcolor": "rgba(255,255,255,0.85)",
                       "bordercolor": "#d9e2ec", "borderwidth": 1},
            "scene": {"aspectmode": "data",
                      "xaxis": {**ax, "title": {"text": "x (m)"}},
                      "yaxis": {**ax, "title": {"text": "y (m)"}},
                      "zaxis": {**ax, "title": {"text": "z (m)"}},
                      "camera": {"eye": dict(zip("xyz", eye))}},
            "annotations": [{"text": f"{frame} frame", "showarrow": False, "xref": "paper",
                             "yref": "paper", "x": 0.99, "y": 0.01, "xanchor": "right",
                             "font": {"size": 12, "color": "#616e7c"}}]}


# -- optimize --------------------------------------------------------------------------------
def optimize_history_figure(rows: list[dict[str, Any]], epoch_word: str = "epoch") -> dict:
    """Score of every agent against the sweep index, one colour per epoch, best so far.

    Parameters
    ----------
    rows : list of dict
        ``optimize/history.csv`` rows in file order, with ``round`` (int), ``agent`` (int),
        ``status`` (str), ``score`` (float, nan when not scored), ``h_min`` / ``h_max``
        (float, m).
    """
    n = len(rows)
    idx = np.arange(1, n + 1)
    score = np.array([r["score"] for r in rows], float)
    rounds = np.array([r["round"] for r in rows], int)
    ok = np.isfinite(score)
    data: list[dict[str, Any]] = []
    for k, e in enumerate(np.unique(rounds)):
        m = (rounds == e) & ok
        if not m.any():
            continue
        text = [f"{epoch_word} {rows[i]['round']}, agent {rows[i]['agent']}<br>"
                f"heights {rows[i]['h_min']:.3f}-{rows[i]['h_max']:.3f} m"
                for i in np.flatnonzero(m)]
        data.append({"type": "scatter", "mode": "markers", "name": f"{epoch_word} {e}",
                     "x": idx[m].tolist(), "y": score[m].round(6).tolist(), "text": text,
                     "hovertemplate": "sweep %{x}: score %{y:.4f}<br>%{text}<extra></extra>",
                     "marker": {"size": 9, "color": PALETTE[k % len(PALETTE)],
                                "line": {"width": 0.5, "color": "#1f2933"}}})
    if ok.any():
        best = np.fmax.accumulate(np.where(ok, score, -np.inf))
        first = int(np.argmax(ok))
        data.append({"type": "scatter", "mode": "lines", "name": "best so far",
                     "x": idx[first:].tolist(), "y": best[first:].round(6).tolist(),
                     "line": {"shape": "hv", "color": "#1f2933", "width": 2},
                     "hovertemplate": "best after sweep %{x}: %{y:.4f}<extra></extra>"})
    if (~ok).any():
        floor = float(np.nanmin(score)) if ok.any() else 0.0
        data.append({"type": "scatter", "mode": "markers", "name": "not scored",
                     "x": idx[~ok].tolist(), "y": [round(floor, 6)] * int((~ok).sum()),
                     "text": [f"{rows[i]['status']}: {epoch_word} {rows[i]['round']}, agent "
                              f"{rows[i]['agent']}" for i in np.flatnonzero(~ok)],
                     "hovertemplate": "sweep %{x}: %{text}<extra></extra>",
                     "marker": {"symbol": "x", "size": 9, "color": "#9aa5b1"}})
    layout = _layout2d("sweep (agents in the order they ran)", "evaluation score (Eq. 5)")
    layout["xaxis"]["dtick"] = 1 if n <= 30 else None
    return {"data": data, "layout": layout, "config": CONFIG}


def heights_figure(path_m: np.ndarray, best_heights_m: np.ndarray,
                   others: list[np.ndarray]) -> dict:
    """The best sweep's camera height above the subject's top along the path, with every
    other scored agent's profile faded behind it."""
    path_m = np.asarray(path_m, float)
    data: list[dict[str, Any]] = []
    for j, h in enumerate(others):
        h = np.asarray(h, float)
        x = path_m if len(h) == len(path_m) else np.linspace(0, path_m[-1], len(h))
        data.append({"type": "scatter", "mode": "lines", "x": x.round(4).tolist(),
                     "y": h.round(4).tolist(), "line": {"color": "#bcccdc", "width": 1},
                     "hoverinfo": "skip", "showlegend": j == 0, "name": "other agents",
                     "legendgroup": "others"})
    data.append({"type": "scatter", "mode": "lines+markers", "name": "best sweep",
                 "x": path_m.round(4).tolist(), "y": np.asarray(best_heights_m).round(4).tolist(),
                 "line": {"color": "#ff7f0e", "width": 3}, "marker": {"size": 5},
                 "hovertemplate": "%{x:.3f} m along the sweep: %{y:.3f} m<extra></extra>"})
    return {"data": data,
            "layout": _layout2d("distance along the sweep (m)",
                                "height above the subject's top (m)", height=340),
            "config": CONFIG}


# -- 3D: RUS ---------------------------------------------------------------------------------
def _cloud_trace(points: np.ndarray, colors: np.ndarray | None, name: str, size: float,
                 fallback: str = "#9aa5b1", opacity: float = 1.0) -> dict[str, Any]:
    p = np.asarray(points, float)
    marker: dict[str, Any] = {"size": size, "opacity": opacity,
                              "color": hex_colors(colors) if colors is not None else fallback}
    return {"type": "scatter3d", "mode": "markers", "name": name, "x": typed(p[:, 0]),
            "y": typed(p[:, 1]), "z": typed(p[:, 2]), "marker": marker, "hoverinfo": "skip"}


def rus_scene_figure(subject: np.ndarray | None, subject_colors: np.ndarray | None,
                     subject_name: str, roi: np.ndarray | None,
                     probe_T: np.ndarray | None, reachable: np.ndarray | None,
                     times_s: np.ndarray | None, aperture_m: float = 0.04,
                     approach_retreat: list[np.ndarray] | None = None,
                     frame: str = "reconstruction") -> dict:
    """Subject cluster, RoI and probe trajectory with its orientation.

    Parameters
    ----------
    subject : (n, 3) float or None
        Subject points (already subsampled).
    roi : (k, 3) float or None
    probe_T : (m, 4, 4) float or None
        Probe poses in the figure's frame: origin at the probe face centre, z into the skin,
        x along the travel (``usplan``'s convention).
    reachable : (m,) bool or None
    """
    data: list[dict[str, Any]] = []
    if subject is not None and len(subject):
        data.append(_cloud_trace(subject, subject_colors, subject_name, 1.6))
    if roi is not None and len(roi):
        data.append(_cloud_trace(roi, None, f"RoI ({len(roi):,} points shown)", 2.2,
                                 fallback=_PURPLE, opacity=0.55))
    if probe_T is not None and len(probe_T):
        T = np.asarray(probe_T, float)
        p, y_ax, z_ax = T[:, :3, 3], T[:, :3, 1], T[:, :3, 2]
        ok = np.ones(len(T), bool) if reachable is None else np.asarray(reachable, bool)
        t = np.zeros(len(T)) if times_s is None else np.asarray(times_s, float)
        lift = p - 0.002 * z_ax  # just above the skin so the path is not hidden in the cloud
        data.append({"type": "scatter3d", "mode": "lines+markers",
                     "name": f"probe trajectory ({len(T)} poses)",
                     "x": lift[:, 0].round(5).tolist(), "y": lift[:, 1].round(5).tolist(),
                     "z": lift[:, 2].round(5).tolist(),
                     "line": {"color": _GREEN, "width": 6},
                     "marker": {"size": 3.5, "color": [_GREEN if o else _RED for o in ok]},
                     "text": [f"pose {i}: t = {t[i]:.1f} s, "
                              f"{'reachable' if ok[i] else 'UNREACHABLE'}" for i in range(len(T))],
                     "hovertemplate": "%{text}<extra></extra>"})
        sx, sy, sz = segments(p - 0.04 * z_ax, p)
        data.append({"type": "scatter3d", "mode": "lines", "name": "probe axis (into the skin)",
                     "x": sx, "y": sy, "z": sz, "line": {"color": "#1f2933", "width": 3},
                     "hoverinfo": "skip"})
        fx, fy, fz = segments(lift - 0.5 * aperture_m * y_ax, lift + 0.5 * aperture_m * y_ax)
        data.append({"type": "scatter3d", "mode": "lines",
                     "name": f"probe face ({aperture_m * 100:g} cm aperture)",
                     "x": fx, "y": fy, "z": fz, "line": {"color": "#0e7490", "width": 4},
                     "hoverinfo": "skip"})
        tip = p - 0.012 * z_ax
        data.append({"type": "cone", "name": "probe direction", "showlegend": False,
                     "x": tip[:, 0].round(5).tolist(), "y": tip[:, 1].round(5).tolist(),
                     "z": tip[:, 2].round(5).tolist(), "u": z_ax[:, 0].round(4).tolist(),
                     "v": z_ax[:, 1].round(4).tolist(), "w": z_ax[:, 2].round(4).tolist(),
                     "anchor": "tip", "sizemode": "absolute", "sizeref": 0.012,
                     "showscale": False, "colorscale": [[0, "#1f2933"], [1, "#1f2933"]],
                     "hoverinfo": "skip"})
    if approach_retreat:
        q = np.array([np.asarray(a, float)[:3, 3] for a in approach_retreat])
        data.append({"type": "scatter3d", "mode": "markers+text", "name": "approach / retreat",
                     "x": q[:, 0].round(5).tolist(), "y": q[:, 1].round(5).tolist(),
                     "z": q[:, 2].round(5).tolist(),
                     "text": ["approach", "retreat"][:len(q)], "textposition": "top center",
                     "marker": {"size": 4, "color": "#0e7490", "symbol": "diamond"},
                     "hoverinfo": "text"})
    return {"data": data, "layout": _scene_layout(frame), "config": CONFIG}


# -- 3D: wound -------------------------------------------------------------------------------
def box_edges(centre: np.ndarray, axes: np.ndarray, half: np.ndarray) -> tuple[np.ndarray,
                                                                              np.ndarray]:
    """The 12 edges (starts, ends) of an oriented box; ``axes`` rows are its unit axes."""
    c, A, h = np.asarray(centre, float), np.asarray(axes, float), np.asarray(half, float)
    signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
    corners = c + (signs * h) @ A
    pairs = [(a, b) for a in range(8) for b in range(a + 1, 8)
             if np.count_nonzero(signs[a] != signs[b]) == 1]
    s = np.array([corners[a] for a, _ in pairs])
    e = np.array([corners[b] for _, b in pairs])
    return s, e


def frustum_edges(base_T_cam: np.ndarray, K: np.ndarray | None, width: int | None,
                  height: int | None, depth_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Edges of a camera's viewing pyramid to ``depth_m`` (OpenCV camera: z forward)."""
    T = np.asarray(base_T_cam, float)
    if K is not None and width and height:
        K = np.asarray(K, float)
        u = np.array([0.0, width, width, 0.0])
        v = np.array([0.0, 0.0, height, height])
        rays = np.column_stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(4)])
    else:
        rays = np.array([[-0.5, -0.4, 1], [0.5, -0.4, 1], [0.5, 0.4, 1], [-0.5, 0.4, 1]], float)
    corners = (rays * depth_m) @ T[:3, :3].T + T[:3, 3]
    o = np.repeat(T[:3, 3][None], 4, axis=0)
    s = np.vstack([o, corners])
    e = np.vstack([corners, np.roll(corners, -1, axis=0)])
    return s, e


def wound_scene_figure(points: np.ndarray, colors: np.ndarray | None, model_name: str,
                       base_T_cams: list[np.ndarray], K: np.ndarray | None = None,
                       width: int | None = None, height: int | None = None,
                       voi: dict[str, Any] | None = None) -> dict:
    """The wound model with its recording poses: camera centres, viewing pyramids and
    optical axes (to the depth of the volume of interest), and the volume of interest."""
    data: list[dict[str, Any]] = []
    if len(points):
        data.append(_cloud_trace(points, colors, model_name, 1.5))
    centre = None
    if voi is not None:
        centre = np.asarray(voi["centre"], float)
        s, e = box_edges(centre, np.asarray(voi["axes"], float),
                         np.asarray(voi["half_size_m"], float))
        bx, by, bz = segments(s, e)
        data.append({"type": "scatter3d", "mode": "lines", "name": "volume of interest",
                     "x": bx, "y": by, "z": bz, "hoverinfo": "skip",
                     "line": {"color": "#d62728", "width": 3, "dash": "dash"}})
    for i, T in enumerate(base_T_cams):
        T = np.asarray(T, float)
        o, z = T[:3, 3], T[:3, 2]
        reach = float(np.dot(centre - o, z)) if centre is not None else 0.3
        reach = reach if reach > 0.05 else 0.3
        col = PALETTE[i % len(PALETTE)]
        s, e = frustum_edges(T, K, width, height, min(0.12, 0.3 * reach))
        s = np.vstack([s, o[None]])
        e = np.vstack([e, (o + reach * z)[None]])
        fx, fy, fz = segments(s, e)
        data.append({"type": "scatter3d", "mode": "lines", "name": f"recording {i}",
                     "legendgroup": f"rec{i}", "x": fx, "y": fy, "z": fz,
                     "line": {"color": col, "width": 4}, "hoverinfo": "skip"})
        data.append({"type": "scatter3d", "mode": "markers+text", "legendgroup": f"rec{i}",
                     "showlegend": False, "name": f"recording {i}",
                     "x": [round(float(o[0]), 5)], "y": [round(float(o[1]), 5)],
                     "z": [round(float(o[2]), 5)], "text": [f"view {i}"],
                     "textposition": "top center",
                     "marker": {"size": 6, "color": col, "symbol": "diamond"},
                     "hovertemplate": f"recording {i}<br>camera at (%{{x:.3f}}, %{{y:.3f}}, "
                                      f"%{{z:.3f}}) m<br>looking along ({z[0]:.2f}, {z[1]:.2f}, "
                                      f"{z[2]:.2f})<extra></extra>"})
    layout = _scene_layout("robot base", eye=(-1.35, -1.35, 1.1))
    return {"data": data, "layout": layout, "config": CONFIG}


# -- 3D: the clinician's wound view -------------------------------------------------------------
def wound_measure_figure(points: np.ndarray | None, colors: np.ndarray | None,
                         depth_m: np.ndarray | None, rim: np.ndarray,
                         rim_colour: str = "#00b8d9",
                         view_dir: np.ndarray | None = None, frame: str = "robot base") -> dict:
    """The wound's neighbourhood with its rim, the points inside the rim coloured by depth.

    Parameters
    ----------
    points : (n, 3) float or None
        Points of the reconstruction near the wound (already subsampled), robot base frame.
    colors : (n, 3) uint8 or None
        Their recorded colours (drawn for the points outside the rim).
    depth_m : (n,) float or None
        Depth below the rim's plane for the points inside the rim, NaN outside it.
    rim : (k, 3) float
        The rim polyline (closed; the first point is repeated to draw it closed).
    view_dir : (3,) float, optional
        Direction from the wound to the viewer (the rim plane's outward normal: the wound is
        seen face-on, as a clinician looks at it). With ``aspectmode: data`` every axis is
        scaled alike, so a data direction is a camera direction.
    """
    data: list[dict[str, Any]] = []
    if points is not None and len(points):
        P = np.asarray(points, float)
        d = np.asarray(depth_m, float) if depth_m is not None else np.full(len(P), np.nan)
        out, inn = ~np.isfinite(d), np.isfinite(d)
        if out.any():
            data.append(_cloud_trace(P[out], None if colors is None else colors[out],
                                     f"skin around the wound ({int(out.sum()):,} points)", 1.8,
                                     opacity=0.6))
        if inn.any():
            mm = d[inn] * 1000.0
            data.append({"type": "scatter3d", "mode": "markers",
                         "name": f"inside the rim, by depth ({int(inn.sum()):,} points)",
                         "x": typed(P[inn, 0]), "y": typed(P[inn, 1]), "z": typed(P[inn, 2]),
                         "marker": {"size": 2.2, "color": typed(mm), "colorscale": "Viridis",
                                    "reversescale": True, "cmin": float(min(0.0, mm.min())),
                                    "cmax": float(max(mm.max(), 0.1)), "showscale": True,
                                    "colorbar": {"title": {"text": "depth below the<br>"
                                                                   "rim plane (mm)"},
                                                 "len": 0.6, "thickness": 14}},
                         "customdata": typed(mm),
                         "hovertemplate": "depth %{customdata:.2f} mm<extra></extra>"})
    R = np.asarray(rim, float)
    closed = np.vstack([R, R[:1]])
    data.append({"type": "scatter3d", "mode": "lines", "name": f"rim ({len(R)} points)",
                 "x": closed[:, 0].round(6).tolist(), "y": closed[:, 1].round(6).tolist(),
                 "z": closed[:, 2].round(6).tolist(),
                 "line": {"color": rim_colour, "width": 7}, "hoverinfo": "skip"})
    eye = (-0.6, -0.9, 1.6)
    if view_dir is not None and np.linalg.norm(view_dir) > 0:
        v = np.asarray(view_dir, float) / np.linalg.norm(view_dir)
        eye = tuple(float(c) for c in np.round(1.9 * v, 4))
    layout = _scene_layout(frame, eye=eye)
    return {"data": data, "layout": layout, "config": CONFIG}
