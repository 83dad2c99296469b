"""Ray casting and the depth-sensor models: known answers on planes and a box.

Scenes are built here from ``Scene``/``SceneMesh`` directly: a large plane at z = 0 and a
10 cm box on it, the camera looking straight down (``pose_from_xyz_rpy``: image x along
base +x, so "left" in the image is base -x).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from surfcli.errors import InputError
from surfcli.geometry.transforms import pose_from_xyz_rpy
from surfcli.rig.protocols import Camera
from surfcli.rig.sim import kernels
from surfcli.rig.sim.raycast import SceneRaycaster
from surfcli.rig.sim.scene import Material, Scene, SceneMesh
from surfcli.rig.sim.sensors import SENSORS, SimCamera, get_sensor, sensor_data

# -- scenes -------------------------------------------------------------------------------------


def plane_mesh(size=6.0, z=0.0, color=(0.6, 0.6, 0.6), name="plane", role="subject",
               material=None, flip=False) -> SceneMesh:
    h = size / 2
    V = np.array([[-h, -h, z], [h, -h, z], [h, h, z], [-h, h, z]])
    T = np.array([[0, 1, 2], [0, 2, 3]])
    if flip:  # wound the other way: the face normal points down
        T = T[:, ::-1]
    return SceneMesh(name, role, V, T, np.tile(color, (4, 1)),
                     material=material or Material())


def box_mesh(size=0.1, center=(0.0, 0.0, 0.05), color=(0.8, 0.7, 0.6)) -> SceneMesh:
    s = size / 2
    V = np.array([[x, y, z] for x in (-s, s) for y in (-s, s) for z in (-s, s)]) + center
    T = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return SceneMesh("box", "subject", V, T, np.tile(color, (8, 1)))


def plane_scene(**kw) -> SceneRaycaster:
    return SceneRaycaster(Scene("plane", [plane_mesh(**kw)]))


@pytest.fixture(scope="module")
def box_rc() -> SceneRaycaster:
    return SceneRaycaster(Scene("box", [plane_mesh(role="table"), box_mesh()]))


def down(z, x=0.0, y=0.0):
    """Camera at height z looking straight down."""
    return pose_from_xyz_rpy([x, y, z])


QUIET = dict(disparity_sigma_px=0.0, disparity_step_px=0.0, flying_pixel_rate=0.0,
             calibration_error_m=0.0)


# -- the ray caster ----------------------------------------------------------------------------


def test_cast_known_plane_distance_normal_colour_label():
    # One triangle with a colour and a label per vertex, wound so its normal points down.
    V = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    C = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    m = SceneMesh("tri", "subject", V, np.array([[0, 2, 1]]), C, labels=np.array([7, 8, 9]),
                  material=Material(ir_albedo=0.3, specularity=0.2))
    rc = SceneRaycaster(Scene("t", [m]))
    o = np.array([[0.2, 0.3, 2.0], [0.7, 0.2, 2.0], [5.0, 5.0, 2.0]])
    h = rc.cast(o, np.tile([0.0, 0.0, -1.0], (3, 1)))
    assert np.allclose(h.t[:2], 2.0) and np.isinf(h.t[2])
    assert list(h.mesh_index) == [0, 0, -1] and h.triangle[2] == -1
    assert np.allclose(h.normal[:2], [0, 0, 1])  # turned towards the ray origin
    assert np.allclose(h.cos_incidence[:2], 1.0)
    # Barycentric colour at (0.2, 0.3): weights 0.5, 0.2, 0.3 on vertices 0, 1, 2.
    assert np.allclose(h.color[0], [0.5, 0.2, 0.3], atol=1e-5)
    assert np.allclose(h.color[2], 0.0)
    assert list(h.label) == [7, 8, -1]  # nearest vertex: 0 for the first, 1 for the second
    assert np.allclose(h.ir_albedo, [0.3, 0.3, 0.0]) and np.allclose(h.specularity[:2], 0.2)


def test_transparent_layers_pass_in_proportion():
    glass = plane_mesh(z=0.5, name="glass", role="occluder",
                       material=Material(transparency=0.5))
    rc = SceneRaycaster(Scene("g", [plane_mesh(), glass]))
    n = 20000
    o = np.tile([0.0, 0.0, 1.0], (n, 1))
    d = np.tile([0.0, 0.0, -1.0], (n, 1))
    assert np.all(rc.cast(o, d).mesh_index == 1)  # without an rng: opaque
    h = rc.cast(o, d, np.random.default_rng(0))
    through = h.mesh_index == 0
    assert abs(through.mean() - 0.5) < 0.02
    assert np.allclose(h.t[through], 1.0, atol=1e-4) and np.allclose(h.t[~through], 0.5)
    assert np.all(h.layers[through] == 1)
    h2 = rc.cast(o, d, np.random.default_rng(0))
    assert np.array_equal(h.mesh_index, h2.mesh_index)


def test_visible_behind_the_box(box_rc):
    pts = np.array([[0.08, 0.0, 0.0], [-0.08, 0.0, 0.0], [0.0, 0.0, 0.1]])
    # From high up on the +x side the box hides the plane point at -x, not the one at +x.
    vis = box_rc.visible(pts, np.array([0.5, 0.0, 0.2]))
    assert list(vis) == [True, False, True]
    assert np.all(box_rc.visible(pts, np.array([0.0, 0.0, 2.0])))


# -- depth noise, range ---------------------------------------------------------------------------


@pytest.mark.parametrize("name,z", [("d435i", 0.3), ("d435i", 0.5), ("d435i", 0.8),
                                    ("phoxi-m", 0.55), ("phoxi-m", 0.65), ("phoxi-m", 0.9)])
def test_plane_depth_rms_and_bias_match_the_model(name, z):
    rc = plane_scene()
    s = get_sensor(name)
    f = s.render(rc, down(z), np.random.default_rng(1))
    v = f.valid()
    assert v.mean() > 0.5
    err = f.depth_m[v].astype(np.float64) - z
    rms = float(np.sqrt(np.mean(err ** 2)))
    want = s.expected_depth_rms(z)
    assert abs(rms / want - 1.0) < 0.2, (rms, want)
    # Unbiased. The phoxi-m's calibration error is a fixed deformation, zero-mean over the
    # whole image but not over the part the projector lights: check the noise without it.
    if s.params["calibration_error_m"]:
        f = get_sensor(name, calibration_error_m=0.0).render(rc, down(z),
                                                             np.random.default_rng(1))
        err = f.depth_m[f.valid()].astype(np.float64) - z
    assert abs(err.mean()) < 0.1 * want
    if name == "d435i":  # Intel's formula, by hand
        assert math.isclose(s.K[0, 0], 424 / math.tan(math.radians(43.5)), rel_tol=1e-9)
        assert math.isclose(want, z ** 2 * math.hypot(0.08, 1 / 32 / math.sqrt(12))
                            / (s.K[0, 0] * 0.05), rel_tol=1e-9)


def test_d435i_minimum_range_from_disparity_search():
    s = get_sensor("d435i")
    assert math.isclose(s.min_range, s.K[0, 0] * 0.05 / 126, rel_tol=1e-9)
    assert 0.175 < s.min_range < 0.18
    rc = plane_scene()
    assert not s.render(rc, down(0.15), np.random.default_rng(0)).valid().any()
    assert s.render(rc, down(0.19), np.random.default_rng(0)).valid().mean() > 0.5


@pytest.mark.parametrize("name,near,inside,far", [("d435i", None, 2.8, 3.2),
                                                  ("phoxi-m", 0.40, 1.05, 1.2)])
def test_nothing_outside_the_range(name, near, inside, far):
    s = get_sensor(name)
    rc = plane_scene()
    for z in (near, far):
        if z is not None:
            assert not s.render(rc, down(z), np.random.default_rng(0)).valid().any()
    f = s.render(rc, down(inside), np.random.default_rng(0))
    assert f.valid().any()
    assert f.depth_m[f.valid()].max() <= s.max_range + 10 * s.expected_depth_rms(inside)


# -- holes --------------------------------------------------------------------------------------


def _box_edges(depth_ideal, row):
    """Columns of the box's left and right edges in one row (depth jumps)."""
    d = depth_ideal[row]
    top = np.flatnonzero((d > 0) & (d < d.max() - 0.05))
    return top.min(), top.max()


