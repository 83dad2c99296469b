"""``localize`` (RUS §III-C, §III-D): voxel grid, PCL region growing against its literal
reference, curvature, supporting plane, Eq. 1, sweep end points, the whole stage on synthetic
scenes, the simulated leg phantom with occluders (IoU against ground truth), the real PCL
captures, and the command with its bad inputs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import needs_pcl
from surfcli.errors import InputError, NoAnswerError
from surfcli.geometry.curvature import curvature_knn, surface_variation
from surfcli.geometry.support_plane import (camera_support_plane, orient_towards, ransac_plane,
                                            support_T_cam)
from surfcli.geometry.voxel_grid import voxel_downsample
from surfcli.runs.clouds import Cloud
from surfcli.rus.localize import LocalizeConfig, localize_cloud
from surfcli.rus.region_growing import knn_graph, region_growing_rgb
from surfcli.rus.region_growing_reference import (adjusted_rand_index,
                                                  region_growing_rgb_reference)
from surfcli.rus.subject_selection import select_subject
from surfcli.rus.sweep_endpoints import sweep_endpoints

SKIN = (205, 160, 135)
TABLE = (130, 135, 142)


def grid(nx, ny, spacing=0.005, origin=(0.0, 0.0), z=0.0):
    x, y = np.meshgrid(np.arange(nx) * spacing + origin[0], np.arange(ny) * spacing + origin[1],
                       indexing="ij")
    return np.column_stack([x.ravel(), y.ravel(), np.full(x.size, z)])


def noisy_colors(rng, n, rgb, sigma):
    return np.clip(np.rint(rng.normal(rgb, sigma, (n, 3))), 0, 255).astype(np.uint8)


def leg_scene(rng, direction_deg=20.0, radius=0.05, length=0.4):
    """A table (grey) with a half-cylinder 'leg' (skin) lying on it along a known direction,
    base frame z up, 3 mm sampling, a little noise. Returns points, colours, is_leg."""
    table = rng.uniform([-0.4, -0.3], [0.4, 0.3], (40000, 2))
    table = np.column_stack([table, rng.normal(0, 0.0005, len(table))])
    s = rng.uniform(-length / 2, length / 2, 12000)
    phi = rng.uniform(0, np.pi, len(s))
    leg = np.column_stack([s, radius * np.cos(phi), radius * np.sin(phi)])
    th = np.radians(direction_deg)
    R = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
    leg = leg @ R.T
    under = np.abs((table[:, :2] @ R[:2, :2])[:, 1]) < radius  # table hidden by the leg
    under &= np.abs((table[:, :2] @ R[:2, :2])[:, 0]) < length / 2
    table = table[~under]
    pts = np.vstack([table, leg])
    col = np.vstack([noisy_colors(rng, len(table), TABLE, 2.0),
                     noisy_colors(rng, len(leg), SKIN, 2.0)])
    return pts, col, np.r_[np.zeros(len(table), bool), np.ones(len(leg), bool)]


# --- voxel grid -----------------------------------------------------------------------------

def test_voxel_grid_known_answer_and_pcl_order():
    pts = np.array([[0.001, 0.001, 0.001], [0.004, 0.004, 0.004],   # voxel (0, 0, 0)
                    [0.006, 0.001, 0.001],                           # voxel (1, 0, 0)
                    [0.001, 0.001, 0.006]])                          # voxel (0, 0, 1)
    col = np.array([[10, 20, 30], [11, 21, 31], [0, 0, 0], [255, 255, 255]], np.uint8)
    v = voxel_downsample(pts, col, 0.005)
    # PCL orders voxels with x fastest, z slowest
    np.testing.assert_allclose(v.points, [[0.0025, 0.0025, 0.0025], [0.006, 0.001, 0.001],
                                          [0.001, 0.001, 0.006]])
    assert v.colors[0].tolist() == [10, 20, 30]  # mean 10.5 truncated, as PCL does
    assert v.counts.tolist() == [2, 1, 1]
    assert v.voxel_of_point.tolist() == [0, 0, 1, 2]


@pytest.mark.parametrize("name, n", [("table_scene_mug_stereo_textured.pcd", 32921),
                                     ("milk_cartoon_all_small_clorox.pcd", 66280)])
def test_voxel_grid_gives_pcl_point_counts_on_the_real_captures(name, n):
    from surfcli.runs.clouds import read_cloud

    c = read_cloud(needs_pcl(name))
    assert len(voxel_downsample(c.points, c.colors, 0.005).points) == n


# --- region growing -------------------------------------------------------------------------

def patches_cloud(rng, gap=0.035, sigma=4.0):
    """Four patches: A red, B red (gap m beyond A), C blue, D a noisy speckle strip."""
    a = grid(20, 20)
    b = grid(20, 20, origin=(0.095 + gap, 0.0))
    c = grid(20, 20, origin=(0.0, 0.1 + gap))
    d = grid(40, 3, origin=(0.0, -0.02))
    pts = np.vstack([a, b, c, d])
    pts = pts + rng.normal(0, 0.0003, pts.shape)
    col = np.vstack([noisy_colors(rng, 400, (200, 40, 40), sigma / 4),
                     noisy_colors(rng, 400, (200, 40, 40), sigma / 4),
                     noisy_colors(rng, 400, (40, 40, 200), sigma / 4),
                     noisy_colors(rng, 120, (120, 120, 120), 10 * sigma)])
    return pts, col


def test_region_growing_separates_colours_and_keeps_known_partition(rng):
    pts, col = patches_cloud(rng)
    r = region_growing_rgb(pts, col, min_cluster_size=50)
    lab = r.labels
    # red A and B (3.5 cm apart, same colour) merge; blue C is its own cluster
    assert len(set(lab[:400])) == 1 and lab[0] == lab[400]
    assert len(set(lab[800:1200])) == 1 and lab[800] != lab[0]
    assert r.sizes().min() >= 50


def test_distance_threshold_is_in_metres():
    """PCL uses the distance threshold only to merge neighbouring segments by colour. Two
    same-coloured patches 3.5 cm apart are one cluster at 5 cm (our reading of the paper's
    "5") and at 5 m (the literal PCL call), and two at 5 mm (the voxel size)."""
    pts, col = patches_cloud(np.random.default_rng(1))
    labs = {d: region_growing_rgb(pts, col, distance_threshold_m=d).labels
            for d in (5.0, 0.05, 0.005)}
    assert labs[0.05][0] == labs[0.05][400]
    assert labs[5.0][0] == labs[5.0][400]
    assert labs[0.005][0] != labs[0.005][400]


@pytest.mark.parametrize("params", [
    dict(),
    dict(distance_threshold_m=0.006, min_cluster_size=20),
    dict(point_color_threshold=6, region_color_threshold=15, min_cluster_size=80,
         neighbours=12, region_neighbours=24),
    dict(min_cluster_size=1, max_cluster_size=300),
])
def test_region_growing_equals_the_literal_pcl_transcription(rng, params):
    pts, col = patches_cloud(rng, sigma=6.0)
    # add colour noise everywhere so growing, merging and small-region rules all act
    col = np.clip(col.astype(int) + rng.integers(-6, 7, col.shape), 0, 255).astype(np.uint8)
    knn = knn_graph(pts, params.get("region_neighbours", 100))
    fast = region_growing_rgb(pts, col, knn=knn, **params)
    ref = region_growing_rgb_reference(pts, col, knn=knn, **params)
    np.testing.assert_array_equal(fast.labels, ref)
    assert adjusted_rand_index(fast.labels, ref) == 1.0


def test_region_growing_equals_reference_on_a_real_capture_crop():
    from surfcli.runs.clouds import read_cloud

    c = read_cloud(needs_pcl("table_scene_mug_stereo_textured.pcd"))
    v = voxel_downsample(c.points, c.colors, 0.005)
    keep = np.arange(0, len(v.points), 5)[:5000]  # a sparse subsample: segments of all sizes
    pts, col = v.points[keep], v.colors[keep]
    knn = knn_graph(pts, 100)
    fast = region_growing_rgb(pts, col, knn=knn).labels
    ref = region_growing_rgb_reference(pts, col, knn=knn)
    np.testing.assert_array_equal(fast, ref)


def test_region_growing_rejects_bad_input():
    with pytest.raises(ValueError, match="at least one point"):
        region_growing_rgb(np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    with pytest.raises(ValueError, match="colors"):
        region_growing_rgb(np.zeros((5, 3)), np.zeros((4, 3), np.uint8))


def test_adjusted_rand_index_known_values():
    a = np.array([0, 0, 1, 1, 2, 2])
    assert adjusted_rand_index(a, a) == 1.0
    assert adjusted_rand_index(a, 5 - a) == 1.0  # renaming labels changes nothing
    assert adjusted_rand_index([0, 0, 0, 1, 1, 1], [0, 1, 0, 1, 0, 1]) < 0.0


# --- curvature, supporting plane ------------------------------------------------------------

def test_curvature_is_pcl_surface_variation(rng):
    plane = grid(30, 30)
    assert np.abs(curvature_knn(plane, 30)).max() < 1e-9
    # the 27-neighbourhood of an interior lattice point is isotropic: exactly 1/3
    cube = np.stack(np.meshgrid(*[np.arange(5.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    centre = int(np.flatnonzero((cube == 2).all(axis=1))[0])
    assert curvature_knn(cube, 27)[centre] == pytest.approx(1 / 3)
    # at a fixed sampling density (5 mm), curvature grows as a sphere's radius shrinks
    def sphere(r, spacing=0.005):
        n = int(4 * np.pi * r * r / spacing ** 2)
        i = np.arange(n) + 0.5
        z, phi = 1 - 2 * i / n, np.pi * (1 + 5 ** 0.5) * i  # Fibonacci sphere
        return r * np.column_stack([np.sqrt(1 - z * z) * np.cos(phi),
                                    np.sqrt(1 - z * z) * np.sin(phi), z])
    assert np.median(curvature_knn(sphere(0.05), 30)) > np.median(curvature_knn(sphere(0.2), 30))
    nb = np.array([[0, 1, 2], [1, 0, 2], [2, 1, 0]])
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]])
    np.testing.assert_allclose(surface_variation(tri, nb), 0.0, atol=1e-12)


def test_ransac_recovers_a_known_plane_deterministically(rng):
    n = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
    u = np.cross(n, [1, 0, 0]); u /= np.linalg.norm(u)
    w = np.cross(n, u)
    st = rng.uniform(-0.5, 0.5, (5000, 2))
    pts = st[:, :1] * u + st[:, 1:] * w + 0.3 * n + rng.normal(0, 0.002, (5000, 1)) * n
    pts = np.vstack([pts, rng.uniform(-0.5, 0.5, (2000, 3))])
    p1, p2 = ransac_plane(pts, 0.01, 300, seed=3), ransac_plane(pts, 0.01, 300, seed=3)
    assert np.array_equal(p1.normal, p2.normal)
    p = orient_towards(p1, n)  # the side of +n
    assert np.degrees(np.arccos(min(1.0, p.normal @ n))) < 1.0
    assert abs(p.offset + 0.3) < 0.003
    T = support_T_cam(orient_towards(p1, np.zeros(3)))
    on = pts[:5000] @ T[:3, :3].T + T[:3, 3]
    assert np.abs(on[:, 2]).max() < 0.012


def test_camera_support_plane_prefers_the_floor_to_a_larger_wall(rng):
    """OpenCV camera: floor 0.5 m below (normal -y), a bigger wall 2 m ahead (normal -z)."""
    fx, fz = rng.uniform(-1, 1, 6000), rng.uniform(0.5, 2.0, 6000)
    floor = np.column_stack([fx, np.full(6000, 0.5), fz])
    wx, wy = rng.uniform(-2, 2, 12000), rng.uniform(-1.5, 0.5, 12000)
    wall = np.column_stack([wx, wy, np.full(12000, 2.0)])
    p, cands = camera_support_plane(np.vstack([floor, wall]), seed=0)
    assert p.normal @ np.array([0, -1.0, 0]) > 0.99
    T = support_T_cam(p)
    assert abs(T[2, 3] - 0.5) < 1e-6  # the camera is 0.5 m above the floor
    # the wall was found first (more points) and lost, with the reason
    assert cands[0].n_inliers > cands[1].n_inliers
    assert "a wall" in cands[0].rejected_because


def test_camera_support_plane_refuses_walls_only(rng):
    """A room-scale view with walls only (the back wall 5 m ahead, a side wall 1.5 m to the
    right): no plane faces up the image, and none is near enough to be a table seen from
    above, so there is no support (None), and each candidate says why."""
    bx, by = rng.uniform(-3, 3, 20000), rng.uniform(-2, 1, 20000)
    back = np.column_stack([bx, by, np.full(20000, 5.0)])
    sy, sz = rng.uniform(-2, 1, 8000), rng.uniform(1.0, 5.0, 8000)
    side = np.column_stack([np.full(8000, 1.5), sy, sz])
    p, cands = camera_support_plane(np.vstack([back, side]), seed=0)
    assert p is None and len(cands) == 2
    assert all("a wall" in c.rejected_because for c in cands)
    # a table 0.6 m under a camera looking straight down faces the camera and is near: kept
    tx, ty = rng.uniform(-0.4, 0.4, 5000), rng.uniform(-0.3, 0.3, 5000)
    p, _ = camera_support_plane(np.column_stack([tx, ty, np.full(5000, 0.6)]), seed=0)
    assert p is not None and abs(abs(p.offset) - 0.6) < 1e-6


# --- Eq. 1, sweep end points ----------------------------------------------------------------

def test_eq1_known_answers():
    labels = np.repeat([0, 1, 2], [600, 300, 100])
    curv = np.repeat([0.001, 0.03, 0.05], [600, 300, 100])
    # sizes 0.6/0.3/0.1; curvature sums 0.6/9/5 of 14.6
    s = select_subject(labels, curv, alpha=0.5)
    np.testing.assert_allclose(s.score, 0.5 * np.array([0.6, 0.3, 0.1])
                               + 0.5 * np.array([0.6, 9.0, 5.0]) / 14.6)
    assert s.selected == 1
    assert select_subject(labels, curv, alpha=1.0).selected == 0
    assert select_subject(labels, curv, alpha=0.0, curvature_term="mean").selected == 2
    assert select_subject(labels, curv, eligible=np.array([True, False, True])).selected == 0
    assert select_subject(labels, curv, eligible=np.array([False, False, True])).selected == 2
    assert select_subject(labels, curv, eligible=np.zeros(3, bool)).selected == -1
    with pytest.raises(ValueError):
        select_subject(labels, curv, alpha=1.5)


def test_sweep_endpoints_of_a_rotated_rectangle():
    g = grid(81, 21, spacing=0.005, origin=(-0.2, -0.05))[:, :2]  # 0.4 m x 0.1 m
    th = np.radians(30)
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    xy = g @ R.T + [0.3, -0.1]
    ep = sweep_endpoints(xy)
    np.testing.assert_allclose(ep.axis, [np.cos(th), np.sin(th)], atol=1e-9)
    np.testing.assert_allclose(ep.centroid, [0.3, -0.1], atol=1e-12)
    np.testing.assert_allclose(ep.start, [0.3, -0.1] - 0.2 * ep.axis, atol=1e-9)
    np.testing.assert_allclose(ep.end, [0.3, -0.1] + 0.2 * ep.axis, atol=1e-9)
    assert abs(ep.length - 0.4) < 1e-9
    with pytest.raises(ValueError, match="collinear"):
        sweep_endpoints(np.column_stack([np.arange(5.0), np.arange(5.0)]))


def _box_with_veil(rng, cam=(0.0, 0.0, 0.55), top=0.1, half=(0.2, 0.05), per_ray=6):
    """A box 0.4 x 0.1 m, ``top`` high, on a table (base frame, 3 mm sampling), and a veil of
    flying pixels: ``per_ray`` depths drawn uniformly between the box's top edge and the
    table along each line of sight from ``cam`` through the top edge at x = +0.2 m (one per
    3 mm of the edge). Returns points, colours, is_box, is_veil."""
    tab = grid(200, 134, spacing=0.003, origin=(-0.3, -0.2))
    inside = (np.abs(tab[:, 0]) <= half[0]) & (np.abs(tab[:, 1]) <= half[1])
    tab = tab[~inside]
    box = grid(134, 34, spacing=0.003, origin=(-half[0], -half[1]), z=top)
    box = box[(box[:, 0] <= half[0] + 1e-9) & (box[:, 1] <= half[1] + 1e-9)]
    cam = np.asarray(cam, float)
    edge = np.column_stack([np.full(34, half[0]), np.linspace(-half[1], half[1], 34),
                            np.full(34, top)])
    t = rng.uniform(1.0, cam[2] / (cam[2] - top), (len(edge), per_ray))  # edge .. table
    veil = (cam + (edge - cam)[:, None, :] * t[..., None]).reshape(-1, 3)
    pts = np.vstack([tab, box, veil])
    col = np.vstack([noisy_colors(rng, len(tab), (200, 200, 200), 2.0),
                     noisy_colors(rng, len(box) + len(veil), (180, 120, 90), 2.0)])
    n_t, n_b = len(tab), len(box)
    is_box = np.r_[np.zeros(n_t, bool), np.ones(n_b, bool), np.zeros(len(veil), bool)]
    is_veil = np.r_[np.zeros(n_t + n_b, bool), np.ones(len(veil), bool)]
    return pts, col, is_box, is_veil


def test_veil_points_are_the_line_of_sight_strands_not_the_surfaces(rng):
    """Points strung along the lines of sight from the camera are veil; a flat top seen
    at 0-25 deg and the table are not."""
    from surfcli.rus.localize import veil_points

    pts, _, is_box, is_veil = _box_with_veil(rng)
    sub = is_box | is_veil
    v = veil_points(pts[sub], (0.0, 0.0, 0.55), 84.3)
    truth = is_veil[sub]
    assert v[~truth].mean() < 0.01          # the box's top is kept (edge rows aside)
    assert v[truth].mean() > 0.8            # most of the veil is found
    far = truth & (pts[sub][:, 0] > 0.21)   # what would move the end point
    assert v[far].mean() > 0.9
    # a plane tilted 60 deg from the line of sight is a surface, not a veil
    g = grid(40, 40, spacing=0.003, origin=(-0.06, -0.06))
    tilt = np.radians(60)
    plane = np.column_stack([g[:, 0] * np.cos(tilt), g[:, 1], 0.5 + g[:, 0] * np.sin(tilt)])
    assert not veil_points(plane, (0.0, 0.0, 0.0), 84.3).any()


def test_endpoint_veil_keeps_the_sweep_on_the_subject(rng):
    """A box whose far end trails a veil of flying pixels to the table: the paper's hull
    ends 2-4 cm past the box, the hull without the veil at the box's end; a base-frame
    cloud (no single viewpoint) keeps the paper's hull."""
    from surfcli.geometry.transforms import inv, look_at

    pts, col, is_box, _ = _box_with_veil(rng)
    base_T_cam = look_at((0.0, 0.0, 0.55), (0.0, 0.0, 0.0))
    pts_cam = pts @ inv(base_T_cam)[:3, :3].T + inv(base_T_cam)[:3, 3]
    plain = localize_cloud(Cloud(pts_cam, col), base_T_cam, LocalizeConfig())
    veil = localize_cloud(Cloud(pts_cam, col), base_T_cam,
                          LocalizeConfig(endpoint_veil_deg=84.3))
    assert plain.frame == veil.frame == "base"
    ends = lambda r: sorted([r.start[0], r.end[0]])  # noqa: E731
    assert ends(plain)[1] > 0.215
    assert ends(veil)[1] == pytest.approx(0.2, abs=0.006)
    assert ends(veil)[0] == pytest.approx(ends(plain)[0], abs=1e-9)   # no veil there
    assert veil.endpoint_veil_points > 0 and plain.endpoint_veil_points is None
    np.testing.assert_array_equal(plain.subject_mask, veil.subject_mask)
    base = localize_cloud(Cloud(pts, col), np.eye(4), LocalizeConfig(endpoint_veil_deg=84.3))
    assert base.endpoint_veil_points is None and "endpoint_veil_points" not in base.summary()
    with pytest.raises(InputError, match="endpoint_veil_deg"):
        LocalizeConfig(endpoint_veil_deg=90.0)


