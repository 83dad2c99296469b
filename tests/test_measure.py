"""``surfcli measure``: known-answer wounds (a spherical cap and a cylindrical pit in flat skin,
as clouds, a mesh and a noisy cloud; a circular rim polyline), bad input, and the command."""

from __future__ import annotations

import json
import numpy as np
import pytest

from surfcli.errors import InputError, NoAnswerError
from surfcli.measure.wound import measure_wound
from surfcli.runs.jsonio import schema_name

SKIN = np.array([205, 160, 140], np.uint8)
RED = np.array([180, 35, 35], np.uint8)
YELLOW = np.array([215, 190, 100], np.uint8)
STEP = 0.0005
HALF = 0.045


def _grid(step=STEP):
    x = np.arange(-HALF, HALF + 1e-9, step)
    X, Y = np.meshgrid(x, x, indexing="ij")
    return X.ravel(), Y.ravel()


def cap_cloud(a=0.02, h=0.008, noise=0.0, seed=0, step=STEP):
    """Flat skin z = 0 with a spherical-cap pit (opening radius a, depth h), red inside
    (yellow in the half x > 0.01), on a ``step`` grid."""
    x, y = _grid(step)
    r = np.hypot(x, y)
    R = (a * a + h * h) / (2 * h)
    z = np.where(r < a, -(np.sqrt(np.maximum(R * R - r * r, 0)) - (R - h)), 0.0)
    z = z + np.random.default_rng(seed).normal(0, noise, len(z)) if noise else z
    col = np.where((r < a)[:, None], np.where((x > 0.01)[:, None], YELLOW, RED), SKIN)
    truth = {"opening_area": np.pi * a * a, "perimeter": 2 * np.pi * a,
             "bed_area": np.pi * (a * a + h * h), "max_depth": h,
             "volume": np.pi * h * (3 * a * a + h * h) / 6, "length": 2 * a, "width": 2 * a}
    return np.column_stack((x, y, z)), col.astype(np.uint8), truth


def pit_cloud(a=0.015, h=0.006, wall_to=None):
    """Flat skin with a cylindrical pit (radius a, depth h): skin and floor on the grid,
    the wall sampled at 0.5 mm from the rim down to ``wall_to`` (default: the floor)."""
    x, y = _grid()
    r = np.hypot(x, y)
    z = np.where(r < a, -h, 0.0)
    w = h if wall_to is None else wall_to
    n_t, n_z = int(2 * np.pi * a / STEP), int(w / STEP)
    t, zz = np.meshgrid(np.linspace(0, 2 * np.pi, n_t, endpoint=False),
                        np.linspace(-w, 0, n_z, endpoint=False)[1:], indexing="ij")
    wall = np.column_stack((a * np.cos(t.ravel()), a * np.sin(t.ravel()), zz.ravel()))
    pts = np.vstack((np.column_stack((x, y, z)), wall))
    col = np.vstack((np.where((r < a)[:, None], RED, SKIN), np.tile(RED, (len(wall), 1))))
    truth = {"opening_area": np.pi * a * a, "perimeter": 2 * np.pi * a,
             "bed_area": np.pi * a * a + 2 * np.pi * a * h, "max_depth": h,
             "volume": np.pi * a * a * h}
    return pts, col.astype(np.uint8), truth


def _check(m, truth, rel=0.015, depth_tol=2e-4):
    q = m.measures
    for name, want in truth.items():
        got = q[name]["value"]
        if name == "max_depth":
            assert abs(got - want) <= depth_tol, (name, got, want)
        else:
            assert abs(got - want) <= rel * want, (name, got, want, (got - want) / want)


def test_spherical_cap_cloud():
    pts, col, truth = cap_cloud()
    m = measure_wound(pts, col)
    _check(m, truth)
    assert m.complete and m.missing == []
    assert m.measures["opening_area_projected"]["value"] == pytest.approx(
        truth["opening_area"], rel=0.01)
    # mean depth = volume / plan area; tissue: the yellow half-plane x > 1 cm of the disc
    q = m.measures
    assert q["mean_depth"]["value"] == pytest.approx(q["volume"]["value"] /
                                                     truth["opening_area"], rel=0.02)
    assert m.tissue["black"] == 0
    assert 0.15 < m.tissue["yellow"] < 0.35 and m.tissue["red"] > 0.6
    assert q["undermined_volume"]["value"] == 0