def test_stereo_shadow_is_left_of_the_box_as_the_baseline_predicts(box_rc):
    s = get_sensor("d435i", **QUIET)
    f = s.render(box_rc, down(0.5), np.random.default_rng(0))
    row = s.height // 2
    left, right = _box_edges(f.depth_m, row)
    # Band width = f B (1/z_top - 1/z_plane) = 446.8 * 0.05 * (1/0.4 - 1/0.5) = 11.2 px.
    band = s.K[0, 0] * s.baseline_m * (1 / 0.4 - 1 / 0.5)
    assert 11.0 < band < 11.4
    v = f.valid()[row]
    assert not v[left - int(band) + 1:left].any()  # the shadow, just left of the box
    assert v[left - int(band) - 3:left - int(band) - 1].all()  # and no wider
    assert v[right + 1:right + 15].all()  # nothing on the right side
    # The left image edge: the right imager does not see the first f B / z columns.
    assert not f.valid()[:, :int(s.K[0, 0] * 0.05 / 0.5) - 1].any()


def test_image_space_shadows_equal_the_exact_ray_cast(box_rc):
    for name, z, pose_rpy in (("d435i", 0.5, None), ("d435i", 0.45, (0.3, -0.2, 0.5)),
                              ("phoxi-m", 0.65, (0.1, 0.25, 0.0))):
        T = pose_from_xyz_rpy([0.03, -0.02, z], pose_rpy)
        a = get_sensor(name, shadow_mode="image").render(box_rc, T, np.random.default_rng(3))
        b = get_sensor(name, shadow_mode="raycast").render(box_rc, T, np.random.default_rng(3))
        n_shadow = int((~b.valid()).sum())
        assert n_shadow > 100
        assert np.array_equal(a.valid(), b.valid()), (name, int((a.valid() != b.valid()).sum()))
        assert np.array_equal(a.depth_m, b.depth_m)