# --- the stage on synthetic scenes ----------------------------------------------------------

def test_localize_synthetic_leg_in_base_and_camera_frames(rng):
    pts, col, is_leg = leg_scene(rng, direction_deg=20.0)
    r = localize_cloud(Cloud(pts, col), base_T_cloud=np.eye(4))
    assert r.frame == "base"
    vox = voxel_downsample(pts, col, 0.005)
    truth = np.bincount(vox.voxel_of_point, weights=is_leg, minlength=len(vox.points)) / \
        vox.counts > 0.5
    iou = (truth & r.subject_mask).sum() / (truth | r.subject_mask).sum()
    assert iou > 0.95
    th = np.radians(20.0)
    assert abs(r.axis[:2] @ [np.cos(th), np.sin(th)]) > 0.995
    assert 0.36 < r.sweep_length < 0.42
    np.testing.assert_allclose(r.start[2], r.end[2])
    assert r.start[2] == pytest.approx(r.subject.points[:, 2].max())
    # the mask over the cloud as given (what composite reconstruction keeps)
    assert r.input_subject_mask.shape == (len(pts),)
    assert r.input_subject_mask.sum() == vox.counts[r.subject_mask].sum()
    assert (r.input_subject_mask & is_leg).sum() / (r.input_subject_mask | is_leg).sum() > 0.95
    # The same scene seen by a camera 0.6 m above, tilted: the result is in the support
    # frame, where the table is z = 0 and the sweep has the same length.
    from surfcli.geometry.transforms import inv, look_at

    base_T_cam = look_at((0.3, -0.2, 0.6), (0, 0, 0))
    pts_cam = pts @ inv(base_T_cam)[:3, :3].T + inv(base_T_cam)[:3, 3]
    rc = localize_cloud(Cloud(pts_cam, col))
    assert rc.frame == "support"
    assert abs(np.median(rc.points[~rc.subject_mask, 2])) < 0.002
    assert rc.sweep_length == pytest.approx(r.sweep_length, abs=0.02)
    assert int(rc.subject_mask.sum()) == pytest.approx(int(r.subject_mask.sum()), rel=0.1)


