"""localize's results in the scene frame.

``localize`` works in the base frame of the capture it ran on (a free-mount capture's base
is the scene frame; an arm's is its base). Everything that sweeps the subject afterwards
(``localize/sweep.json``, ``optimize``, ``plan-placement``) plans in the scene frame, so the
start and end points, the hull and the subject cloud are mapped by the capture's
``scene_T_base`` here, once.
"""

from __future__ import annotations

import numpy as np


def to_scene(points_base: np.ndarray, base_T_scene: np.ndarray) -> np.ndarray:
    """Points (n, 3) in the capture's base frame -> (n, 3) in the scene frame."""
    p = np.asarray(points_base, float).reshape(-1, 3)
    scene_T_base = np.linalg.inv(np.asarray(base_T_scene, float))
    return p @ scene_T_base[:3, :3].T + scene_T_base[:3, 3]


def ends_in_scene(start_base, end_base, base_T_scene) -> tuple[np.ndarray, np.ndarray]:
    """localize's start and end points (3,) each, from the capture's base frame to the
    scene frame."""
    ends = to_scene(np.stack([np.asarray(start_base, float), np.asarray(end_base, float)]),
                    base_T_scene)
    return ends[0], ends[1]


def hull_in_scene(hull_xy_base, z_base: float, base_T_scene) -> np.ndarray | None:
    """localize's subject hull (k, 2), lifted to ``z_base`` (the start point's height) and
    mapped to the scene frame's (x, y); ``None`` for fewer than 3 vertices."""
    hull = np.asarray(hull_xy_base if hull_xy_base is not None else [], float).reshape(-1, 2)
    if len(hull) < 3:
        return None
    return to_scene(np.c_[hull, np.full(len(hull), float(z_base))], base_T_scene)[:, :2]


def capture_base_T_scene(run, loc: dict) -> np.ndarray:
    """``base_T_scene`` (4, 4) of the capture a localize result (``localize.json`` body)
    ran on; the identity for a file input or a capture that records none."""
    from surfcli.runs import layout
    from surfcli.runs.jsonio import read_base_T_scene

    src = loc.get("source", {})
    if src.get("kind") == "capture" and src.get("capture"):
        T = read_base_T_scene(run.capture_dir(src["capture"]) / layout.TRAJECTORY,
                              "trajectory")
        if T is not None:
            return T
    return np.eye(4)