def test_phoxi_projector_shadow_left_of_the_box(box_rc):
    s = get_sensor("phoxi-m", **QUIET)
    f = s.render(box_rc, down(0.65), np.random.default_rng(0))
    row = s.height // 2
    left, right = _box_edges(f.depth_m, row)
    band = s.K[0, 0] * s.baseline_m * (1 / 0.55 - 1 / 0.65)  # ~115 px at 1032x772
    v = f.valid()[row]
    assert not v[left - int(band) + 2:left].any()
    assert v[right + 1:right + 30].all()


def test_grazing_incidence_drops_out():
    s = get_sensor("d435i")
    rc = plane_scene(size=20.0)
    # Tilt the camera 70 deg from the vertical: incidence angles ~40-90 deg over the image.
    T = pose_from_xyz_rpy([0.0, 0.0, 0.4], (math.radians(70.0), 0.0, 0.0))
    f = s.render(rc, T, np.random.default_rng(0))
    # Incidence angle per pixel from the ray directions (plane normal = base z).
    u, v = np.meshgrid(np.arange(s.width), np.arange(s.height))
    d = np.stack(((u - s.K[0, 2]) / s.K[0, 0], (v - s.K[1, 2]) / s.K[1, 1],
                  np.ones_like(u, float)), -1) @ T[:3, :3].T
    theta = np.degrees(np.arccos(np.clip(-d[..., 2] / np.linalg.norm(d, axis=-1), -1, 1)))
    hit = d[..., 2] < 0
    ok = f.valid()
    band = hit & (theta > 66) & (theta < 79)
    assert ok[hit & (theta < 60)].mean() > 0.97
    assert 0.05 < ok[band].mean() < 0.95
    assert not ok[hit & (theta > 80.5)].any()
    # Dropout rises with the angle.
    a = ok[hit & (theta > 66) & (theta < 70)].mean()
    b = ok[hit & (theta > 75) & (theta < 79)].mean()
    assert a > b + 0.2


def test_dark_and_specular_surfaces_lose_depth():
    for mat in (Material(ir_albedo=0.03), Material(specularity=1.0)):
        s = get_sensor("d435i")
        f = s.render(plane_scene(material=mat), down(0.5), np.random.default_rng(0))
        assert f.valid().mean() < 0.35
    s = get_sensor("d435i")
    dim = s.render(plane_scene(material=Material(ir_albedo=0.25)), down(0.5),
                   np.random.default_rng(0))
    err = dim.depth_m[dim.valid()] - 0.5
    assert np.sqrt(np.mean(err ** 2)) > 1.5 * s.expected_depth_rms(0.5)  # noisier


# -- flying pixels ----------------------------------------------------------------------------