def _wall(rng, x=0.35, height=1.5, width=0.6, rgb=(60, 140, 60)):
    """A vertical wall (base frame) standing on the table edge at x, 3 mm sampling."""
    y = rng.uniform(-width / 2, width / 2, int(width * height / 9e-6))
    z = rng.uniform(0.0, height, len(y))
    p = np.column_stack([np.full(len(y), x) + rng.normal(0, 5e-4, len(y)), y, z])
    return p, noisy_colors(rng, len(p), rgb, 2.0)


def test_plausibility_rejects_a_wall_and_keeps_the_leg(rng):
    """A 1.5 m wall (green) on the table beside the leg: with more points than the leg it
    would win Eq. 1; it is "too tall" for a body part, the leg is selected, and the table of
    clusters gives every cluster's Eq. 1 terms and the reason it was not chosen."""
    pts, col, is_leg = leg_scene(rng, direction_deg=0.0)
    wp, wc = _wall(rng)
    keep = (pts[:, 0] < 0.34) & (is_leg | (np.arange(len(pts)) % 2 == 0))
    cloud = Cloud(np.vstack([pts[keep], wp]), np.vstack([col[keep], wc]))
    r = localize_cloud(cloud, base_T_cloud=np.eye(4))
    chosen = r.clusters[r.subject_label]
    wall = max(r.clusters, key=lambda c: c.z_range[1])
    assert wall.n_points > chosen.n_points and wall.score > chosen.score
    assert wall.excluded_because.startswith("too tall") and wall.height_m > 1.4
    assert chosen.extent_m == pytest.approx(0.4, abs=0.03) and chosen.height_m < 0.06
    s = r.summary()
    for c in s["clusters"]:
        assert {"size_term", "curvature_term", "score", "excluded_because"} <= set(c)
        assert c["score"] == pytest.approx(0.5 * c["size_term"] + 0.5 * c["curvature_term"],
                                           abs=2e-6)
    assert "perpendicular to gravity" in s["support_plane"]["rule"]
    assert s["support_plane"]["tilt_deg"] < 1.0
    # without the leg nothing is plausible: exit 1, saying what was rejected and why
    cloud = Cloud(np.vstack([pts[~is_leg & keep], wp]), np.vstack([col[~is_leg & keep], wc]))
    with pytest.raises(NoAnswerError, match=r"no plausible subject among \d+ clusters: .*"
                                            r"too tall.*the largest, cluster"):
        localize_cloud(cloud, base_T_cloud=np.eye(4))
    # the limits are configuration: a 2 m height limit accepts the wall
    r = localize_cloud(cloud, np.eye(4), LocalizeConfig(subject_max_height_m=2.0))
    assert r.clusters[r.subject_label].z_range[1] > 1.4


