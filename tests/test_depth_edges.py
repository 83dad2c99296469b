"""The mixed-pixel filter of depth images (surfcli/registration/depth_edges.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from surfcli.registration.depth_edges import jump_edge_mask, sensor_jump_mask, step_bound_rel
from surfcli.rig.sim.sensors import get_sensor

F_PX = 1172.0   # the phoxi-m's focal length at 1032x772
THETA = 75.0    # its largest measurable incidence (grazing_max_deg)


def _rms(z):
    return get_sensor("phoxi-m").expected_depth_rms(z)


def _plane_depth(h, w, f, normal, z0):
    """Depth image of the plane through (0, 0, z0) with ``normal`` (camera frame), and the
    incidence (deg) of every pixel's ray on it."""
    v, u = np.mgrid[0:h, 0:w].astype(float)
    d = np.stack(((u - (w - 1) / 2) / f, (v - (h - 1) / 2) / f, np.ones_like(u)), -1)
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    z = (n[2] * z0) / (d @ n)
    cos_i = np.abs(d @ n) / np.linalg.norm(d, axis=-1)
    return z, np.degrees(np.arccos(cos_i))


def _step(h=40, w=60, z_near=0.60, z_far=0.65, col=30):
    D = np.full((h, w), z_far)
    D[:, :col] = z_near
    return D


def test_step_bound_is_the_range_ratio_of_neighbouring_rays_on_a_plane():
    # two rays 1/f apart on a plane at 75 deg: the second range over the first, exactly
    t, d = math.radians(75.0), 1.0 / F_PX
    assert step_bound_rel(F_PX, 75.0) == pytest.approx(math.cos(t) / math.cos(t + d) - 1,
                                                       rel=1e-12)
    # first order: delta tan(theta), 0.32 % at 75 deg (2.2 mm at 0.7 m)
    assert step_bound_rel(F_PX, 75.0) == pytest.approx(math.tan(t) / F_PX, rel=0.01)
    assert step_bound_rel(F_PX, 75.0, math.sqrt(2)) > step_bound_rel(F_PX, 75.0)
    with pytest.raises(ValueError):
        step_bound_rel(F_PX, 90.0)


def test_mixed_pixels_on_a_step_edge_are_dropped_and_both_planes_kept():
    D = _step()
    rng = np.random.default_rng(3)
    rows = np.arange(2, 38, 3)
    # mixed pixels on either side of the edge (columns 29 and 30), 10-90 % of the way across
    cols = np.where(rng.random(len(rows)) < 0.5, 29, 30)
    alpha = rng.uniform(0.1, 0.9, len(rows))
    D[rows, cols] = 0.60 + alpha * 0.05
    drop = jump_edge_mask(D, F_PX, THETA, _rms)
    expected = np.zeros(D.shape, bool)
    expected[rows, cols] = True
    # exactly the injected pixels: the true edge pixels continue their plane and stay
    assert np.array_equal(drop, expected)


def test_mixed_pixels_are_dropped_under_the_sensors_noise():
    rng = np.random.default_rng(0)
    D = _step()
    D += rng.standard_normal(D.shape) * _rms(D)
    rows = np.arange(1, 39, 2)
    cols = np.where(np.arange(len(rows)) % 2 == 0, 29, 30)
    D[rows, cols] = 0.60 + rng.uniform(0.1, 0.9, len(rows)) * 0.05
    drop = jump_edge_mask(D, F_PX, THETA, _rms)
    assert drop[rows, cols].all()
    # nothing more than 2 px from the edge, and at most a few true edge pixels
    assert not drop[:, :27].any() and not drop[:, 33:].any()
    assert drop.sum() - len(rows) <= 3


def test_a_plane_at_grazing_incidence_within_the_sensors_limit_keeps_every_pixel():
    # tilted 73 deg about the image's y axis: incidence 72.4-73.6 deg over the image
    t = math.radians(73.0)
    D, inc = _plane_depth(60, 80, F_PX, (math.sin(t), 0.0, -math.cos(t)), 0.7)
    assert inc.max() < THETA
    assert not jump_edge_mask(D, F_PX, THETA).any()
    rng = np.random.default_rng(1)
    Dn = D + rng.standard_normal(D.shape) * _rms(D)
    assert jump_edge_mask(Dn, F_PX, THETA, _rms).mean() < 0.002
    # for a limit of 60 deg every step of this plane is a jump, but every pixel continues
    # the plane along the image rows (its linear extrapolation): kept all the same
    assert not jump_edge_mask(D, F_PX, 60.0).any()
    # a mixed pixel on it is not
    Dm = D.copy()
    Dm[30, 40] += 0.5 * (D[30, 41] - D[30, 40]) + 0.004
    assert np.argwhere(jump_edge_mask(Dm, F_PX, THETA, _rms)).tolist() == [[30, 40]]


def test_holes_and_borders_are_not_jumps():
    D = np.full((20, 20), 0.7)
    D[5:9, 5:9] = 0.0          # no measurement
    D[0, :] = 0.0
    assert not jump_edge_mask(D, F_PX, THETA, _rms).any()


def test_sensor_mask_uses_the_sensors_limit_and_noise():
    s = get_sensor("phoxi-m")
    D = _step()
    D[10, 29] = 0.625
    assert np.array_equal(sensor_jump_mask(D, F_PX, s),
                          jump_edge_mask(D, F_PX, s.params["grazing_max_deg"],
                                         s.expected_depth_rms, 4.0, 3.0))
    assert sensor_jump_mask(D, F_PX, s)[10, 29]
    z = np.array([0.5, 0.65, 1.0])
    assert np.allclose(s.expected_depth_rms(z), [s.expected_depth_rms(float(x)) for x in z])


def test_bad_input_is_refused():
    with pytest.raises(ValueError):
        jump_edge_mask(np.zeros(5), F_PX, THETA)
    with pytest.raises(ValueError):
        jump_edge_mask(np.zeros((5, 5)), F_PX, THETA, k_sigma=-1)


def test_the_nbv_final_cloud_fuses_the_planes_without_the_mixed_pixels():
    from surfcli.nbv.loop import NbvResult
    from surfcli.runs.frame import Frame

    D = _step()
    rows = np.arange(2, 38, 4)
    D[rows, 29] = 0.625                     # halfway across the 50 mm step
    K = np.array([[F_PX, 0, 29.5], [0, F_PX, 19.5], [0, 0, 1.0]])
    fr = Frame(D.astype(np.float32), np.zeros(D.shape + (3,), np.uint8), K, np.eye(4))

    class Cycle:
        frame, empty = fr, False

    def fused(on):
        res = NbvResult([Cycle()], [], 0, None, np.eye(4)[None], "",
                        config={"sensor": "phoxi-m", "mixed_pixel_filter": on})
        return res.final_cloud(0.001).points

    def in_gap(P):
        return int(((P[:, 2] > 0.601) & (P[:, 2] < 0.649)).sum())

    on, off = fused(True), fused(False)
    assert in_gap(off) > 0 and in_gap(on) == 0
    # both planes keep every voxel they had
    def voxels_at(P, z):
        return len(np.unique(np.floor(P[np.abs(P[:, 2] - z) < 1e-4] / 0.001), axis=0))

    for z in (0.60, 0.65):
        assert voxels_at(on, z) == voxels_at(off, z) > 0