def test_spherical_cap_noisy_cloud_within_uncertainty():
    pts, col, truth = cap_cloud(noise=0.0002, seed=3)
    m = measure_wound(pts, col)
    _check(m, truth, rel=0.03, depth_tol=5e-4)
    for name in ("opening_area", "volume", "max_depth", "perimeter"):
        q = m.measures[name]
        assert abs(q["value"] - truth[name]) <= 2 * q["uncertainty"], name
    assert m.sigma_h == pytest.approx(0.0002, rel=0.5)   # the skin model sees the noise


def test_cylindrical_pit_cloud():
    """A vertical wall: its area comes from the triangles between the rim's and the bed's
    top points; the volume loses the half pixel along the wall where the wall's top is the
    pixel's top (px / a = 1.7 % here)."""
    pts, col, truth = pit_cloud()
    m = measure_wound(pts, col)
    vol = truth.pop("volume")
    _check(m, truth, rel=0.02, depth_tol=3e-4)
    assert m.measures["volume"]["value"] == pytest.approx(vol, rel=0.03)


def test_tilted_cap_is_measured_in_the_skin_frame():
    """A rigid motion of the recording changes no measure."""
    pts, col, truth = cap_cloud()
    ang = np.radians(35)
    R = np.array([[1, 0, 0], [0, np.cos(ang), -np.sin(ang)], [0, np.sin(ang), np.cos(ang)]])
    m = measure_wound(pts @ R.T + [0.3, -0.2, 0.5], col)
    _check(m, truth, rel=0.02)


def test_rim_polyline_circle_known_perimeter():
    pts, col, truth = cap_cloud()
    t = np.linspace(0, 2 * np.pi, 721)       # closed: the last point repeats the first
    a = 0.02
    rim = np.column_stack((a * np.cos(t), a * np.sin(t), np.zeros_like(t)))[:-1]
    m = measure_wound(pts, None, rim=rim)
    assert m.rim_source == "polyline"
    assert m.measures["perimeter"]["value"] == pytest.approx(2 * np.pi * a, rel=0.002)
    assert m.measures["opening_area"]["value"] == pytest.approx(np.pi * a * a, rel=0.005)
    assert m.measures["volume"]["value"] == pytest.approx(truth["volume"], rel=0.02)


def test_no_wound_colour_is_no_answer():
    pts, col, _ = cap_cloud()
    col[:] = SKIN
    with pytest.raises(NoAnswerError, match="rim not found"):
        measure_wound(pts, col)


def test_read_rim_refuses_open_and_malformed(tmp_path):
    from surfcli.measure.rim import read_rim

    t = np.linspace(0, 1.5 * np.pi, 100)          # three quarters of a circle
    open_ = tmp_path / "open.json"
    open_.write_text(json.dumps({"points": np.column_stack(
        (0.02 * np.cos(t), 0.02 * np.sin(t), 0 * t)).tolist()}))
    with pytest.raises(InputError, match="not closed"):
        read_rim(open_)
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2\n3 4\n")
    with pytest.raises(InputError):
        read_rim(bad)
    nan = tmp_path / "nan.json"
    nan.write_text("[[0, 0, NaN]]")
    with pytest.raises(InputError):
        read_rim(nan)


# ---- the stage and the command ----------------------------------------------------------


def _write_cloud(path, pts, col):
    from surfcli.runs.clouds import Cloud, write_cloud

    return write_cloud(path, Cloud(pts, col))




