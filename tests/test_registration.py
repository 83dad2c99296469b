"""Composite reconstruction and alignment: known answers, failures, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import needs_pcl
from surfcli.geometry.transforms import make_pose, rotation_angle
from surfcli.runs.clouds import Cloud, read_cloud, write_cloud

T_APPLIED = make_pose(Rotation.from_euler("xyz", [10, -15, 20], degrees=True).as_matrix(),
                      [0.03, -0.02, 0.05])


def _moved(cloud: Cloud, T: np.ndarray) -> Cloud:
    return Cloud(cloud.points @ T[:3, :3].T + T[:3, 3], cloud.colors,
                 None if cloud.normals is None else cloud.normals @ T[:3, :3].T)


def _err(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    E = T_est @ np.linalg.inv(T_true)
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(rotation_angle(np.eye(3),
                                                                             E[:3, :3])))


# -- voxel fusion --------------------------------------------------------------------------

def test_voxel_fusion_means_and_counts_known_answer():
    from surfcli.registration.composite import VoxelFusion

    f = VoxelFusion(0.01, buffer_points=3)  # tiny buffer: exercises the running merge
    f.add(np.array([[0.001, 0.001, 0.001], [0.003, 0.005, 0.009]]),
          np.array([[0, 0, 0], [100, 100, 100]], np.uint8))
    f.add(np.array([[0.005, 0.003, 0.002], [-0.005, 0.0, 0.0]]),
          np.array([[200, 200, 200], [10, 20, 30]], np.uint8))
    c = f.result()
    assert len(c) == 2 and c.attributes["count"].sum() == 4
    i = int(np.argmax(c.attributes["count"]))
    assert c.attributes["count"][i] == 3
    np.testing.assert_allclose(c.points[i], [0.003, 0.003, 0.004], atol=1e-12)
    np.testing.assert_array_equal(c.colors[i], [100, 100, 100])
    np.testing.assert_allclose(c.points[1 - i], [-0.005, 0, 0])


@pytest.mark.parametrize("grid_cells", [1 << 25, 20_000, 1])
def test_voxel_fusion_equals_a_reference_on_both_paths(grid_cells):
    """Dense slot grid (growing as a sweep moves), a grid that outgrows its cap mid-way, and
    the sort-based path from the start: same voxels, means, colours and counts as np.unique."""
    from surfcli.registration.composite import VoxelFusion

    rng = np.random.default_rng(1)
    P = rng.random((60_000, 3)) * [0.1, 0.1, 0.05]
    P[:, 0] += np.linspace(0, 0.3, len(P))  # moves like a sweep: the grid has to grow
    C = rng.integers(0, 256, (len(P), 3)).astype(np.uint8)
    v = 0.005
    ijk = np.floor(P / v).astype(np.int64)
    u, inv, cnt = np.unique(ijk, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    S = np.zeros((len(u), 3))
    np.add.at(S, inv, P)
    CS = np.zeros((len(u), 3))
    np.add.at(CS, inv, C.astype(float))
    f = VoxelFusion(v, buffer_points=5000, max_grid_cells=grid_cells)
    for i in range(0, len(P), 3000):
        f.add(P[i:i + 3000], C[i:i + 3000])
    c = f.result()
    assert len(c) == len(u) and c.attributes["count"].sum() == len(P)
    k = np.floor(c.points / v).astype(np.int64)
    o, o2 = np.lexsort(k.T[::-1]), np.lexsort(u.T[::-1])
    np.testing.assert_array_equal(k[o], u[o2])
    np.testing.assert_allclose(c.points[o], (S / cnt[:, None])[o2], atol=1e-12)
    np.testing.assert_array_equal(c.colors[o], np.rint(CS / cnt[:, None])[o2].astype(np.uint8))
    np.testing.assert_array_equal(c.attributes["count"][o], cnt[o2])


def test_counts_survive_ply(tmp_path):
    from surfcli.registration.composite import fuse_points

    rng = np.random.default_rng(0)
    c = fuse_points(rng.random((5000, 3)) * 0.05, None, 0.01)
    back = read_cloud(write_cloud(tmp_path / "c.ply", c))
    np.testing.assert_array_equal(back.attributes["count"], c.attributes["count"])
    assert back.attributes["count"].sum() == 5000


# -- simulated captures --------------------------------------------------------------------

@pytest.fixture(scope="module")
def sim_sweep(tmp_path_factory):
    """A short d435i sweep over the cluttered scene, true poses reported exactly."""
    from surfcli.registration.synthetic import cluttered_scene, write_capture
    from surfcli.rig.trajectory import sweep_poses

    run = tmp_path_factory.mktemp("run")
    (run / "run.json").write_text(json.dumps({"schema": "surfcli/run@1", "commands": []}))
    scene = cluttered_scene()
    write_capture(run / "captures" / "sweep", scene, sweep_poses((-0.1, 0), (0.1, 0), 0.3, 0.04),
                  "d435i", 0.0, 0.0, seed=1)
    return run, scene


def _distance_to_scene(scene, points):
    import open3d as o3d

    rs = o3d.t.geometry.RaycastingScene()
    for m in scene.meshes:
        rs.add_triangles(o3d.core.Tensor(m.vertices.astype(np.float32)),
                         o3d.core.Tensor(m.triangles.astype(np.uint32)))
    return rs.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def test_compose_capture_lies_on_the_scene_and_keeps_every_sample(sim_sweep):
    from surfcli.registration.composite import CompositeConfig, compose_capture

    run, scene = sim_sweep
    res = compose_capture(run / "captures" / "sweep", CompositeConfig(cluster=False))
    assert res.frames == 6 and res.cloud.attributes["count"].sum() == res.samples
    d = _distance_to_scene(scene, res.cloud.points)
    assert np.median(d) < 0.001  # d435i noise at 0.3 m is ~0.3 mm
    tsdf = compose_capture(run / "captures" / "sweep", CompositeConfig(cluster=False,
                                                                       fusion="tsdf"))
    assert len(tsdf.cloud) > 1000 and np.median(_distance_to_scene(scene, tsdf.cloud.points)) \
        < 0.002


def test_stitch_cli_writes_composite_with_counts(cli, sim_sweep):
    run, _ = sim_sweep
    r = cli("register", run, "--capture", "sweep", "--json")
    assert r.code in (0, 1), r  # 1 only if localize exists and finds no subject
    out = run / "register" / "sweep" / "composite.ply"
    c = read_cloud(out)
    assert "count" in c.attributes and c.attributes["count"].min() >= 1
    if r.code == 0:
        assert json.loads(r.out)["frames"] == 6


def test_recluster_maps_localize_mask_onto_the_full_composite(tmp_path):
    """localize's subject_mask is over its 5 mm voxel cloud; compose maps it onto every
    composite point (the label of the voxel it fell in). Leg phantom, d435i sweep."""
    from surfcli.registration.composite import CompositeConfig, compose_capture
    from surfcli.registration.synthetic import write_capture
    from surfcli.rig.sim.phantoms import make_phantom
    from surfcli.rig.trajectory import sweep_poses

    scene = make_phantom("leg", seed=0)
    cap = write_capture(tmp_path / "sweep", scene, sweep_poses((-0.1, 0.0), (0.25, 0.0), 0.45,
                                                                0.07), "d435i", seed=1)
    from surfcli.rus.subject_cluster import subject_mask

    res = compose_capture(cap, CompositeConfig(),
                          subject_mask=lambda c: (subject_mask(c), []))
    assert not res.warnings, res.warnings
    assert res.subject_mask.shape == (len(res.cloud),)
    assert len(res.subject) == res.subject_mask.sum()
    np.testing.assert_array_equal(res.subject.attributes["count"],
                                  res.cloud.attributes["count"][res.subject_mask])
    from types import SimpleNamespace

    skin = _distance_to_scene(SimpleNamespace(meshes=[m for m in scene.meshes
                                                      if m.role == "subject"]),
                              res.cloud.points)
    on_skin = skin < 0.003
    m = res.subject_mask
    assert (on_skin & m).sum() / m.sum() > 0.98          # precision
    assert (on_skin & m).sum() / on_skin.sum() > 0.95    # recall


def test_color_map_optimisation_runs_on_a_tiny_capture(tmp_path):
    """Open3D's rigid colour-map optimiser on two 640x360 d435i frames at true poses:
    a coloured mesh, and poses that stay near the truth (the colour image is 1 px off)."""
    from surfcli.registration.colormap import ColorMapConfig, optimize_color_map
    from surfcli.registration.composite import capture_frame_files, iter_frames
    from surfcli.registration.synthetic import cluttered_scene, ring_poses, write_capture

    cap = write_capture(tmp_path / "c", cluttered_scene(), ring_poses((0, 0, 0.05), 0.08, 0.35,
                                                                     2),
                        "d435i", seed=1, resolution="640x360")
    frames = list(iter_frames(capture_frame_files(cap)[0], 1))
    poses = np.stack([f.base_T_cam for f in frames])
    r = optimize_color_map(frames, poses, ColorMapConfig(iterations=5, voxel_size_m=0.006))
    assert len(r.mesh.vertices) > 1000 and r.mesh.has_vertex_colors()
    col = np.asarray(r.mesh.vertex_colors)
    assert 0.1 < col.mean() < 0.95 and col.std() > 0.02
    for T, f in zip(r.base_T_cam, frames):
        t, a = _err(T, f.base_T_cam_true)
        assert t < 0.002 and a < 0.3


def _nbv_capture(path, kind, sensor, seed):
    """Four views as the NBV stage records them: the first along the wound's normal, three
    tilted by 20 deg, all aimed at the wound (or the left groin of the leg), 650 mm away
    for the phoxi-m and 350 mm for the d435i; every reported pose 5 mm / 2 deg off (the
    reference's too)."""
    from surfcli.registration.synthetic import nbv_poses, wound_view, write_capture
    from surfcli.rig.sim.phantoms import make_phantom

    scene = make_phantom(kind, seed=0)
    if kind == "leg":
        centre, normal = scene.polylines["femoral_artery_left"][0], np.array([0.0, 0, 1])
    else:
        centre, normal = wound_view(scene)
    poses = nbv_poses(centre, normal, 0.65 if sensor == "phoxi-m" else 0.35, 20.0, 4)
    write_capture(path, scene, poses, sensor, 0.005, np.radians(2), seed=seed,
                  first_exact=False)
    return path, centre


@pytest.mark.parametrize("kind, sensor, t_max, r_max", [
    ("wound-venous", "phoxi-m", 0.0005, 0.1),
    ("wound-pressure", "phoxi-m", 0.0005, 0.1),
    ("leg", "d435i", 0.002, 0.5)])  # more seeds, tilts and the d435i on a wound: the bench
def test_align_recovers_true_poses_within_the_targets(tmp_path, kind, sensor, t_max, r_max):
    """Issue 5's known answer: 5 mm / 2 deg per recording comes back within 0.5 mm and
    0.1 deg (phoxi-m) or 2 mm and 0.5 deg (d435i) of the true poses, compared relative to
    the reference (registration.evaluation), at the camera centre and at the wound. The
    recordings take every second pixel, as the NBV loop hands them to the alignment
    (``NbvConfig.registration_stride``)."""
    from surfcli.nbv.loop import NbvConfig
    from surfcli.registration.align import AlignConfig, align_recordings, capture_recordings
    from surfcli.registration.evaluation import relative_pose_errors

    cap, centre = _nbv_capture(tmp_path / "views", kind, sensor, seed=3)
    recs = capture_recordings(cap, pixel_stride=NbvConfig.registration_stride)
    res = align_recordings(recs, AlignConfig(), trusted_prior=True)
    assert res.failed is None and res.pose_graph and not res.pruned
    assert all(e.ok for e in res.edges), [e.failed for e in res.edges]
    true = np.stack([r.true_T_input for r in recs])
    prior = relative_pose_errors(np.stack([r.W_T_input for r in recs]), true, 0, centre)
    assert prior.translation_at_point_m.max() > 0.01  # the injected error is real
    e = relative_pose_errors(res.ref_T_input, true, 0, centre)
    assert e.translation_m.max() < t_max, e
    assert e.translation_at_point_m.max() < t_max, e
    assert e.rotation_deg.max() < r_max, e


def test_align_cache_gives_the_uncached_answer_and_aligns_only_new_pairs(tmp_path):
    """The NBV loop re-aligns every view after each new one through an ``AlignCache``:
    aligning 3 recordings and then the 4 (the same cache) gives the bytes of the 4 aligned
    without a cache, and the second call prepares only the new recording and aligns only
    its pairs. A recording is known by its content: a copy is the same, a moved cloud or
    another viewpoint is not."""
    from surfcli.registration.align import (AlignCache, AlignConfig, Recording,
                                            align_recordings, capture_recordings)
    from surfcli.registration.synthetic import cluttered_scene, ring_poses, write_capture
    from surfcli.runs.clouds import Cloud

    cap = write_capture(tmp_path / "c", cluttered_scene(),
                        ring_poses((0, 0, 0.05), 0.06, 0.35, 4), "d435i", 0.003,
                        np.radians(1), seed=2, resolution="640x360")
    recs = capture_recordings(cap, pixel_stride=4)
    plain = align_recordings(recs, AlignConfig(), trusted_prior=True)
    assert plain.failed is None and len(plain.edges) >= 4
    cache = AlignCache()
    first = align_recordings(recs[:3], AlignConfig(), trusted_prior=True, cache=cache)
    assert cache.hits == 0
    both = align_recordings(recs, AlignConfig(), trusted_prior=True, cache=cache)
    assert cache.hits == 3 + len(first.edges)   # 3 prepared clouds, the first call's pairs
    assert np.array_equal(both.ref_T_input, plain.ref_T_input)
    assert [(e.source, e.target) for e in both.edges] == \
        [(e.source, e.target) for e in plain.edges]
    assert np.array_equal(both.cloud.points, plain.cloud.points)
    r = recs[3]
    same = Recording(r.name, Cloud(r.cloud.points.copy(), r.cloud.colors.copy()),
                     r.W_T_input, r.viewpoint.copy())
    moved = Recording(r.name, Cloud(r.cloud.points + [0.001, 0, 0], r.cloud.colors),
                      r.W_T_input, r.viewpoint)
    elsewhere = Recording(r.name, r.cloud, r.W_T_input, r.viewpoint + [0, 0, 0.01])
    keys = [AlignCache.digest(x) for x in (r, same, moved, elsewhere)]
    assert keys[0] == keys[1] and len(set(keys)) == 3


def test_relative_pose_errors_ignore_the_reference_error():
    """Moving every pose by one rigid motion (the reference's error) is no error; a
    rotation about the surface point moves the camera centre but not the point."""
    from surfcli.registration.evaluation import relative_pose_errors

    rng = np.random.default_rng(0)
    true = np.stack([make_pose(Rotation.random(random_state=k).as_matrix(), rng.random(3))
                     for k in range(3)])
    e = relative_pose_errors(T_APPLIED @ true, true)
    assert e.translation_m.max() < 1e-12 and e.rotation_deg.max() < 1e-9
    p = np.array([0.1, 0.2, 0.3])
    about_p = make_pose(np.eye(3), p) @ make_pose(
        Rotation.from_euler("z", 0.1, degrees=True).as_matrix(), [0, 0, 0]) @ \
        make_pose(np.eye(3), -p)
    est = true.copy()
    est[2] = about_p @ true[2]
    e = relative_pose_errors(est, true, 0, p)
    assert e.translation_at_point_m[2] < 1e-12 and abs(e.rotation_deg[2] - 0.1) < 1e-9
    d = np.linalg.norm(true[2][:3, 3] - p)
    assert abs(e.translation_m[2] - d * np.radians(0.1)) < 1e-3 * d


# -- real scans moved by a transform we applied ----------------------------------------------

@pytest.mark.parametrize("name, coarse", [("bun0.pcd", 0.005), ("bun4.pcd", 0.005),
                                          ("table_scene_mug_stereo_textured.pcd", 0.02)])
def test_pairwise_recovers_applied_transform_on_real_scans(name, coarse):
    from surfcli.registration.features import FeatureConfig, prepare
    from surfcli.registration.pairwise import PairwiseConfig, align_pair

    c = read_cloud(needs_pcl(name))
    fc = FeatureConfig(coarse_voxel_m=coarse)
    r = align_pair(prepare(_moved(c, T_APPLIED), fc), prepare(c, fc), PairwiseConfig(), coarse)
    assert r.ok, r.failed
    t, a = _err(r.target_T_source, np.linalg.inv(T_APPLIED))
    assert t < 5e-4 and a < 0.1


def test_register_inputs_cli_round_trip(cli, tmp_path):
    """bun0 and bun0 moved by T: ref_T_input of the second input is inv(T)."""
    from surfcli.registration.transforms_file import read_transforms

    c = read_cloud(needs_pcl("bun0.pcd"))
    a = write_cloud(tmp_path / "a.ply", c)
    b = write_cloud(tmp_path / "b.ply", _moved(c, T_APPLIED))
    run = tmp_path / "run"
    r = cli("register", run, "--input", a, "--input", b, "--coarse-voxel", "0.005", "--json")
    assert r.code == 0, r
    T = read_transforms(run / "register" / "inputs" / "transforms.json", 2)
    np.testing.assert_allclose(T[0], np.eye(4), atol=1e-12)
    t, ang = _err(T[1], np.linalg.inv(T_APPLIED))
    assert t < 5e-4 and ang < 0.1
    doc = json.loads((run / "register" / "inputs" / "transforms.json").read_text())
    assert doc["edges"][0]["fitness"] > 0.9 and doc["edges"][0]["inlier_rmse_m"] < 1e-3
    assert len(read_cloud(run / "register" / "inputs" / "aligned.ply")) > 100
    # the output serves as --init: a second run starts at the answer
    r2 = cli("register", run, "--input", a, "--input", b, "--coarse-voxel", "0.005",
             "--init", run / "register" / "inputs" / "transforms.json", "--name", "again")
    assert r2.code == 0, r2


def test_non_overlapping_clouds_fail_with_exit_1(cli, tmp_path):
    from surfcli.registration.transforms_file import read_transforms
    from surfcli.errors import InputError

    bunny = read_cloud(needs_pcl("bun0.pcd"))
    mug = read_cloud(needs_pcl("table_scene_mug_stereo_textured.pcd"))
    part = mug.select(np.linalg.norm(mug.points - mug.points.mean(0), axis=1) < 0.1)
    a = write_cloud(tmp_path / "a.ply", bunny)
    b = write_cloud(tmp_path / "b.ply", part)
    run = tmp_path / "run"
    r = cli("register", run, "--input", a, "--input", b, "--coarse-voxel", "0.005")
    assert r.code == 1, r
    assert "alignment failed" in r.err
    out = run / "register" / "inputs"
    assert not (out / "aligned.ply").exists()
    doc = json.loads((out / "transforms.json").read_text())
    assert doc["status"] == "failed" and doc["edges"][0]["status"] == "failed"
    with pytest.raises(InputError, match="failed alignment"):
        read_transforms(out / "transforms.json")


# -- bad input ------------------------------------------------------------------------------

def test_bad_inputs_exit_2(cli, tmp_path):
    good = write_cloud(tmp_path / "g.ply", read_cloud(needs_pcl("bun0.pcd")))
    empty = tmp_path / "empty.ply"
    empty.write_bytes(b"")
    nan = tmp_path / "nan.npz"
    np.savez(nan, points=np.full((50, 3), np.nan))
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps({"schema": "surfcli/trajectory@1", "poses": []}))
    run = tmp_path / "run"
    for args, msg in [(["--input", good, "--input", empty], "empty"),
                      (["--input", good, "--input", nan], "NaN"),
                      (["--input", good, "--input", tmp_path / "none.ply"], "no such file"),
                      (["--input", good, "--input", good, "--init", wrong], "schema"),
                      (["--input", good], "at least two")]:
        r = cli("register", run, *args)
        assert r.code == 2, (args, r)
        assert msg in r.err and "Traceback" not in r.err
        assert len(r.err.strip().splitlines()) <= 2
        assert not (run / "run.json").exists()  # refused before the run directory is made
    from surfcli.runs.rundir import RunDir

    RunDir(run).ensure()
    r = cli("register", run, "--capture", "nope")
    assert r.code == 2 and "no capture named" in r.err


