"""``eval``: accuracy and coverage against ground truth, with known answers, and its command."""

from __future__ import annotations

import json

import numpy as np
import pytest

from surfcli.errors import InputError
from surfcli.evaluation.accuracy import EvalConfig, evaluate_cloud, merge_meshes
from surfcli.geometry.sampling import sample_mesh_uniform, triangle_areas
from surfcli.rig.sim.primitives import grid_mesh

SIDE = 0.1


@pytest.fixture(scope="module")
def plane():
    return grid_mesh(SIDE, SIDE, 0.005)  # 10 cm square at z = 0, centred on the origin


@pytest.fixture(scope="module")
def exact(plane):
    """60k points on the truth: 6 per mm^2, 75 within 2 mm on average."""
    pts, _ = sample_mesh_uniform(*plane, 60_000, seed=3)
    return pts


# 60 points within 2 mm (Filko's example) needs ~100 per 2-mm disc to hold everywhere for
# a random sample; the known-answer tests ask for 20 (the mean is 75, 37 on an edge).
CFG = EvalConfig(gt_samples=20_000, density_min_points=20)


def test_exact_ground_truth(plane, exact):
    r = evaluate_cloud(exact, plane, config=CFG)
    st = r.error_stats()
    assert st["max_m"] < 1e-7  # float32 ray casting
    assert st["share_under"] == {"0.15mm": 1.0, "0.25mm": 1.0, "0.5mm": 1.0}
    assert r.precision == 1.0 and r.recall == 1.0 and r.fscore == 1.0
    assert r.coverage_tau == 1.0
    assert r.coverage_density > 0.998
    default = evaluate_cloud(exact, plane, config=EvalConfig(gt_samples=20_000))
    assert 0.85 < default.coverage_density < r.coverage_density  # Poisson tail below 60
    # completeness is the sample-to-nearest-point gap, below the points' spacing
    assert r.completeness_mean < 0.0005
    assert r.gt_area == pytest.approx(SIDE * SIDE)


def test_offset_by_one_millimetre(plane, exact):
    r = evaluate_cloud(exact + [0, 0, 0.001], plane, config=CFG)
    st = r.error_stats()
    assert st["mean_m"] == pytest.approx(0.001, abs=1e-7)
    assert st["rms_m"] == pytest.approx(0.001, abs=1e-7)
    assert st["max_m"] == pytest.approx(0.001, abs=1e-7)
    assert st["std_m"] < 1e-7
    assert st["share_under"]["0.5mm"] == 0.0
    assert r.accuracy_mean == pytest.approx(0.001, abs=1e-7)
    assert r.completeness_mean == pytest.approx(0.001, abs=2e-4)
    assert r.chamfer_mean == pytest.approx(0.002, abs=2e-4)
    assert r.chamfer_mean_squared == pytest.approx(2e-6, rel=0.3)
    assert r.fscore == 1.0  # tau = 2 mm
    tight = evaluate_cloud(exact + [0, 0, 0.001], plane,
                           config=EvalConfig(tau_m=0.0005, gt_samples=20_000))
    assert tight.precision == 0.0 and tight.recall == 0.0 and tight.fscore == 0.0


def test_icp_recovers_an_offset(plane, exact):
    """A shift within the plane's normal is undone by ICP (CloudCompare's alignment)."""
    cfg = EvalConfig(gt_samples=20_000, icp=True)
    r = evaluate_cloud(exact + [0, 0, 0.001], plane, config=cfg)
    assert r.transform[2, 3] == pytest.approx(-0.001, abs=2e-5)
    assert r.error_stats()["mean_m"] < 2e-5
    assert r.icp_fitness == pytest.approx(1.0)


def test_missing_half_lowers_recall_and_coverage(plane, exact):
    half = exact[exact[:, 0] < 0]
    r = evaluate_cloud(half, plane, config=CFG)
    assert r.precision == 1.0
    assert r.recall == pytest.approx(0.5 + 0.002 / SIDE, abs=0.01)  # plus the tau band
    assert r.coverage_density == pytest.approx(0.5, abs=0.015)
    assert r.fscore == pytest.approx(2 * r.recall / (1 + r.recall))