def test_stage_on_a_mesh_input(tmp_path):
    """The cap as a triangle mesh with vertex colours: sampled, then measured."""
    import open3d as o3d

    from surfcli.runs.rundir import RunDir
    from surfcli.stages import measure as stage

    step = 0.001
    pts, col, truth = cap_cloud(step=step)
    n = int(round(2 * HALF / step)) + 1
    idx = np.arange(n * n).reshape(n, n)
    q = np.column_stack((idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(),
                         idx[:-1, 1:].ravel()))
    tri = np.vstack((q[:, [0, 1, 2]], q[:, [0, 2, 3]]))
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(pts),
                                     o3d.utility.Vector3iVector(tri))
    mesh.vertex_colors = o3d.utility.Vector3dVector(col / 255.0)
    path = tmp_path / "cap_mesh.ply"
    o3d.io.write_triangle_mesh(str(path), mesh)
    res = stage.run(RunDir(tmp_path / "run"), stage.Config(input=str(path), figure=False))
    body = json.loads((tmp_path / "run" / "measure" / "measure.json").read_text())
    assert body["input_kind"] == "mesh" and res.body == body
    for name, want in truth.items():
        got = body["measures"][name]["value"]
        tol = 2e-4 if name == "max_depth" else 0.02 * want
        assert abs(got - want) <= tol, (name, got, want)


def test_cli_json_is_measure_json_and_bad_inputs(tmp_path, cli):
    def _cli(*args):
        r = cli("measure", *args)
        r.returncode, r.stdout, r.stderr = r.code, r.out, r.err
        return r

    pts, col, truth = cap_cloud(step=0.001)
    cloud = _write_cloud(tmp_path / "cap.ply", pts, col)
    run = tmp_path / "run"
    r = _cli(run, "--input", cloud, "--json")
    assert r.returncode == 0, r.stderr
    body = json.loads(r.stdout)
    assert body == json.loads((run / "measure" / "measure.json").read_text())
    assert body["schema"] == "surfcli/measure@1" and body["rim"]["source"] == "colour"
    assert set(body["measures"]) >= {"perimeter", "opening_area", "opening_area_projected",
                                     "bed_area", "length", "width", "max_depth", "mean_depth",
                                     "volume", "undermined_volume", "undermining_extent"}
    rim = json.loads((run / "measure" / "rim.json").read_text())
    assert rim["schema"] == "surfcli/measure-rim@1" and rim["closed"]
    assert (run / "measure" / "measure.png").stat().st_size > 1000
    before = (run / "measure" / "measure.json").read_bytes()

    # a malformed input file: exit 2, one line, nothing lost
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 10\n"
                    b"property float x\nend_header\n\x00\x01")
    r = _cli(run, "--input", bad)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert (run / "measure" / "measure.json").read_bytes() == before
    # a rim polyline that is not closed: exit 2
    t = np.linspace(0, np.pi, 50)
    rim_file = tmp_path / "rim.txt"
    rim_file.write_text("\n".join(f"{0.02 * np.cos(a)} {0.02 * np.sin(a)} 0" for a in t))
    r = _cli(run, "--input", cloud, "--rim-file", rim_file)
    assert r.returncode == 2 and "not closed" in r.stderr
    # no wound recording in the run (a run directory without nbv/final.ply): exit 2
    r = _cli(run)
    assert r.returncode == 2 and "no wound recording" in r.stderr
    # no wound in the cloud (rim not found): exit 1, saying why
    skin = _write_cloud(tmp_path / "skin.ply", pts, np.tile(SKIN, (len(pts), 1)))
    r = _cli(run, "--input", skin, "--json")
    assert r.returncode == 1 and "rim not found" in r.stderr
    assert json.loads(r.stdout)["exit_code"] == 1
    assert (run / "measure" / "measure.json").read_bytes() == before
    # --compare needs two runs
    r = _cli(run, "--compare")
    assert r.returncode == 2


def _bumpy(pts):
    """Skin bumps 38-45 mm from the wound (outside the 15 mm skin-model ring, inside the
    60 mm registration ring) so that a rigid motion between visits is observable."""
    x, y = pts[:, 0], pts[:, 1]
    z = pts[:, 2].copy()
    for cx, cy, amp in ((0.040, 0.010, 0.004), (-0.015, 0.041, 0.003), (-0.030, -0.032, 0.005)):
        z += amp * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * 0.004 ** 2))
    return np.column_stack((x, y, z))