def test_plausibility_rejects_a_room_sized_cluster(rng):
    """A 3 m long green mat lying on the floor (2-5 cm high): it rests on the support and
    is flat, but is too large for a body part (> 1.2 m); nothing else is there: exit 1."""
    floor = np.column_stack([rng.uniform(-2, 2, 60000), rng.uniform(-1, 1, 60000),
                             rng.normal(0, 5e-4, 60000)])
    box = np.column_stack([rng.uniform(-1.5, 1.5, 30000), rng.uniform(0.2, 0.5, 30000),
                           rng.uniform(0.02, 0.05, 30000)])
    pts = np.vstack([floor, box])
    col = np.vstack([noisy_colors(rng, 60000, TABLE, 2.0),
                     noisy_colors(rng, 30000, (90, 120, 60), 2.0)])
    with pytest.raises(NoAnswerError, match=r"1 too large for a body part or phantom "
                                            r"\(largest: cluster \d, 3\.\d\d m across > "
                                            r"1\.2 m\)"):
        localize_cloud(Cloud(pts, col), np.eye(4))


def test_localize_bad_inputs_say_what_is_wrong(rng):
    with pytest.raises(InputError, match="empty"):
        localize_cloud(Cloud(np.full((4, 3), np.nan), np.zeros((4, 3), np.uint8)))
    with pytest.raises(InputError, match="no colour"):
        localize_cloud(Cloud(rng.normal(size=(100, 3))))
    with pytest.raises(InputError, match="same colour"):
        localize_cloud(Cloud(grid(30, 30), np.full((900, 3), 128, np.uint8)))
    few = grid(5, 5)
    with pytest.raises(NoAnswerError, match="minimum size"):
        localize_cloud(Cloud(few, noisy_colors(rng, 25, TABLE, 30.0)), np.eye(4))
    with pytest.raises(InputError, match="alpha"):
        LocalizeConfig(alpha=2.0)