def test_clouds_without_normals_get_them():
    from surfcli.registration.features import prepare

    c = read_cloud(needs_pcl("bun0.pcd"))
    p = prepare(Cloud(c.points), viewpoint=np.zeros(3))
    assert p.fine.has_normals() and p.coarse.has_normals()
    n = np.asarray(p.fine.normals)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-6)


# -- the register command's output feeds score ----------------------------------------------

def test_stitch_prints_the_subject_and_score_of_the_pipe_matches_score_capture(cli, tmp_path):
    """``score RUN --input "$(register RUN --capture X)"`` scores the subject cluster that
    ``score --capture X`` finds. Eq. 2 differs by a known term only: score --capture counts
    the composite's non-subject points inside the subject's hull as outliers ("removed by
    clustering"), which subject.ply no longer holds; Eq. 3 and 4 are equal."""
    from surfcli.cli import main

    scene, run = tmp_path / "cyl", tmp_path / "run"
    for args in (("sim", "phantom", "cylinder", "--seed", "0", "--length", "0.2", "--out",
                  scene),
                 ("capture", run, "--scene", scene, "--sweep", "-0.05,0", "0.05,0",
                  "--height", "0.45", "--step", "0.05")):
        assert cli(*args).code == 0
    r = cli("register", run, "--capture", "sweep")
    assert r.code == 0, r
    assert r.out.strip() == str(run / "register" / "sweep" / "subject.ply")
    piped = cli("score", run, "--input", r.out.strip(), "--json", "--no-figure")
    direct = cli("score", run, "--capture", "sweep", "--json", "--no-figure")
    assert piped.code == 0 and direct.code == 0, (piped, direct)
    a, b = json.loads(piped.out), json.loads(direct.out)
    assert a["points"]["subject"] == b["points"]["subject"] == a["points"]["total"]
    for m in ("metric2", "metric3"):
        assert a["metrics"][m]["value"] == pytest.approx(b["metrics"][m]["value"], abs=1e-12)
    m1a, m1b = a["metrics"]["metric1"], b["metrics"]["metric1"]
    assert m1a["removed_by_clustering"] == 0
    n, removed = m1b["subject_points"], m1b["removed_by_clustering"]
    assert m1b["value"] == pytest.approx(m1a["value"] * n / (n + removed), abs=1e-12)
    w1 = a["weights"]["beta1"]
    assert a["score"] - b["score"] == pytest.approx(w1 * (m1a["value"] - m1b["value"]),
                                                    abs=1e-9)
    # without clustering the command prints the whole composite
    r = cli("register", run, "--capture", "sweep", "--no-cluster", "--name", "whole")
    assert r.code == 0 and r.out.strip() == str(run / "register" / "whole" / "composite.ply")
    assert not (run / "register" / "whole" / "subject.ply").exists()


def test_register_voxel_option(cli, sim_sweep):
    run, _ = sim_sweep
    r = cli("register", run, "--capture", "sweep", "--voxel", "0.004", "--no-cluster",
            "--name", "v4", "--json")
    assert r.code == 0, r
    assert json.loads(r.out)["voxel_size_m"] == pytest.approx(0.004)
    r = cli("register", run, "--capture", "sweep", "--voxel", "-1", "--name", "bad")
    assert r.code == 2 and "--voxel must be a positive number of metres" in r.err
