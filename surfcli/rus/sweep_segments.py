"""The sweep cut into overlapping segments, each clipped to its own height range.

One Eq. 6 profile runs over the whole path (nλ from 0 to 1, the paper's formula unchanged);
the segments' poses are swept one after the other from one base, so the union is one
reconstruction (``rus.sweep_extent`` decides when to cut).
"""

from __future__ import annotations

import numpy as np


def segment_bounds(length_m: float, k: int, overlap_m: float) -> list[tuple[float, float]]:
    """``k`` pieces of [0, length_m] of equal length, each widened by half the overlap on
    its inner sides (distances from the path's start_xy)."""
    step = length_m / k
    return [(max(0.0, i * step - (overlap_m / 2 if i else 0.0)),
             min(length_m, (i + 1) * step + (overlap_m / 2 if i < k - 1 else 0.0)))
            for i in range(k)]


def plan_task_sweep(coeffs, task, height_range_m):
    """The Eq. 6 sweep of ``task`` (``rus.optimize.SweepTask``): ``plan_sweep`` over the
    whole path, or, when ``task.segments`` is set, that plan's poses cut into the segments
    (overlapping poses repeated), each clipped to its own height range (module docstring).
    """
    from surfcli.rus.sweep_trajectory import SweepPlan, plan_sweep

    plan = plan_sweep(coeffs, task.start_xy, task.end_xy, task.z_ref_m, task.step_m,
                      height_range_m)
    if not task.segments:
        return plan
    p = plan.scene_T_cam[:, :3, 3]
    dist = np.linalg.norm(p[:, :2] - np.asarray(task.start_xy, float), axis=1)
    lo = float(height_range_m[0])
    idx, hi = [], []
    for d0, d1, h1 in task.segments:  # in the plan's order (it runs from end to start)
        sel = np.flatnonzero((dist >= d0 - 1e-9) & (dist <= d1 + 1e-9))
        idx.append(sel)
        hi.append(np.full(len(sel), min(float(h1), float(height_range_m[1]))))
    order = sorted(range(len(idx)), key=lambda i: idx[i].min() if len(idx[i]) else 0)
    sel = np.concatenate([idx[i] for i in order])
    cap = np.concatenate([hi[i] for i in order])
    h = np.clip(plan.raw_heights_m[sel], lo, cap)
    poses = plan.scene_T_cam[sel].copy()
    poses[:, 2, 3] = plan.z_ref_m + h
    return SweepPlan(plan.coeffs, plan.s[sel], h, plan.raw_heights_m[sel], poses, plan.z_ref_m)