def test_compare_repeat_with_motion_and_shrunk_wound(tmp_path):
    from surfcli.runs.rundir import RunDir
    from surfcli.stages import measure as stage

    def visit(name, pts, col):
        d = tmp_path / name
        f = _write_cloud(tmp_path / f"{name}.ply", pts, col)
        stage.run(RunDir(d), stage.Config(input=str(f), figure=False))
        return d

    pa, ca, ta = cap_cloud(noise=0.0001, seed=1, step=0.001)
    a = visit("a", _bumpy(pa), ca)
    # the same wound, other noise, the patient turned by 30 deg and moved
    pb, cb, _ = cap_cloud(noise=0.0001, seed=2, step=0.001)
    ang = np.radians(30)
    R = np.array([[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1]])
    t = np.array([0.05, -0.02, 0.01])
    b = visit("b", _bumpy(pb) @ R.T + t, cb)
    res = stage.run(RunDir(b), stage.Config(compare=(str(a), str(b))))
    body = json.loads((b / "measure" / "compare.json").read_text())
    assert res.body == body and body["schema"] == "surfcli/measure-compare@1"
    reg = body["registration"]
    assert reg["ok"] and reg["rotation_deg"] == pytest.approx(30, abs=1.0)
    T = np.asarray(reg["dst_T_src"])
    assert np.allclose(T[:3, :3], R.T, atol=0.02) and np.allclose(T[:3, 3], -R.T @ t, atol=1e-3)
    for name, c in body["changes"].items():
        assert abs(c["change"]) <= c["uncertainty"], (name, c)
    assert (b / "measure" / "difference.ply").is_file()
    # a wound shrunk from 20 to 18 mm radius (same depth): the change recovered within 5 %
    pc, cc, tc = cap_cloud(a=0.018, noise=0.0001, seed=3, step=0.001)
    c_dir = visit("c", _bumpy(pc), cc)
    stage.run(RunDir(c_dir), stage.Config(compare=(str(a), str(c_dir))))
    ch = json.loads((c_dir / "measure" / "compare.json").read_text())["changes"]
    for name in ("opening_area", "volume", "perimeter"):
        want = tc[name] - ta[name]
        assert ch[name]["change"] == pytest.approx(want, rel=0.05), name
    want = tc["bed_area"] - ta["bed_area"]   # the bed area's change is the smallest of its
    assert ch["bed_area"]["change"] == pytest.approx(want, rel=0.10)   # two large terms
    assert body["complete"] and body["visits"]["a"] == {"complete": True, "missing": []}
    # a second visit whose recording missed part of the bed: the comparison says so
    r = np.hypot(pc[:, 0], pc[:, 1])
    hole = (r > 0.012) & (r < 0.016) & (np.abs(np.arctan2(pc[:, 1], pc[:, 0])) < np.pi / 4)
    d_dir = visit("d", _bumpy(pc)[~hole], cc[~hole])
    res = stage.run(RunDir(d_dir), stage.Config(compare=(str(a), str(d_dir))))
    assert not res.body["complete"] and res.body["visits"]["a"]["complete"]
    missing = res.body["visits"]["b"]["missing"]
    assert not res.body["visits"]["b"]["complete"] and "not seen" in missing[0]
    assert any(w.startswith("visit b is incomplete") and missing[0] in w for w in res.warnings)


# ---- the skin model, a curved skin, a jittered wall -------------------------------------


def test_quadric_skin_recovers_a_cylinder_and_a_sphere_exactly_and_a_noisy_plane():
    from surfcli.measure.skin import QuadricSkin

    rng = np.random.default_rng(0)
    t = rng.uniform(0, 2 * np.pi, 3000)
    r = rng.uniform(0.025, 0.035, 3000)              # a ring 25-35 mm around the wound
    uv = np.column_stack((r * np.cos(t), r * np.sin(t)))
    inner = np.column_stack((np.linspace(-0.02, 0.02, 41), np.linspace(0.015, -0.015, 41)))
    R = 0.045
    for f in (lambda q: np.sqrt(R * R - q[:, 1] ** 2) - R,                    # a leg
              lambda q: np.sqrt(R * R - q[:, 0] ** 2 - q[:, 1] ** 2) - R):    # a heel
        m = QuadricSkin.fit(uv, f(uv))
        assert np.abs(m.height(inner) - f(inner)).max() < 1e-7
    # a flat, noisy ring: a plane, not a pair of planes either side of the noise
    m = QuadricSkin.fit(uv, rng.normal(0, 2e-4, len(uv)))
    assert np.abs(m.height(inner)).max() < 6e-5