def test_noise_shares_match_a_gaussian(plane, exact, rng):
    sigma = 0.0002
    noisy = exact + np.column_stack((np.zeros((len(exact), 2)),
                                     rng.normal(0, sigma, len(exact))))
    st = evaluate_cloud(noisy, plane, config=CFG).error_stats()
    from math import erf, sqrt

    for key, t in (("0.15mm", 0.00015), ("0.25mm", 0.00025), ("0.5mm", 0.0005)):
        assert st["share_under"][key] == pytest.approx(erf(t / sigma / sqrt(2)), abs=0.01)
    assert st["mean_m"] == pytest.approx(sigma * np.sqrt(2 / np.pi), rel=0.03)


def test_crop_leaves_out_points_nearer_other_meshes(plane, exact):
    table = grid_mesh(0.4, 0.4, 0.02, z=-0.05)
    table_pts, _ = sample_mesh_uniform(*table, 5000, seed=1)
    r = evaluate_cloud(np.vstack([exact, table_pts]), plane, [table], config=CFG)
    assert r.n_cropped == 5000 and len(r.points) == len(exact)
    assert r.error_stats()["max_m"] < 1e-7
    nocrop = evaluate_cloud(np.vstack([exact, table_pts]), plane, [table],
                            config=EvalConfig(gt_samples=20_000, crop=False))
    assert nocrop.n_cropped == 0 and nocrop.precision < 0.93


def test_uniform_sampling_by_area():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [3, 0, 1], [0, 3, 1]], float)
    t = np.array([[0, 1, 2], [3, 4, 5]])  # areas 0.5 and 4.5
    _, tri = sample_mesh_uniform(v, t, 100_000, seed=0)
    assert np.mean(tri == 1) == pytest.approx(0.9, abs=0.005)
    assert triangle_areas(v, t).tolist() == pytest.approx([0.5, 4.5])
    mv, mt = merge_meshes([(v[:3], t[:1]), (v[3:], t[:1])])
    assert mt.tolist() == [[0, 1, 2], [3, 4, 5]]


def test_bad_inputs(plane):
    with pytest.raises(InputError, match="no points"):
        evaluate_cloud(np.zeros((0, 3)), plane)
    with pytest.raises(InputError, match="zero area"):
        evaluate_cloud(np.ones((5, 3)), (np.zeros((3, 3)), np.array([[0, 1, 2]])))
    with pytest.raises(InputError):
        EvalConfig(tau_m=0)
    with pytest.raises(InputError, match="icp_reference"):
        EvalConfig(icp_reference="wound")
    with pytest.raises(InputError, match="density_voxel_m"):
        EvalConfig(density_voxel_m=0.0)
    with pytest.raises(InputError, match="density_fill"):
        EvalConfig(density_voxel_m=0.001, density_fill=1.5)


def test_density_coverage_at_the_fused_voxel(plane):
    """A plane sampled at 1 mm voxels (a fused cloud) has ~12.6 points within 2 mm: Filko's
    60 is never met, so the raw rule reads 0 %; scaled to the voxel (half of the full
    disc, 7 points) it reads ~100 %, and a 2 cm strip removed is missing from it."""
    g = np.arange(-SIDE / 2 + 0.0005, SIDE / 2, 0.001)
    X, Y = np.meshgrid(g, g)
    vox = np.column_stack((X.ravel(), Y.ravel(), np.zeros(X.size)))
    raw = evaluate_cloud(vox, plane, config=EvalConfig(gt_samples=20_000))
    assert raw.coverage_density == 0.0
    cfg = EvalConfig(gt_samples=20_000, density_voxel_m=0.001)
    assert cfg.density_requirement() == 7
    full = evaluate_cloud(vox, plane, config=cfg)
    assert full.coverage_density > 0.95  # the square's 1 mm border has half discs
    holed = evaluate_cloud(vox[np.abs(vox[:, 0]) > 0.01], plane, config=cfg)
    assert holed.coverage_density == pytest.approx(full.coverage_density - 0.2, abs=0.02)
    assert "scaled to the 1 mm voxels" in full.summary()["coverage"]["density_requirement"]
    # a raw cloud denser than the requirement keeps 60
    assert EvalConfig(density_voxel_m=0.0001).density_requirement() == 60