def test_localize_with_nothing_but_the_table_finds_no_subject(rng):
    pts = grid(60, 60)
    col = np.where(pts[:, :1] < 0.15, np.array([[120, 120, 120]]), np.array([[40, 90, 160]]))
    with pytest.raises(NoAnswerError, match="no plausible subject among 2 clusters: "
                                            "2 support plane; the largest, cluster 0 .* is "
                                            "the support plane"):
        localize_cloud(Cloud(pts, col.astype(np.uint8)), np.eye(4))


# --- the simulated leg phantom (RUS §IV-A, Fig. 8) ------------------------------------------

def _phantom_case(occluders, skin_tone, seed):
    pytest.importorskip("surfcli.rig.sim.phantoms.leg")
    import open3d as o3d

    from surfcli.geometry.transforms import pose_from_xyz_rpy
    from surfcli.rig.sim.phantoms.leg import make_leg
    from surfcli.rig.sim.raycast import SceneRaycaster
    from surfcli.rig.sim.sensors import SimCamera, get_sensor

    scene = make_leg(seed, occluders=list(occluders), skin_tone=skin_tone)
    cam = SimCamera(get_sensor("d435i"), SceneRaycaster(scene), seed=seed)
    frame = cam.capture(pose_from_xyz_rpy((0.0, 0.0, 0.55)))  # from above, §III-C
    pts, col = frame.points_cam()
    r = localize_cloud(Cloud(pts, col), base_T_cloud=frame.base_T_cam)
    # ground truth per downsampled point: the nearest mesh (robust to depth noise and to
    # rays that passed the transparent tube)
    dist = []
    for m in scene.meshes:
        rs = o3d.t.geometry.RaycastingScene()
        rs.add_triangles(o3d.core.Tensor(m.vertices.astype(np.float32)),
                         o3d.core.Tensor(m.triangles.astype(np.uint32)))
        dist.append(rs.compute_distance(o3d.core.Tensor(r.points.astype(np.float32))).numpy())
    nearest = np.argmin(np.stack(dist), axis=0)
    names = np.array([m.name for m in scene.meshes])[nearest]
    roles = np.array([m.role for m in scene.meshes])[nearest]
    return r, names, roles