def leg_pit_cloud(R=0.05, a=0.015, h=0.004, step=STEP):
    """A pit (a spherical-cap profile of opening radius a and depth h, measured along z)
    in the skin of a leg (a cylinder of radius R along x, its top at z = 0), red inside."""
    x, y = _grid(step)
    keep = np.abs(y) < 0.04
    x, y = x[keep], y[keep]
    r = np.hypot(x, y)
    Rc = (a * a + h * h) / (2 * h)
    z = np.sqrt(R * R - y * y) - R - np.where(r < a, np.sqrt(np.maximum(Rc * Rc - r * r, 0))
                                                - (Rc - h), 0.0)
    col = np.where((r < a)[:, None], RED, SKIN).astype(np.uint8)
    t = np.linspace(0, 2 * np.pi, 20001)[:-1]
    rim = np.column_stack((a * np.cos(t), a * np.sin(t),
                           np.sqrt(R * R - (a * np.sin(t)) ** 2) - R))
    from surfcli.measure.rim import closed_length

    truth = {"max_depth": h, "volume": np.pi * h * (3 * a * a + h * h) / 6,
             "opening_area_projected": np.pi * a * a, "perimeter": closed_length(rim)}
    return np.column_stack((x, y, z)), col, truth


def test_pit_in_a_curved_skin_depth_and_volume():
    """The skin model follows the leg's curvature: a smoothed thin-plate spline over the
    5-15 mm ring sits high over this pit (max depth +0.18 mm, volume +6 %)."""
    pts, col, truth = leg_pit_cloud()
    m = measure_wound(pts, col)
    q = m.measures
    assert abs(q["max_depth"]["value"] - truth["max_depth"]) <= 5e-5
    assert q["volume"]["value"] == pytest.approx(truth["volume"], rel=0.01)
    assert q["opening_area_projected"]["value"] == pytest.approx(
        truth["opening_area_projected"], rel=0.01)
    assert q["perimeter"]["value"] == pytest.approx(truth["perimeter"], rel=0.01)
    assert m.sigma_h < 1e-4   # the plan view's pixel positions on the sloped skin only


def test_jittered_vertical_wall_bed_area():
    """A cylindrical pit whose wall points scatter 0.3 mm about the wall in the plane (a
    recorded wall): which of them is a pixel's top is chance; the area counts the wall
    once (the tops triangulated as they are fold up and down the wall: +11 %)."""
    pts, col, truth = pit_cloud()
    wall = (np.abs(pts[:, 2]) > 1e-9) & (np.abs(pts[:, 2] + 0.006) > 1e-9)
    rng = np.random.default_rng(4)
    r = np.hypot(pts[wall, 0], pts[wall, 1])
    s = (r + rng.uniform(-0.00015, 0.00015, wall.sum())) / r
    pts[wall, :2] *= s[:, None]
    m = measure_wound(pts, col)
    assert m.measures["bed_area"]["value"] == pytest.approx(truth["bed_area"], rel=0.03)


def test_occluded_part_of_the_bed_at_the_rim_stays_inside_it():
    """A crescent of the bed 4 mm wide along a quarter of the rim was not recorded (a wall
    under the rim no view saw): the rim still follows the recorded skin's edge, and the
    measurement says the bed was not all seen."""
    pts, col, truth = cap_cloud()
    r = np.hypot(pts[:, 0], pts[:, 1])
    ang = np.arctan2(pts[:, 1], pts[:, 0])
    hole = (r < 0.02) & (r > 0.016) & (np.abs(ang) < np.pi / 4)
    m = measure_wound(pts[~hole], col[~hole])
    q = m.measures
    assert q["opening_area_projected"]["value"] == pytest.approx(truth["opening_area"],
                                                                 rel=0.015)
    assert q["perimeter"]["value"] == pytest.approx(truth["perimeter"], rel=0.015)
    assert not m.complete and "not seen" in m.missing[0]
    # the rim along the unrecorded crescent could lie anywhere across it: the opening
    # area's uncertainty covers the crescent's area (a quarter of the 16-20 mm annulus)
    assert q["opening_area"]["uncertainty"] >= 0.8 * np.pi * (0.02 ** 2 - 0.016 ** 2) / 4
    # a patch of unrecorded skin beside the wound is not the wound's
    skin_gap = (r > 0.021) & (r < 0.026) & (np.abs(ang) < np.pi / 4)
    m = measure_wound(pts[~skin_gap], col[~skin_gap])
    assert m.measures["opening_area_projected"]["value"] == pytest.approx(
        truth["opening_area"], rel=0.015)


