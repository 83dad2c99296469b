"""The colour camera's registration offset, estimated from the views' agreement: a spherical-cap
pit in flat skin rendered analytically from four views whose colour images are registered
2 px off; the offset is found, and the rim of the re-coloured recording lands on the pit's
edge where the fused colours' rim lies inside it."""

from __future__ import annotations

import numpy as np

from surfcli.measure import colour_reg as cr
from surfcli.measure.wound import measure_wound

SKIN = np.array([205, 160, 140], np.uint8)
RED = np.array([180, 35, 35], np.uint8)
A, H = 0.02, 0.008                      # opening radius, depth
R = (A * A + H * H) / (2 * H)           # the cap's sphere radius; centre at z = R - H


def _look_at(eye, target, roll):
    z = target - eye
    z = z / np.linalg.norm(z)
    up = np.array([np.cos(roll), np.sin(roll), 0.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack((x, y, z))
    T[:3, 3] = eye
    return T


def _render(T, offset, w=360, h=360, f=900.0):
    """Depth (h, w) and colour of the flat skin z = 0 with the cap pit, seen by a pinhole
    camera at base_T_cam ``T``; the colour image registered ``offset`` px off (the colour at
    pixel (u, v) is the scene's at (u + dx, v + dy))."""
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    pad = 4
    v, u = np.mgrid[-pad:h + pad, -pad:w + pad]
    d = np.stack(((u - K[0, 2]) / f, (v - K[1, 2]) / f, np.ones(u.shape)), axis=-1)
    d = d @ T[:3, :3].T
    o = T[:3, 3]
    t = -o[2] / d[..., 2]                               # the plane z = 0
    p = o + t[..., None] * d
    inside = np.hypot(p[..., 0], p[..., 1]) < A
    c = np.array([0.0, 0.0, R - H])                     # the ray's exit from the sphere
    oc = o - c
    b = np.einsum("ijk,k->ij", d, oc)
    dd = np.einsum("ijk,ijk->ij", d, d)
    disc = b * b - dd * (oc @ oc - R * R)
    t2 = (-b + np.sqrt(np.maximum(disc, 0))) / dd
    t = np.where(inside, t2, t)
    z_cam = t * np.einsum("ijk,k->ij", d, T[:3, 2])       # depth along the optical axis
    col = np.where(inside[..., None], RED, SKIN).astype(np.uint8)
    dx, dy = offset
    depth = z_cam[pad:pad + h, pad:pad + w]
    color = col[pad + dy:pad + dy + h, pad + dx:pad + dx + w]
    return cr.View(depth, color, K, T)


def _views(offset):
    out = []
    for k, az in enumerate(np.radians([0, 100, 200, 290])):
        tilt = np.radians(22)
        eye = 0.33 * np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az),
                               np.cos(tilt)])
        out.append(_render(_look_at(eye, np.zeros(3), az + 0.7 * k), offset))
    return out


def _fused(views):
    from surfcli.registration.composite import fuse_points

    P, C = [], []
    for view in views:
        v, u = np.nonzero(view.depth > 0)
        z = view.depth[v, u]
        K = view.K
        pc = np.column_stack(((u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z))
        P.append(pc @ view.base_T_cam[:3, :3].T + view.base_T_cam[:3, 3])
        C.append(view.color[v, u])
    c = fuse_points(np.concatenate(P), np.concatenate(C), 0.001)
    keep = np.hypot(c.points[:, 0], c.points[:, 1]) < 0.05
    return c.points[keep], c.colors[keep]


def test_offset_found_and_rim_on_the_pit_edge():
    views = _views((2, 2))
    pts, cols = _fused(views)
    reg, _ = cr.estimate_offset(pts, views)
    assert reg.applied and reg.offset_px == (2, 2)
    assert reg.disagreement_after < 0.5 * reg.disagreement_before
    fixed = cr.recolour(pts, cols, views, reg.offset_px, 0.001)
    truth = np.pi * A * A
    m_off = measure_wound(pts, cols)
    m_fix = measure_wound(pts, fixed)
    e_off = m_off.measures["opening_area_projected"]["value"] / truth - 1
    e_fix = m_fix.measures["opening_area_projected"]["value"] / truth - 1
    # the rim of the re-coloured recording lies on the pit's edge: on average within
    # 0.15 mm of radius A, everywhere within 0.3 mm; the offset colours' strays 0.5-0.7 mm
    r = np.hypot(m_fix.rim_xyz[:, 0], m_fix.rim_xyz[:, 1])
    assert np.abs(np.mean(r) - A) < 1.5e-4, np.mean(r) - A
    assert np.max(np.abs(r - A)) < 3e-4
    r_off = np.hypot(m_off.rim_xyz[:, 0], m_off.rim_xyz[:, 1])
    assert np.max(np.abs(r_off - A)) > 4.5e-4     # 2 px = 0.73 mm at 0.33 m
    assert abs(e_fix) < 0.015, e_fix
    assert abs(e_off) > 2 * abs(e_fix), (e_off, e_fix)
    assert abs(m_fix.measures["opening_area_projected"]["value"] - truth) <= \
        m_fix.measures["opening_area_projected"]["uncertainty"]


def test_registered_views_keep_their_colours():
    views = _views((0, 0))
    pts, cols = _fused(views)
    reg, _ = cr.estimate_offset(pts, views)
    assert not reg.applied and reg.offset_px == (0, 0)


def test_one_view_cannot_tell_offsets_apart():
    views = _views((2, 2))[:1]
    pts, cols = _fused(views)
    reg, _ = cr.estimate_offset(pts, views)
    assert not reg.applied and reg.views == 1