PHANTOM_CASES = [((), 0.25, 0), (("drape",), 0.0, 1), (("hand",), 0.6, 2),
                 (("tube",), 0.8, 1), (("blood",), 1.0, 2), (("blood",), 0.0, 0),
                 (("drape", "hand", "tube", "blood"), 0.4, 5)]


@pytest.mark.slow
@pytest.mark.parametrize("occluders, skin_tone, seed", PHANTOM_CASES)
def test_phantom_subject_matches_skin_and_excludes_large_occluders(occluders, skin_tone, seed):
    r, names, roles = _phantom_case(occluders, skin_tone, seed)
    skin, sel = roles == "subject", r.subject_mask
    iou = (skin & sel).sum() / (skin | sel).sum()
    assert iou >= 0.9, f"IoU {iou:.3f}"
    for occ in set(occluders) & {"drape", "hand", "blood"}:  # large occluders, §IV-A
        o = names == occ
        assert o.sum() > 30
        assert (o & sel).sum() / o.sum() < 0.2, f"{occ}: {(o & sel).sum()} of {o.sum()}"


@pytest.mark.slow
@pytest.mark.xfail(reason="known limitation: on the darkest skin (Fitzpatrick VI) the blood "
                          "film's colour chains into the skin's through blurred boundary "
                          "pixels for this seed (docs/localize.md)", strict=False)
def test_phantom_blood_on_darkest_skin_known_limitation():
    r, names, _ = _phantom_case(("blood",), 1.0, 3)
    o = names == "blood"
    assert (o & r.subject_mask).sum() / o.sum() < 0.2


# --- the real PCL captures ------------------------------------------------------------------

@pytest.mark.parametrize("name", ["table_scene_mug_stereo_textured.pcd",
                                  "milk_cartoon_all_small_clorox.pcd"])