def test_recorded_lip_beyond_an_occluded_wall_is_inside_the_rim():
    """A crescent of the bed 6.5 mm wide along a quarter of the rim was not recorded (a
    wall no view saw into), but the rim's lip, the outer 1.5 mm of the wound, was (seen
    from above); where the crescent ends it reaches the skin, so the lip is cut off from
    the rest of the recorded wound. The lip is the wound's: the rim runs along its outer
    edge, not along the unrecorded crescent's (which is 1.5 mm inside: -3.2 % opening
    area)."""
    pts, col, truth = cap_cloud()
    r = np.hypot(pts[:, 0], pts[:, 1])
    ang = np.abs(np.arctan2(pts[:, 1], pts[:, 0]))
    hole = (r > 0.012) & (((r < 0.0185) & (ang < np.pi / 4))
                          | ((r < 0.0203) & (ang > np.radians(38)) & (ang < np.pi / 4)))
    m = measure_wound(pts[~hole], col[~hole])
    q = m.measures
    assert q["opening_area_projected"]["value"] == pytest.approx(truth["opening_area"],
                                                                 rel=0.01)
    assert q["perimeter"]["value"] == pytest.approx(truth["perimeter"], rel=0.01)
    # the rim samples over the lip lie on it (20 mm from the centre), not 1.5 mm inside
    rxy = m.rim_xyz[:, :2]
    over = np.abs(np.arctan2(rxy[:, 1], rxy[:, 0])) < np.radians(30)
    rr = np.hypot(rxy[over, 0], rxy[over, 1])
    assert over.sum() > 20 and np.all(np.abs(rr - 0.02) < 0.0005), rr.min()
    assert not m.complete and "not seen" in m.missing[0]


def test_undercut_pit_bed_area_spans_the_mouth_and_says_it_was_not_seen():
    """A cylindrical pit whose wall is undercut below a 2 mm lip all round (a flap over a
    pocket no view sees into): the recording has the skin, the lip's face and the floor
    inside the opening. The bed area is the surface seen along the normal: the floor and
    the face from the lip down to the floor, as the plain pit's (pi a^2 + 2 pi a h); the
    face below the lip was not recorded, less the 2-spacing reach of the recorded lip and
    floor (2 pi a (h - t - 4 spacings)), and is outside the seen share."""
    a, h, t = 0.015, 0.008, 0.002
    pts, col = _undercut_pit(a, h, t)
    m = measure_wound(pts, col)
    q = m.measures["bed_area"]
    truth = np.pi * a * a + 2 * np.pi * a * h
    assert q["value"] == pytest.approx(truth, rel=0.02)
    bridged = 2 * np.pi * a * (h - t - 4 * STEP)
    assert q["bridged_m2"] == pytest.approx(bridged, rel=0.15)
    assert q["seen_fraction"] == pytest.approx(1 - q["bridged_m2"] / q["value"], abs=1e-6)
    assert q["uncertainty"] >= q["bridged_m2"]


def test_unclassified_notch_at_the_rim_is_in_the_uncertainty():
    """An 8 mm wide, 8 mm deep notch of the cap's bed at its rim whose colour falls in no
    tissue class (a shaded wall): wider than the 3 mm closing bridges, so the rim runs round
    it; the rim found with twice the closing bridges it, and the perimeter's and opening
    area's uncertainties cover what the notch changes (about +2 x 8 mm and -0.64 cm^2)."""
    pts, col, truth = cap_cloud()
    x, y = pts[:, 0], pts[:, 1]
    r = np.hypot(x, y)
    notch = (np.abs(y) < 0.004) & (x > 0) & (r > 0.012) & (r < 0.02)
    col[notch] = SKIN
    m = measure_wound(pts, col)
    q = m.measures
    err_p = q["perimeter"]["value"] - truth["perimeter"]
    err_a = q["opening_area_projected"]["value"] - truth["opening_area"]
    assert err_p > 0.006 and err_a < -0.4e-4       # the rim runs round the notch
    assert abs(err_p) <= q["perimeter"]["uncertainty"]
    assert abs(err_a) <= q["opening_area_projected"]["uncertainty"]