def test_flying_pixels_at_box_edges_only_when_enabled(box_rc):
    ideal = get_sensor("d435i", **QUIET).render(box_rc, down(0.5), np.random.default_rng(0))

    def stray(**kw):
        f = get_sensor("d435i", **kw).render(box_rc, down(0.5), np.random.default_rng(0))
        both = f.valid() & ideal.valid()
        return both & (np.abs(f.depth_m - ideal.depth_m) > 0.02)

    fly = stray()
    assert fly.sum() > 20
    r, c = np.nonzero(fly)
    # Every one is within a pixel of the box outline (the ideal depth jumps there).
    jump = np.zeros(ideal.shape, bool)
    dz = np.abs(np.diff(ideal.depth_m, axis=1)) > 0.05
    jump[:, 1:] |= dz
    jump[:, :-1] |= dz
    dz = np.abs(np.diff(ideal.depth_m, axis=0)) > 0.05
    jump[1:] |= dz
    jump[:-1] |= dz
    assert jump[r, c].all()
    assert not stray(flying_pixel_rate=0.0).any()


# -- colour ------------------------------------------------------------------------------------


def test_red_plane_comes_back_red():
    rc = plane_scene(color=(0.9, 0.1, 0.1))
    for name in SENSORS:
        s = get_sensor(name)
        f = s.render(rc, down(0.6), np.random.default_rng(0))
        c = f.color[s.height // 4:3 * s.height // 4, s.width // 4:3 * s.width // 4]
        mean = c.reshape(-1, 3).mean(axis=0)
        assert f.color.dtype == np.uint8 and f.color.shape == (s.height, s.width, 3)
        assert mean[0] > 180 and mean[1] < 60 and mean[2] < 60, (name, mean)


def test_colour_registration_offset_shifts_the_image(box_rc):
    quiet = dict(color_read_noise=0.0, color_shot_noise=0.0, color_gain_sigma=0.0)
    a = get_sensor("d435i", color_offset_px=0, **quiet).render(box_rc, down(0.5),
                                                               np.random.default_rng(0))
    b = get_sensor("d435i", color_offset_px=[3, 2], **quiet).render(box_rc, down(0.5),
                                                                   np.random.default_rng(0))
    assert np.array_equal(b.color[:-2, :-3], a.color[2:, 3:])
    c = get_sensor("d435i", color_offset_px=[0.5, 0], **quiet).render(
        box_rc, down(0.5), np.random.default_rng(0))
    mid = (a.color[:, :-1].astype(int) + a.color[:, 1:]) / 2
    assert np.abs(c.color[:, :-1] - mid).max() <= 1.0


# -- the camera, determinism, registry -------------------------------------------------------------


def test_sim_camera_is_a_camera_and_deterministic(box_rc):
    cam = SimCamera("d435i", box_rc, seed=7)
    assert isinstance(cam, Camera)
    T = down(0.5, 0.01, 0.02)
    f1, f2 = cam.capture(T), cam.capture(T)
    g1 = SimCamera("d435i", box_rc, seed=7).capture(T)
    assert np.array_equal(f1.depth_m, g1.depth_m) and np.array_equal(f1.color, g1.color)
    assert not np.array_equal(f1.depth_m, f2.depth_m)  # the next frame has fresh noise
    assert f1.depth_m.dtype == np.float32 and f1.sensor == "d435i"
    assert np.array_equal(f1.base_T_cam, T) and np.array_equal(f1.base_T_cam_true, T)
    assert np.array_equal(f1.K, cam.K)
    d = cam.describe()
    assert d["seed"] == 7 and d["model"] == "d435i"
    json.dumps(d)  # JSON-serialisable for rig.json


def test_frame_points_lie_on_the_plane():
    s = get_sensor("phoxi-m", **QUIET)
    T = pose_from_xyz_rpy([0.1, -0.05, 0.6], (0.2, -0.1, 0.4))
    f = s.render(plane_scene(), T, np.random.default_rng(0))
    pts, _ = f.points_base()
    assert len(pts) > 1000 and np.abs(pts[:, 2]).max() < 1e-4


def test_unknown_sensor_and_parameter_are_refused_with_the_valid_names():
    with pytest.raises(InputError) as e:
        get_sensor("kinect")
    assert "d435i" in str(e.value) and "phoxi-m" in str(e.value)
    with pytest.raises(InputError) as e:
        get_sensor("d435i", disparity_sigma=0.1)
    assert "disparity_sigma_px" in str(e.value) and "flying_pixel_rate" in str(e.value)
    with pytest.raises(InputError) as e:
        get_sensor("phoxi-m", resolution="640x480")
    assert "2064x1544" in str(e.value)


def test_every_parameter_has_a_source_and_resolutions_select_size():
    data = sensor_data()
    for name, entry in data["sensors"].items():
        for k, v in entry["params"].items():
            assert set(v) >= {"value", "source"} and v["source"].strip(), (name, k)
    full = get_sensor("phoxi-m", resolution="2064x1544")
    assert (full.width, full.height) == (2064, 1544)
    half = get_sensor("phoxi-m")
    assert (half.width, half.height) == (1032, 772)
    # The depth noise of structured light is given in depth, so it is the same at both.
    assert math.isclose(full.expected_depth_rms(0.65), half.expected_depth_rms(0.65))
    assert math.isclose(half.expected_depth_rms(0.65), math.hypot(1e-4, 1e-4))
    assert half.depth_scale == 2e-5 and get_sensor("d435i").depth_scale == 1e-4


# -- compiled loops ------------------------------------------------------------------------------


def _mixed_scene() -> SceneRaycaster:
    """A table, a box with per-vertex colours (the barycentric colour path), a dark
    specular tile and a half-transparent pane: every branch of the per-pixel steps."""
    box = box_mesh()
    box.vertex_colors = np.random.default_rng(5).uniform(0.1, 0.9, (8, 3))
    tile = plane_mesh(size=0.08, z=0.001, name="tile", role="occluder",
                      material=Material(ir_albedo=0.12, specularity=0.6))
    tile.vertices = tile.vertices + [0.09, 0.06, 0.0]
    pane = plane_mesh(size=0.1, z=0.2, name="pane", role="occluder",
                      material=Material(transparency=0.5))
    pane.vertices = pane.vertices + [-0.08, -0.05, 0.0]
    return SceneRaycaster(Scene("mixed", [plane_mesh(role="table"), box, tile, pane]))


@pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="numba not installed: numpy steps only")
@pytest.mark.parametrize("name,kw,xyz,rpy", [
    ("d435i", {}, (0.03, -0.02, 0.5), None),
    ("d435i", {}, (0.02, 0.01, 0.45), (0.3, -0.2, 0.5)),
    ("d435i", {"color_offset_px": [-3, 2], "noise_corr_sigma_px": 0.0}, (0.0, 0.0, 0.4), None),
    ("d435i", {"color_offset_px": [0.5, 0], "color_read_noise": 0.0, "color_shot_noise": 0.0,
               "disparity_sigma_px": 0.0}, (0.01, 0.0, 0.35), (0.0, 0.2, 0.0)),
    ("phoxi-m", {}, (0.03, -0.02, 0.65), (0.1, 0.25, 0.0)),
])
def test_compiled_loops_give_the_numpy_frames_bit_for_bit(name, kw, xyz, rpy):
    T = pose_from_xyz_rpy(list(xyz), rpy)
    fast_rc, ref_rc = _mixed_scene(), _mixed_scene()
    ref_rc.use_kernels = False
    fast, ref = get_sensor(name, **kw), get_sensor(name, **kw)
    ref.use_kernels = False
    for seed in (0, 1):
        a = fast.render(fast_rc, T, np.random.default_rng(seed))
        b = ref.render(ref_rc, T, np.random.default_rng(seed))
        assert 0.2 < a.valid().mean() < 0.99  # something of every kind of hole
        assert np.array_equal(a.depth_m, b.depth_m), int((a.depth_m != b.depth_m).sum())
        assert np.array_equal(a.color, b.color), int((a.color != b.color).sum())
        assert a.depth_m.dtype == np.float32 and a.color.dtype == np.uint8


@pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="numba not installed: numpy steps only")
def test_compiled_rays_are_open3ds_pinhole_rays():
    fast, ref = get_sensor("d435i"), get_sensor("d435i")
    ref.use_kernels = False
    rng = np.random.default_rng(0)
    for _ in range(5):
        T = pose_from_xyz_rpy(list(rng.normal(size=3)), tuple(rng.uniform(-3, 3, size=3)))
        assert np.array_equal(fast._rays(T), ref._rays(T))


@pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="numba not installed: numpy steps only")
def test_compiled_incidence_equals_numpy_including_misses(box_rc):
    s = get_sensor("d435i")
    rays = s._rays(down(0.5))
    rays[:1000, 5] *= -1  # pointing up: misses, zero normals
    box_rc.use_kernels = True
    a = box_rc.cast_rays(rays, direction_norm=s._dir_norm)
    box_rc.use_kernels = False
    try:
        b = box_rc.cast_rays(rays, direction_norm=s._dir_norm)
    finally:
        box_rc.use_kernels = True
    assert np.array_equal(a.cos_incidence, b.cos_incidence)
    assert np.array_equal(a.normal, b.normal)
    assert np.all(a.cos_incidence[:1000] == 0) and np.all(a.normal[:1000] == 0)


# -- the projected first hits (surfcli/rig/sim/raster.py) against Embree ----------------------