def test_real_captures_give_one_object_not_the_floor(name):
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    from surfcli.runs.clouds import read_cloud

    r = localize_cloud(read_cloud(needs_pcl(name)))
    assert r.frame == "support"
    # the support is the floor or table (normal up the image, OpenCV -y), not the far wall
    assert r.frame_T_input[2, 1] < -0.8
    support = [c for c in r.clusters if c.excluded_because == "support plane"]
    assert support and max(c.n_points for c in support) > 4000
    chosen = r.clusters[r.subject_label]
    assert chosen.eligible and chosen.support_fraction < 0.5
    sub = r.subject.points
    # one object: one piece at 2 cm holds nearly all points, less than 40 cm across
    g = cKDTree(sub).sparse_distance_matrix(cKDTree(sub), 0.02)
    _, comp = connected_components(g, directed=False)
    assert np.bincount(comp).max() >= 0.97 * len(sub)
    assert np.ptp(sub[:, :2], axis=0).max() < 0.4
    # resting on the support
    assert chosen.z_range[0] < 0.08
    # the axis lies along the longest horizontal extent
    xy = sub[:, :2] - r.centroid[:2]
    along = np.ptp(xy @ r.axis[:2])
    across = np.ptp(xy @ np.array([-r.axis[1], r.axis[0]]))
    assert along >= across
    assert r.sweep_length == pytest.approx(along, rel=0.35)
    # not cut off by the image border (milk_cartoon: a box at the left edge was chosen)
    assert chosen.border_fraction is not None and chosen.border_fraction < 0.05
    cut = [c for c in r.clusters if c.excluded_because and "image border" in c.excluded_because]
    if name.startswith("milk"):
        assert cut and all(chosen.centroid[1] < c.centroid[1] for c in cut)  # in front
    cands = r.summary()["support_plane"]["candidates"]
    assert sum(c["rejected_because"] is None for c in cands) == 1


# --- the command ----------------------------------------------------------------------------

@pytest.fixture
def localize_cli(cli):
    return cli


def _write_capture(run_root, name="top"):
    from surfcli.geometry.transforms import pose_from_xyz_rpy
    from surfcli.rig.sim.primitives import cylinder_scene
    from surfcli.rig.sim.raycast import SceneRaycaster
    from surfcli.rig.sim.sensors import SimCamera, get_sensor
    from surfcli.runs.frames import write_frame
    from surfcli.runs.jsonio import write_json
    from surfcli.runs.rundir import RunDir

    run = RunDir(run_root).ensure()
    cam = SimCamera(get_sensor("d435i"), SceneRaycaster(cylinder_scene()), seed=0)
    pose = pose_from_xyz_rpy((0.0, 0.0, 0.45))
    frame = cam.capture(pose)
    d = run.capture_dir(name)
    write_frame(d / "frame_000000.npz", frame)
    write_json(d / "trajectory.json", "trajectory", 1,
               {"frame": "base", "units": "m", "sensor": "d435i", "rig": "sim",
                "base_T_scene": np.eye(4), "tool_T_cam": np.eye(4),
                "poses": [{"index": 0, "file": "frame_000000.npz", "planned_base_T_cam": pose,
                           "base_T_cam": frame.base_T_cam, "timestamp": 0.0}]})
    return run


def test_command_on_a_capture_writes_everything(localize_cli, tmp_path):
    from surfcli.runs.clouds import read_cloud
    from surfcli.runs.jsonio import read_json

    run = _write_capture(tmp_path / "run")
    r = localize_cli("localize", run.root, "--figure", "--json")
    assert r.code == 0, r
    out = json.loads(r.out)
    assert out["frame"] == "base"
    assert abs(out["axis"][0]) > 0.99  # the cylinder lies along x
    # the 0.4 m cylinder spans the sweep; the hull also takes in a few flying pixels at the
    # ends (the sensor model's mixed-depth pixels), as the paper's convex hull would
    assert min(out["start"][0], out["end"][0]) < -0.19
    assert max(out["start"][0], out["end"][0]) > 0.19
    assert out["sweep_length_m"] < 0.5
    d = run.root / "localize"
    doc = read_json(d / "localize.json", "localize", 1)
    assert doc["start"] == out["start"] and doc["source"]["capture"] == "top"
    clusters = read_cloud(d / "clusters.ply")
    assert {"label", "curvature", "subject"} <= set(clusters.attributes)
    assert len(read_cloud(d / "subject.ply")) == out["subject_points"]
    assert (d / "localize.png").stat().st_size > 10000
    assert (run.root / "config" / "localize.json").is_file()
    rec = run.read_manifest()["commands"][-1]
    assert rec["command"] == "localize" and rec["exit_status"] == 0
    # --frames all merges the (single) frame in the base frame: the same answer
    r2 = localize_cli("localize", run.root, "--frames", "all", "--json")
    assert r2.code == 0, r2
    assert np.allclose(json.loads(r2.out)["start"], out["start"], atol=0.01)
    # without --figure no figure is drawn (and the first run's, now stale, is gone); report
    # draws it from the step's outputs
    assert not (d / "localize.png").exists()
    from surfcli.report.localize_figure import localize_figure_png

    png = localize_figure_png(d)
    assert png.startswith(b"\x89PNG\r\n\x1a\n") and len(png) > 10000