def test_deep_pit_with_its_lip_recorded_one_sample_into_the_opening():
    """A cylindrical pit 20 mm deep (a vertical drop at the rim) whose recording puts skin
    samples one spacing into the opening along the whole rim (mixed pixels at the drop's
    edge, fused with the skin): the plan view reads that ring as skin, so the volume is
    short by about 2 pi a x spacing x depth (-6 %). The uncertainty counts the drop's edge
    position (the colour rim's dr plus one sample) times the depth right inside the rim,
    and covers the error; the same pit recorded without the ring states the same term."""
    a, h = 0.015, 0.02
    pts, col, truth = pit_cloud(a=a, h=h)
    rr = np.hypot(pts[:, 0], pts[:, 1])
    ring = (rr > a - STEP - 1e-9) & (rr < a - 1e-9) & (pts[:, 2] < -h + 1e-9)
    fat = pts.copy()
    fat[ring, 2] = 0.0
    fcol = col.copy()
    fcol[ring] = SKIN
    m = measure_wound(fat, fcol)
    q = m.measures["volume"]
    err = q["value"] - truth["volume"]
    assert err < -0.6 * 2 * np.pi * a * STEP * h            # the ring is lost to the volume
    assert abs(err) <= q["uncertainty"]
    edge = 2 * np.pi * a * (0.5 * m.spacing + m.spacing) * h
    assert q["uncertainty"] >= 0.9 * edge
    m0 = measure_wound(pts, col)
    assert abs(m0.measures["volume"]["value"] - truth["volume"]) <= 0.3 * q["uncertainty"]
    assert m0.measures["volume"]["uncertainty"] >= 0.9 * edge


def _undercut_pit(a=0.015, h=0.008, t=0.002):
    """A cylindrical pit of radius a and depth h undercut below a lip t deep: skin, floor and
    the lip's face recorded, the undercut wall under the lip not."""
    pts, col, _ = pit_cloud(a, h, wall_to=t)
    return pts, col


def test_bridged_wall_is_missing_only_when_the_views_left_deep_reachable_unknown_space():
    """The undercut pit's bed is bridged under its lip all round (over a quarter of it). Whether
    that is an unrecorded wall or a pocket's mouth is told by the recording's views: when
    they left unknown space thicker than 2 mm over the opening, part of it in reach of the
    arm's views (the undercut phantom's D435i recording: 3.1 mm, 97 %), the scan is
    incomplete and says what is missing; a thin unknown layer (the pressure ulcers'
    0.2-0.4 mm: its pocket, which no view reaches into) or none in reach keeps it complete,
    with the bridged span in the notes, as does a cloud without views."""
    pts, col = _undercut_pit()
    walls = {"unseen_depth_mm": 3.1, "reachable_share": 0.97, "volume_cm3": 10.3}
    m = measure_wound(pts, col, unseen_audit=walls)
    assert not m.complete and len(m.missing) == 1
    gap = m.measures["bed_area"]["bridged_m2"] / m.measures["bed_area"]["value"]
    assert gap > 0.2
    line = m.missing[0]
    assert "overhanging rim" in line and "10.3 cm^3" in line and "97 %" in line
    assert f"{100 * m.measures['bed_area']['seen_fraction']:.0f} % of the bed surface" in line
    for unseen in ({"unseen_depth_mm": 0.3, "reachable_share": None, "volume_cm3": 5.0},
                   {"unseen_depth_mm": 3.1, "reachable_share": 0.0, "volume_cm3": 10.3},
                   None):
        m = measure_wound(pts, col, unseen_audit=unseen)
        assert m.complete and m.missing == [], unseen
        assert any("spans surface no view recorded" in n for n in m.notes)
    # a bed with nothing bridged (the plain pit) stays complete whatever the views left
    pts, col, _ = pit_cloud()
    assert measure_wound(pts, col, unseen_audit=walls).complete