def test_icp_aligns_to_the_whole_reference_before_cropping():
    """A pit (the wound) in a plane (the skin), the cloud of both shifted 3 / 1 / 1 mm: the
    whole-reference alignment (default) undoes the shift; cropping to the pit first (the
    ``target`` reference) takes rim skin for wound and ends ~0.25 mm off."""
    v, t = grid_mesh(0.08, 0.08, 0.001)
    r2 = v[:, 0] ** 2 + v[:, 1] ** 2
    R = 0.015
    v = v.copy()
    v[:, 2] = np.where(r2 < R * R, -0.006 * (1 - r2 / R ** 2), 0.0)
    c = v[t].mean(axis=1)
    inw = c[:, 0] ** 2 + c[:, 1] ** 2 < R * R
    wound, skin = (v, t[inw]), (v, t[~inw])
    P, _ = sample_mesh_uniform(v, t, 30_000, seed=1)
    P = P[np.linalg.norm(P[:, :2], axis=1) < 0.022] + [0.003, 0.001, 0.001]
    whole = evaluate_cloud(P, wound, [skin], EvalConfig(gt_samples=20_000, icp=True))
    assert whole.transform[:3, 3] == pytest.approx([-0.003, -0.001, -0.001], abs=5e-5)
    assert whole.error_stats()["mean_m"] < 5e-6
    assert np.allclose(whole.reference_transform[:3, 3], whole.transform[:3, 3], atol=5e-5)
    crop_first = evaluate_cloud(P, wound, [skin], EvalConfig(gt_samples=20_000, icp=True,
                                                             icp_reference="target"))
    assert crop_first.error_stats()["mean_m"] > 1e-4


# -- the command ----------------------------------------------------------------------------


@pytest.fixture
def scene_dir(tmp_path, plane):
    from surfcli.rig.sim.scene import Scene, SceneMesh, save_scene

    v, t = plane
    mesh = SceneMesh("skin", "subject", v + [0, 0, 0.05], t, np.full(v.shape, 0.8))
    tv, tt = grid_mesh(0.4, 0.4, 0.05)
    table = SceneMesh("table", "table", tv, tt, np.full(tv.shape, 0.5))
    return save_scene(Scene("plane", [mesh, table]), tmp_path / "scene")


def test_cli_eval_json_and_files(cli, tmp_path, scene_dir, exact):
    f = tmp_path / "rec.npz"
    np.savez(f, points=exact + [0, 0, 0.051])
    res = cli("eval", tmp_path / "run", "--scene", scene_dir, "--input", f, "--json",
              "--gt-samples", "20000")
    assert res.code == 0, res
    doc = json.loads(res.out)
    assert doc["schema"] == "surfcli/eval@1"
    assert doc["target"] == "subject"
    assert doc["cloud_to_mesh"]["mean_m"] == pytest.approx(0.001, abs=1e-6)
    assert doc["fscore"] == 1.0
    assert set(doc["chamfer"]) >= {"sum_of_means_m", "sum_of_mean_squares_m2"}
    assert doc == json.loads((tmp_path / "run" / "eval" / "rec.json").read_text())
    assert (tmp_path / "run" / "eval" / "rec.png").read_bytes()[:4] == b"\x89PNG"


def _one_line_error(res):
    lines = [ln for ln in res.err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), res.err
    return lines[0]


def test_cli_eval_missing_ground_truth(cli, tmp_path, scene_dir, exact):
    f = tmp_path / "rec.npz"
    np.savez(f, points=exact)
    res = cli("eval", tmp_path / "run", "--scene", tmp_path / "nowhere", "--input", f)
    assert res.code == 2
    assert "no such scene folder" in _one_line_error(res)
    res = cli("eval", tmp_path / "run", "--scene", scene_dir, "--input", f, "--target",
              "wound")
    assert res.code == 2
    assert "no wound mesh" in _one_line_error(res)


def test_cli_eval_needs_scene(cli, tmp_path):
    res = cli("eval", tmp_path / "run")
    assert res.code == 2
    assert "--scene" in res.err