def _first_hits_both(rc: SceneRaycaster, T: np.ndarray, name: str = "d435i"):
    s = get_sensor(name)
    rays = s._rays(T)
    pin = (s.K, np.linalg.inv(T), s.width, s.height)
    rc.primary = "raster"
    a = {k: v.copy() for k, v in rc._raw_cast(rays, pin).items()}
    # The raster's own hits are consistent: the barycentric point is the ray's point at t.
    hit = np.flatnonzero(np.isfinite(a["t_hit"]))[::97]
    gtri = rc._tri_offset[rc._mesh_of(a["geometry_ids"][hit])] + \
        a["primitive_ids"][hit].astype(np.int64)
    V = np.concatenate([m.vertices for m in rc.scene.meshes])[rc._tris[gtri]]
    u, v = a["primitive_uvs"][hit, :1], a["primitive_uvs"][hit, 1:]
    p_uv = (1 - u - v) * V[:, 0] + u * V[:, 1] + v * V[:, 2]
    p_t = rays[hit, :3] + a["t_hit"][hit, None] * rays[hit, 3:]
    assert np.abs(p_uv - p_t).max() < 5e-6
    rc.primary = "embree"
    try:
        b = {k: v.copy() for k, v in rc._raw_cast(rays, pin).items()}
    finally:
        rc.primary = "raster"
    return a, b


def _assert_same_first_hits(a, b):
    n = len(a["t_hit"])
    ha, hb = np.isfinite(a["t_hit"]), np.isfinite(b["t_hit"])
    assert (ha != hb).sum() <= 1e-4 * n  # only rays through a silhouette edge may differ
    both = ha & hb
    same = both & (a["primitive_ids"] == b["primitive_ids"]) \
        & (a["geometry_ids"] == b["geometry_ids"])
    assert (both & ~same).sum() <= 1e-3 * both.sum()  # shared edges: either triangle
    ta, tb = a["t_hit"][same], b["t_hit"][same]
    assert np.all(np.abs(ta - tb) <= 1e-5 * tb)  # Embree's float32 rounding
    # Barycentrics of tiny triangles carry Embree's float32 error divided by their size.
    assert np.abs(a["primitive_uvs"][same] - b["primitive_uvs"][same]).max() < 1e-2
    assert np.abs(a["primitive_normals"][same] - b["primitive_normals"][same]).max() < 1e-3
    assert np.all(a["geometry_ids"][~ha] == 0xFFFFFFFF)
    assert np.all(a["primitive_ids"][~ha] == 0xFFFFFFFF)
    assert np.all(a["primitive_uvs"][~ha] == 0) and np.all(a["primitive_normals"][~ha] == 0)
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
    return both.mean()


@pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="numba not installed: Embree only")
@pytest.mark.parametrize("xyz,rpy", [((0.03, -0.02, 0.5), None), ((0.02, 0.01, 0.3),
                                     (0.3, -0.2, 0.5)), ((0.0, 0.1, 0.12), (1.2, 0.0, 0.0))])
def test_projected_first_hits_are_embrees_on_the_box_scene(xyz, rpy):
    a, b = _first_hits_both(_mixed_scene(), pose_from_xyz_rpy(list(xyz), rpy))
    assert _assert_same_first_hits(a, b) > 0.5


@pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="numba not installed: Embree only")
def test_projected_first_hits_are_embrees_on_phantoms():
    from surfcli.rig.sim.phantoms import make_phantom

    leg = SceneRaycaster(make_phantom("leg", 0))
    _assert_same_first_hits(*_first_hits_both(leg, down(0.55)))
    _assert_same_first_hits(*_first_hits_both(leg, pose_from_xyz_rpy([0.05, 0.1, 0.4],
                                                                      (0.4, 0.2, 1.0))))
    wound = SceneRaycaster(make_phantom("wound-pressure", 0))
    c = np.mean(np.concatenate([m.vertices for m in wound.scene.meshes
                                if m.role == "wound"]), axis=0)
    from surfcli.geometry.transforms import look_at

    T = look_at(c + [0.0, -0.3, 0.55], c, up=(0.0, 1.0, 0.0))
    assert _assert_same_first_hits(*_first_hits_both(wound, T, "phoxi-m")) > 0.5


@pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="numba not installed: Embree only")
def test_projected_first_hits_of_a_triangle_reaching_behind_the_camera():
    # A tilted camera 5 cm above a 6 m plane: the plane's triangles have corners behind the
    # camera, so they have no bounded image and every pixel's ray is tested.
    rc = plane_scene()
    T = pose_from_xyz_rpy([0.0, 0.0, 0.05], (1.3, 0.0, 0.0))
    cam = np.linalg.inv(T)
    z = (rc.scene.meshes[0].vertices @ cam[:3, :3].T + cam[:3, 3])[:, 2]
    assert (z < 0).any() and (z > 0).any()
    a, b = _first_hits_both(rc, T)
    hit = _assert_same_first_hits(a, b)
    assert 0.2 < hit < 0.9  # the horizon crosses the image


@pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="numba not installed: Embree only")
def test_projected_first_hits_known_plane_depth():
    rc = plane_scene()
    s = get_sensor("d435i")
    T = down(0.5, 0.01, -0.02)
    h = rc.cast_rays(s._rays(T), pinhole=(s.K, np.linalg.inv(T), s.width, s.height))
    assert np.all(h.mesh_index == 0)
    assert np.abs(h.t - 0.5).max() < 1e-6  # directions have camera z = 1: t is the depth
    assert np.allclose(np.abs(h.normal[:, 2]), 1.0)
    with pytest.raises(ValueError, match="rays must be"):
        rc._raw_cast(s._rays(T)[:-1], (s.K, np.linalg.inv(T), s.width, s.height))


@pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="numba not installed: Embree only")
def test_frames_with_projected_or_embree_first_hits_agree():
    T = pose_from_xyz_rpy([0.03, -0.02, 0.45], (0.2, -0.1, 0.3))
    fa, fb = _mixed_scene(), _mixed_scene()
    fb.primary = "embree"
    s = get_sensor("d435i")
    a = s.render(fa, T, np.random.default_rng(3))
    b = s.render(fb, T, np.random.default_rng(3))
    va, vb = a.depth_m > 0, b.depth_m > 0
    assert (va != vb).mean() < 1e-3
    both = va & vb
    assert np.quantile(np.abs(a.depth_m[both] - b.depth_m[both]), 0.999) < 1e-5


@pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="numba not installed: Embree only")
def test_back_faces_of_closed_meshes_are_culled_only_from_outside():
    from surfcli.rig.sim.raster import _closed_orientation

    box = box_mesh(size=0.2, center=(0.0, 0.0, 0.102))  # floor 2 mm above the table
    assert _closed_orientation(box.triangles, box.vertices) == 1.0
    assert _closed_orientation(box.triangles[:, ::-1], box.vertices) == -1.0
    assert _closed_orientation(box.triangles[:-1], box.vertices) == 0.0  # a hole
    assert _closed_orientation(plane_mesh().triangles, plane_mesh().vertices) == 0.0
    rc = SceneRaycaster(Scene("box", [plane_mesh(role="table"), box]))
    # From outside, above: the box's top at z = 0.202 (front faces only are drawn).
    a, b = _first_hits_both(rc, down(0.5))
    _assert_same_first_hits(a, b)
    assert np.isclose(np.nanmin(np.where(np.isfinite(a["t_hit"]), a["t_hit"], np.nan)), 0.298,
                      atol=1e-6)
    # From inside the box: its inside (floor at z = 0.002) is what the camera sees.
    a, b = _first_hits_both(rc, down(0.15))
    _assert_same_first_hits(a, b)
    assert np.all(np.isfinite(a["t_hit"]))
    centre = (240 * 848 + 424)
    assert abs(a["t_hit"][centre] - 0.148) < 1e-6 and a["geometry_ids"][centre] == 1