def test_stage_takes_the_nbv_recordings_unseen_audit(tmp_path):
    """The stage on a run's own recording reads its views' unknown-space audit from
    nbv/summary.json: the undercut pit with deep, reachable unknown space beside its
    bridged wall is incomplete, with a thin layer it is complete; an --input cloud has no
    views and stays complete."""
    from surfcli.runs.rundir import RunDir
    from surfcli.stages import measure as stage

    pts, col = _undercut_pit()
    for depth, want in ((3.1, False), (0.3, True)):
        root = tmp_path / f"run{depth}"
        run = RunDir(root)
        run.ensure()
        (root / "nbv").mkdir()
        _write_cloud(root / "nbv" / "final.ply", pts, col)
        (root / "nbv" / "summary.json").write_text(json.dumps({
            "schema": schema_name("nbv-summary", 1), "unseen": {
            "unseen_depth_mm": depth, "reachable_share": 0.97 if depth > 2 else None,
            "volume_cm3": 10.3 if depth > 2 else 1.0}}))
        res = stage.run(run, stage.Config(figure=False))
        body = json.loads((root / "measure" / "measure.json").read_text())
        assert body["complete"] is want and res.body["complete"] is want
        assert ("overhanging rim" in " ".join(body["missing"])) is (not want)
        if not want:
            assert any("overhanging rim" in w for w in res.warnings)
    res = stage.run(RunDir(tmp_path / "imp"), stage.Config(
        input=str(tmp_path / "run3.1" / "nbv" / "final.ply"), figure=False))
    assert res.body["complete"]


def test_stage_refuses_a_malformed_nbv_summary(tmp_path, cli):
    """A run whose nbv/summary.json is not JSON, or is another document, is refused (exit 2
    from the command) instead of being measured as if it had no audit, and the run's
    earlier measurement is kept."""
    from surfcli.runs.rundir import RunDir

    pts, col = _undercut_pit()
    root = tmp_path / "run"
    RunDir(root).ensure()
    (root / "nbv").mkdir()
    _write_cloud(root / "nbv" / "final.ply", pts, col)
    (root / "measure").mkdir()
    (root / "measure" / "measure.json").write_text("{}")
    for text, says in (('{"unseen": {"unseen_depth_mm": 3.1', "not valid JSON"),
                       (json.dumps({"schema": schema_name("eval", 1)}), "expected schema")):
        (root / "nbv" / "summary.json").write_text(text)
        r = cli("measure", root, "--no-figure")
        assert r.code == 2, r.err
        assert says in r.err and "Traceback" not in r.err
        assert (root / "measure" / "measure.json").read_text() == "{}"


def test_bed_triangles_are_the_bed_area_and_its_bridged_part():
    """The measurement keeps the bed area's triangles (``WoundMeasurement.bed``): scaled,
    they sum to the bed area and, weighted by their unrecorded shares, to ``bridged_m2``;
    their plan area scaled is the rim's plan area; each is a simplex of the plan
    triangulation it names. On the undercut pit (a known bed area, its mouth bridged)."""
    a, h, t = 0.015, 0.008, 0.002
    pts, col = _undercut_pit(a, h, t)
    m = measure_wound(pts, col)
    bt, q = m.bed, m.measures["bed_area"]
    assert float(bt.area.sum() * bt.scale) == pytest.approx(q["value"], rel=1e-12)
    assert float((bt.area * bt.gap).sum() * bt.scale) == pytest.approx(q["bridged_m2"],
                                                                       rel=1e-12)
    assert q["value"] == pytest.approx(np.pi * a * a + 2 * np.pi * a * h, rel=0.02)
    tp = bt.tri[:, :, :2]
    u, v = tp[:, 1] - tp[:, 0], tp[:, 2] - tp[:, 0]
    plan = 0.5 * np.abs(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0])
    assert float(plan.sum() * bt.scale) == pytest.approx(
        float(m.mask.sum()) * m.grid.px ** 2, rel=1e-9)
    assert np.allclose(bt.delaunay.points[bt.delaunay.simplices[bt.kept]], tp)
    assert np.all((bt.gap >= 0) & (bt.gap <= 1)) and bt.gap.max() > 0.5   # the mouth