def test_command_input_file_and_its_errors(localize_cli, tmp_path, rng):
    from surfcli.runs.clouds import write_cloud

    pts, col, _ = leg_scene(rng)
    f = write_cloud(tmp_path / "scene.ply", Cloud(pts, col))
    r = localize_cli("localize", tmp_path / "r1", "--input", f, "--input-frame", "base",
                     "--json")
    assert r.code == 0, r
    assert json.loads(r.out)["frame"] == "base"

    bare = write_cloud(tmp_path / "bare.ply", Cloud(pts))
    r = localize_cli("localize", tmp_path / "r2", "--input", bare)
    assert r.code == 2 and "no colour" in r.err and "Traceback" not in r.err
    grey = write_cloud(tmp_path / "grey.ply", Cloud(grid(30, 30),
                                                    np.full((900, 3), 90, np.uint8)))
    r = localize_cli("localize", tmp_path / "r3", "--input", grey)
    assert r.code == 2 and "same colour" in r.err
    empty = tmp_path / "empty.ply"
    empty.write_bytes(b"")
    r = localize_cli("localize", tmp_path / "r4", "--input", empty)
    assert r.code == 2 and "empty" in r.err
    few = write_cloud(tmp_path / "few.ply", Cloud(grid(5, 5), noisy_colors(rng, 25, TABLE, 30)))
    r = localize_cli("localize", tmp_path / "r5", "--input", few, "--input-frame", "base")
    assert r.code == 1 and "minimum size" in r.err and "Traceback" not in r.err
    r = localize_cli("localize", tmp_path / "r6", "--input", f, "--alpha", "3")
    assert r.code == 2 and "alpha" in r.err
    r = localize_cli("localize", tmp_path / "r7", "--input", f, "--endpoint-veil-deg", "90")
    assert r.code == 2 and "endpoint_veil_deg" in r.err and not (tmp_path / "r7").exists()
    # a base-frame file has no single viewpoint: the veil rule does not apply, said so
    r = localize_cli("localize", tmp_path / "r8", "--input", f, "--input-frame", "base",
                     "--endpoint-veil-deg", "84.3", "--json")
    assert r.code == 0 and "endpoint_veil_points" not in json.loads(r.out)
    assert "endpoint veil rule not applied" in r.err


def test_command_capture_choice_errors(localize_cli, tmp_path):
    from surfcli.runs.rundir import RunDir

    RunDir(tmp_path / "empty").ensure()
    r = localize_cli("localize", tmp_path / "empty")
    assert r.code == 2 and "no capture" in r.err
    run = _write_capture(tmp_path / "two", "a")
    _write_capture(tmp_path / "two", "b")
    r = localize_cli("localize", run.root)
    assert r.code == 2 and "a, b" in r.err
    r = localize_cli("localize", run.root, "--capture", "c")
    assert r.code == 2 and "captures: a, b" in r.err
    r = localize_cli("localize", tmp_path / "nowhere")
    assert r.code == 2 and "run.json" in r.err


def test_command_refuses_degenerate_clouds(localize_cli, tmp_path, rng):
    """A single point, and many points all at one position (distinct colours, so the
    colour rule does not answer first): one line, exit 2, nothing written to the stage."""
    from surfcli.runs.clouds import write_cloud

    one = write_cloud(tmp_path / "one.ply", Cloud(np.array([[0.1, 0.2, 0.5]]),
                                                 np.array([[200, 30, 30]], np.uint8)))
    same = write_cloud(tmp_path / "same.ply",
                       Cloud(np.tile([[0.1, 0.2, 0.5]], (500, 1)),
                             rng.integers(0, 256, (500, 3)).astype(np.uint8)))
    for f, n_given in ((one, 1), (same, 500)):
        for frame in ("camera", "base"):
            run = tmp_path / f"r_{f.stem}_{frame}"
            r = localize_cli("localize", run, "--input", f, "--input-frame", frame)
            assert r.code == 2, r
            assert "1 distinct position(s)" in r.err and f"({n_given} point(s) given)" in r.err
            assert "Traceback" not in r.err and len(r.err.strip().splitlines()) == 1
            assert not (run / "localize" / "localize.json").exists()


def test_a_thick_body_seen_from_above_rests_on_the_support_and_a_shelf_does_not(rng):
    """A round body 20 cm thick lying on the table (an adult thigh's size), seen from
    straight above: only its upper half is recorded, so its lowest point is 10 cm above
    the table, beyond the 8 cm bound, but at half its height (< 0.7): it rests on the support and
    is the subject. A board 30-32 cm above the table beside it (a shelf) has its lowest
    point in its upper half and is not eligible."""
    r, length = 0.10, 0.5
    table = rng.uniform([-0.4, -0.4], [0.4, 0.4], (40000, 2))
    table = table[~((np.abs(table[:, 0]) < length / 2) & (np.abs(table[:, 1]) < r))]
    table = np.column_stack([table, rng.normal(0, 0.0005, len(table))])
    s = rng.uniform(-length / 2, length / 2, 20000)
    phi = rng.uniform(0, np.pi, len(s))
    body = np.column_stack([s, r * np.cos(phi), r + r * np.sin(phi)])  # its upper half
    board = np.column_stack([rng.uniform(-0.15, 0.15, 6000), rng.uniform(0.2, 0.35, 6000),
                             rng.uniform(0.30, 0.32, 6000)])
    pts = np.vstack([table, body, board])
    col = np.vstack([noisy_colors(rng, len(table), TABLE, 2.0),
                     noisy_colors(rng, len(body), SKIN, 2.0),
                     noisy_colors(rng, len(board), (90, 60, 30), 2.0)])
    res = localize_cloud(Cloud(pts, col), base_T_cloud=np.eye(4))
    chosen = res.clusters[res.subject_label]
    assert chosen.z_range[0] == pytest.approx(r, abs=0.01)          # beyond 8 cm
    assert chosen.extent_m == pytest.approx(length, abs=0.02)
    assert res.sweep_length == pytest.approx(length, abs=0.03)
    shelf = [c for c in res.clusters if c.z_range[0] > 0.25]
    assert shelf and all(not c.eligible and c.excluded_because.startswith("not resting")
                         for c in shelf)
    # the absolute bound alone (the fraction at its most permissive is the bound itself)
    with pytest.raises(NoAnswerError, match="not resting"):
        localize_cloud(Cloud(pts, col), np.eye(4), LocalizeConfig(support_touch_fraction=0.2))
