"""``surfcli report``: the self-contained report.html (surfcli/report/html.py).

The fixture run directories are small and synthetic, written with surfcli's own writers
(``write_json``, ``write_cloud``, ``write_frame``, ``RunDir``), with values chosen so that
the page's numbers and the 3D figure's coordinates have known answers. The browser test
(tests/test_report_browser.py) opens the same fixtures in headless Chromium.
"""

from __future__ import annotations

import base64
import csv
import gzip
import io
import json
import re
from pathlib import Path

import numpy as np
import pytest

from surfcli.runs.clouds import Cloud, write_cloud
from surfcli.runs.jsonio import write_json
from surfcli.runs.rundir import RunDir

SUBJECT_RGB = (40, 200, 70)   # a colour nothing else in the page has (browser test)
WOUND_RGB = (220, 40, 200)


# -- fixtures ----------------------------------------------------------------------------
def _png(path: Path, rgb=(200, 60, 60), size=(120, 80)) -> Path:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", size, rgb).save(path, "PNG")
    return path


def _records(run: RunDir, records: list[dict]) -> None:
    """Append manifest records as commands write them (``CommandRecord.finish``)."""
    full = []
    for i, r in enumerate(records):
        full.append({"command": r["command"], "argv": ["surfcli", r["command"], str(run.root)],
                     "surfcli_version": "0.1.0", "config": {}, "seed": r.get("seed", 0),
                     "inputs": r.get("inputs", []), "outputs": [],
                     "results": r.get("results", {}),
                     "start": f"2026-01-01T10:00:{i:02d}.000+00:00",
                     "end": f"2026-01-01T10:00:{i:02d}.500+00:00", "seconds": 0.5,
                     "exit_status": r.get("exit_status", 0), "error": r.get("error"),
                     "host": "testhost", "pid": 1})
    run.ensure()
    run.update_manifest(lambda doc: doc["commands"].extend(full))


def _rig(root: Path, robot: dict | None = None, K=None, wh=(80, 60)) -> None:
    K = K if K is not None else [[60.0, 0, 40.0], [0, 60.0, 30.0], [0, 0, 1]]
    write_json(root / "rig" / "rig.json", "rig", 1, {
        "backend": "sim",
        "camera": {"model": "d435i", "kind": "active stereo", "width": wh[0], "height": wh[1],
                   "K": K, "min_range_m": 0.177, "max_range_m": 3.0,
                   "depth_rms_m": {"0.30": 0.0003, "0.50": 0.0009}},
        "robot": robot or {"kind": "free_mount", "trans_sigma_m": 0.001,
                           "rot_sigma_rad": 0.0035},
        "tool_T_cam": np.eye(4), "base_T_scene": np.eye(4)})


def half_cylinder(n: int, radius: float = 0.08, length: float = 0.4, seed: int = 0):
    """Points on the top half of a cylinder along x, resting on z = 0 (a 'leg')."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-length / 2, length / 2, n)
    a = rng.uniform(0.0, np.pi, n)
    return np.column_stack([x, radius * np.cos(a), radius * np.sin(a)])


def _rz(deg: float, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = t
    return T


def probe_poses_cloud(n: int = 5, radius: float = 0.08) -> np.ndarray:
    """Probe poses on the cylinder's crest, z into the skin (down), x along the travel."""
    T = np.repeat(np.eye(4)[None], n, axis=0)
    T[:, :3, 0] = [1, 0, 0]
    T[:, :3, 1] = [0, -1, 0]
    T[:, :3, 2] = [0, 0, -1]
    T[:, 0, 3] = np.linspace(-0.05, 0.05, n)
    T[:, 2, 3] = radius
    return T


USPLAN_BASE_T_SCENE = _rz(90.0, (-0.3, 0.0, -0.3))


def build_rus_run(root: Path, n_subject: int = 5000) -> dict:
    """A RUS run: rig, localize, optimize, register, score, eval, usplan. Returns the known
    values the page must show."""
    from surfcli.rus.optimize import HISTORY_FIELDS

    run = RunDir(root)
    # the second capture sweeps optimize's chosen trajectory (its record reads best.json)
    _records(run, [{"command": "capture", "results": {"capture": "top"}},
                   {"command": "localize"}, {"command": "optimize"},
                   {"command": "capture", "results": {"capture": "sweep"},
                    "inputs": [{"path": "optimize/best.json", "sha256": "0" * 64}]},
                   *({"command": c} for c in ("register", "score", "eval", "usplan"))])
    _rig(root)
    loc = root / "localize"
    write_json(loc / "localize.json", "localize", 1, {
        "source": {"kind": "capture", "capture": "top", "frames": "first"}, "frame": "base",
        "start": [-0.2, 0.0, 0.08], "end": [0.2, 0.0, 0.08], "sweep_length_m": 0.4321,
        "subject_label": 1, "subject_points": 1234, "n_clusters": 3,
        "n_input_points": 100000, "n_downsampled_points": 9000,
        "clusters": [{"eligible": False}, {"eligible": True}, {"eligible": True}],
        "timings_s": {"voxel": 0.1, "clusters": 0.2}})
    _png(loc / "localize.png")
    # optimize: 2 epochs x 3 agents, one unreachable (no score)
    scores = [0.41, 0.45, None, 0.47, 0.52, 0.50]
    rows = []
    for i, s in enumerate(scores):
        h = np.linspace(0.20 + 0.01 * i, 0.25 + 0.01 * i, 11)
        rows.append({"round": i // 3, "agent": i % 3, "seed": i,
                     "status": "ok" if s is not None else "unreachable",
                     "h_min": h.min(), "h_mean": h.mean(), "h_max": h.max(),
                     "heights": ";".join(f"{v:.4f}" for v in h),
                     "score": "" if s is None else s, "message": ""})
    buf = io.StringIO()
    w = csv.DictWriter(buf, HISTORY_FIELDS, lineterminator="\n", restval="")
    w.writeheader()
    w.writerows(rows)
    (root / "optimize").mkdir(parents=True, exist_ok=True)
    (root / "optimize" / "history.csv").write_text(buf.getvalue())
    write_json(root / "optimize" / "optimize.json", "optimize", 1, {
        "optimizer": "cem", "seed": 0, "sweeps": 6, "agents": 6, "rounds": 2,
        "robot_minutes": 2.5, "converged_at_epoch": None, "height_range_m": [0.18, 0.36],
        "best": {"round": 1, "agent": 1, "score": 0.52, "metric1": 0.9, "metric2": 0.8,
                 "metric3": 0.2, "height_min_m": 0.24, "height_max_m": 0.29},
        "per_round": [{"round": 0, "mean": 0.43, "std": 0.02, "max": 0.45, "n": 2},
                      {"round": 1, "mean": 0.4967, "std": 0.02, "max": 0.52, "n": 3}],
        "config": {}})
    best_h = np.linspace(0.24, 0.29, 11)
    poses = [{"index": i, "scene_T_cam": _rz(0, (x, 0.0, 0.3)),
              "planned_base_T_cam": _rz(0, (x, 0.0, 0.3))}
             for i, x in enumerate(np.linspace(0.2, -0.2, 11))]
    write_json(root / "optimize" / "best.json", "trajectory", 1, {
        "frame": "base", "units": "m", "heights_m": best_h, "score": 0.52, "poses": poses,
        "height_reference": "camera optical centre above the subject's highest point"})
    _png(root / "optimize" / "optimize.png")
    # register: the composite's subject in a colour nothing else has
    pts = half_cylinder(n_subject)
    reg = root / "register" / "sweep"
    write_cloud(reg / "subject.ply", Cloud(pts, np.tile(SUBJECT_RGB, (len(pts), 1))))
    write_json(reg / "composite.json", "composite", 1, {
        "capture": "sweep", "method": "stitch", "fusion": "voxel", "frames": 34,
        "points": 20000, "subject_points": n_subject, "voxel_size_m": 0.002, "seconds": 1.0,
        "warnings": []})
    write_json(root / "score" / "sweep.json", "score", 1, {
        "name": "sweep", "input": "captures/sweep", "score": 0.4977,
        "metrics": {"metric1": {"value": 0.8996}, "metric2": {"value": 0.9415},
                    "metric3": {"value": 0.333}},
        "weights": {"beta1": 0.33, "beta2": 0.33, "beta3": 0.33},
        "points": {"total": 20000, "subject": n_subject}})
    _png(root / "score" / "sweep.png")
    write_json(root / "eval" / "sweep.json", "eval", 1, {
        "name": "sweep", "target": "subject", "points": {"input": 20000, "evaluated": 9000},
        "cloud_to_mesh": {"mean_m": 0.00118, "std_m": 0.001, "rms_m": 0.0015, "max_m": 0.04,
                          "median_m": 0.001, "share_under": {"0.15mm": 0.07, "0.25mm": 0.12,
                                                             "0.5mm": 0.24}},
        "tau_m": 0.002, "precision": 0.84, "recall": 0.366, "fscore": 0.5099,
        "completeness_mean_m": 0.03, "chamfer": {"sum_of_means_m": 0.037},
        "coverage": {"within_tau": 0.366, "density": 0.0}, "icp": {"applied": False}})
    # usplan: poses known in the cloud frame, written in the robot base frame
    Tc = probe_poses_cloud()
    Tb = USPLAN_BASE_T_SCENE @ Tc
    reach = [True, True, True, True, False]
    write_cloud(root / "usplan" / "roi.ply", Cloud(pts[np.abs(pts[:, 0]) < 0.05]))
    write_json(root / "usplan" / "trajectory.json", "usplan", 1, {
        "side": "left", "input": str(reg / "composite.ply"), "frame": "base",
        "subject": "localize", "base_T_scene": USPLAN_BASE_T_SCENE, "speed_m_s": 0.01,
        "approach": Tb[0], "retreat": Tb[-1],
        "poses": [{"index": i, "base_T_probe": T, "normal": [0, 0, 1], "time_s": float(i),
                   "path_m": 0.025 * i, "reachable": reach[i],
                   "reason": "ok" if reach[i] else "joint limit"} for i, T in enumerate(Tb)],
        "summary": {"side": "left", "key_points": 7, "poses": 5, "path_length_m": 0.1,
                    "duration_s": 10.0, "reachable": 4, "robot": "ur3e", "force_n": 5.0,
                    "roi_roi_points": 321},
        "evaluation": {"vessel_coverage": 0.875, "poses": 5, "normal_error_median_deg": 0.4,
                       "normal_error_p95_deg": 1.3, "normal_error_max_deg": 1.4,
                       "contact_distance_median_m": 0.0002, "plane": "transverse",
                       "aperture_m": 0.04, "depth_m": 0.06}})
    _png(root / "usplan" / "usplan.png")
    return {"subject": pts, "probe_cloud": Tc, "reachable": reach}


def build_wound_run(root: Path, n: int = 4000) -> dict:
    """A wound run: nbv/final.ply, summary.json, transforms.json, two cycles."""
    run = RunDir(root)
    _records(run, [{"command": "nbv", "seed": 3}])
    _rig(root, robot={"kind": "sim_arm", "model": "ur5e", "reach_m": 0.85},
         K=[[800.0, 0, 516], [0, 800.0, 386], [0, 0, 1]], wh=(1032, 772))
    rng = np.random.default_rng(1)
    xy = rng.uniform(-0.1, 0.1, (n, 2))
    z = -0.2 - 0.01 * np.exp(-(xy ** 2).sum(1) / 0.001)  # a shallow wound bed at the centre
    pts = np.column_stack([xy, z])
    write_cloud(root / "nbv" / "final.ply", Cloud(pts, np.tile(WOUND_RGB, (n, 1))))
    cams = [_rz(0, (0.0, 0.0, 0.45)), _rz(0, (0.15, 0.0, 0.40))]
    for T in cams:  # looking down: camera z = -world z
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    write_json(root / "nbv" / "transforms.json", "nbv-transforms", 1, {
        "frame": "base", "recordings": [{"index": i, "base_T_cam": T,
                                         "reported_base_T_cam": T} for i, T in enumerate(cams)]})
    write_json(root / "nbv" / "summary.json", "nbv-summary", 1, {
        "views": 2, "stop_reason": "complete", "status": "ok", "failure": None, "wound": 0,
        "detections": [{"area_px": 100}], "path_length_m": 0.5, "seconds": 3.0,
        "voi": {"centre": [0.0, 0.0, -0.205], "axes": np.eye(3),
                "half_size_m": [0.03, 0.02, 0.01]},
        "refinement": None, "robot": "ur5e", "sensor": "phoxi-m",
        "cycles": [{"index": i, "classes": {"core": 100, "outlier": 1, "frontier": 5 - i,
                                            "edge": 9}, "dplanes": 1, "hypotheses": 2,
                    "why_next": "best reachable hypothesis"} for i in range(2)]})
    for i in range(2):
        _png(root / "nbv" / f"cycle_{i}" / "cycle.png", rgb=(60, 60, 200))
    return {"cams": cams, "voi_centre": np.array([0.0, 0.0, -0.205])}


def build_capture_run(root: Path) -> None:
    """Only a capture: one 64x48 frame and its trajectory.json."""
    from surfcli.runs.frame import Frame
    from surfcli.runs.frames import write_frame

    run = RunDir(root)
    _records(run, [{"command": "capture"}])
    d = root / "captures" / "top"
    rng = np.random.default_rng(0)
    depth = np.full((48, 64), 0.5, np.float32)
    depth[:, :8] = 0.0
    color = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    write_frame(d / "frame_000000.npz", Frame(depth, color, K, np.eye(4), sensor="d435i"))
    write_json(d / "trajectory.json", "trajectory", 1, {
        "frame": "base", "units": "m", "sensor": "d435i", "rig": "sim",
        "poses": [{"index": 0, "file": "frame_000000.npz", "base_T_cam": np.eye(4),
                   "timestamp": 0.0}]})


def figure(html: str, fid: str) -> dict:
    m = re.search(rf'<script type="application/json" id="{fid}-data">(.*?)</script>', html,
                  re.S)
    assert m, f"no figure {fid}"
    return json.loads(m.group(1).replace("<\\/", "</"))


def typed_array(v) -> np.ndarray:
    if isinstance(v, dict):
        return np.frombuffer(base64.b64decode(v["bdata"]), np.dtype(v["dtype"]).newbyteorder("<"))
    return np.array([np.nan if e is None else e for e in v], float)


def trace(fig: dict, prefix: str) -> dict:
    found = [t for t in fig["data"] if str(t.get("name", "")).startswith(prefix)]
    assert found, f"no trace {prefix!r} in {[t.get('name') for t in fig['data']]}"
    return found[0]


@pytest.fixture
def report_cli(cli, monkeypatch):
    """``surfcli report ...`` through the real entry point, whatever cli/__init__.py says."""
    from surfcli import cli as cli_pkg

    monkeypatch.setitem(cli_pkg.COMMANDS, "report",
                        ("surfcli.cli.report", "report", "Write report.html."))
    return lambda *a: cli("report", *a)


# -- the page ----------------------------------------------------------------------------
def test_rus_report_sections_and_numbers(tmp_path, report_cli):
    build_rus_run(tmp_path / "run")
    r = report_cli(tmp_path / "run", "--json")
    assert r.code == 0, r
    out = json.loads(r.out)
    assert out["sections"] == ["clinician-rus", "view3d", "localize", "optimize", "register",
                               "score", "eval", "usplan", "rig", "provenance"]
    assert out["warnings"] == [] and out["figures"] == 3
    page = (tmp_path / "run" / "report.html").read_text()
    assert out["bytes"] == len(page.encode())
    for text in ("43.2 cm",            # localize sweep length
                 "0.5200 (epoch 1, agent 1)", "0.4977", "0.8996",
                 "1.18 mm", "0.510",   # eval mean error and F-score
                 "4 of 5", "87.5 %",   # usplan reachable, vessel coverage
                 "joint limit", "d435i (active stereo), 80×60"):
        assert text in page, text
    assert '<span class="badge ok">ok</span>' in page
    # the table of contents links every section
    for sid in out["sections"]:
        assert f'href="#{sid}"' in page and f'<section id="{sid}"' in page
    # every stage PNG embedded once: localize, optimize, score, usplan
    assert page.count("data:image/png;base64,") == 4


def test_3d_view_has_known_geometry(tmp_path):
    from surfcli.report.html import make_report

    known = build_rus_run(tmp_path / "run")
    rep = make_report(tmp_path / "run")
    fig = figure(rep.html, "fig-3d-rus")
    sub = trace(fig, "subject")
    P = np.column_stack([typed_array(sub[k]) for k in "xyz"])
    assert np.array_equal(P, known["subject"].astype("<f4"))  # all 5,000 points, in order
    assert sub["marker"]["color"][0] == "#%02x%02x%02x" % SUBJECT_RGB
    # probe positions: usplan's base-frame poses mapped back into the cloud frame, lifted
    # 2 mm along the outward normal (+z here)
    path = trace(fig, "probe trajectory")
    Q = np.column_stack([typed_array(path[k]) for k in "xyz"])
    want = known["probe_cloud"][:, :3, 3] + [0, 0, 0.002]
    np.testing.assert_allclose(Q, want, atol=2e-5)
    assert path["marker"]["color"] == ["#16a34a"] * 4 + ["#dc2626"]  # last is unreachable
    axis = trace(fig, "probe axis")
    A = np.column_stack([typed_array(axis[k]) for k in "xyz"]).reshape(-1, 3, 3)
    np.testing.assert_allclose(A[:, 1], known["probe_cloud"][:, :3, 3], atol=1e-5)
    np.testing.assert_allclose(A[:, 0] - A[:, 1], [[0, 0, 0.04]] * 5, atol=1e-5)  # 4 cm up
    assert np.isnan(A[:, 2]).all()  # gaps between segments
    cone = trace(fig, "probe direction")
    np.testing.assert_allclose(np.column_stack([cone["u"], cone["v"], cone["w"]]),
                               [[0, 0, -1]] * 5, atol=1e-4)
    roi = trace(fig, "RoI")
    assert len(typed_array(roi["x"])) == int((np.abs(known["subject"][:, 0]) < 0.05).sum())


def test_3d_view_subsamples_large_clouds(tmp_path, monkeypatch):
    from surfcli.report import report_sections
    from surfcli.report.html import make_report

    known = build_rus_run(tmp_path / "run")
    monkeypatch.setattr(report_sections, "MAX_SUBJECT_POINTS", 1000)
    a = make_report(tmp_path / "run").html
    sub = trace(figure(a, "fig-3d-rus"), "subject (1,000 of 5,000 points)")
    P = np.column_stack([typed_array(sub[k]) for k in "xyz"])
    assert len(P) == 1000 and len(np.unique(P, axis=0)) == 1000
    S = {tuple(p) for p in known["subject"].astype("<f4")}
    assert all(tuple(p) in S for p in P)  # a subset, not an interpolation
    assert make_report(tmp_path / "run").html == a  # the same subsample every time


def test_wound_report_shows_model_and_recording_poses(tmp_path, report_cli):
    known = build_wound_run(tmp_path / "w")
    r = report_cli(tmp_path / "w", "--json")
    assert r.code == 0, r
    assert json.loads(r.out)["sections"] == ["clinician-wound", "view3d-wound", "nbv", "rig",
                                             "provenance"]
    page = (tmp_path / "w" / "report.html").read_text()
    assert "wound (from the stages present)" in page and "2 (complete)" in page
    assert page.count("<details>") == 1  # earlier cycle figures folded, the last one open
    fig = figure(page, "fig-3d-wound")
    for i, T in enumerate(known["cams"]):
        cam = [t for t in fig["data"] if t.get("name") == f"recording {i}"]
        marker = [t for t in cam if t["mode"] == "markers+text"][0]
        np.testing.assert_allclose([marker["x"][0], marker["y"][0], marker["z"][0]],
                                   T[:3, 3], atol=1e-5)
        lines = [t for t in cam if t["mode"] == "lines"][0]
        seg = np.column_stack([typed_array(lines[k]) for k in "xyz"]).reshape(-1, 3, 3)
        # 8 pyramid edges, then the optical axis to the depth of the VOI centre
        assert len(seg) == 9
        depth = T[2, 3] - known["voi_centre"][2]
        np.testing.assert_allclose(seg[-1, 1], T[:3, 3] + depth * T[:3, 2], atol=1e-5)
    box = trace(fig, "volume of interest")
    edges = np.column_stack([typed_array(box[k]) for k in "xyz"]).reshape(-1, 3, 3)
    assert len(edges) == 12
    np.testing.assert_allclose(np.sort(np.linalg.norm(edges[:, 1] - edges[:, 0], axis=1)),
                               [0.02] * 4 + [0.04] * 4 + [0.06] * 4, atol=1e-6)


def test_capture_only_run_has_no_plotly_bundle(tmp_path, report_cli):
    build_capture_run(tmp_path / "c")
    r = report_cli(tmp_path / "c", "--json")
    assert r.code == 0, r
    out = json.loads(r.out)
    assert out["sections"] == ["captures", "provenance"] and out["figures"] == 0
    page = (tmp_path / "c" / "report.html").read_text()
    assert "plotly-js-gz" not in page and 'data-plots="none"' in page
    assert out["bytes"] < 100_000
    assert page.count("data:image/png;base64,") == 1  # the frame's colour and depth thumbnail


def test_page_is_self_contained_and_embeds_plotly_once(tmp_path):
    from surfcli.report.html import make_report, plotly_bundle

    build_rus_run(tmp_path / "run")
    page = make_report(tmp_path / "run").html
    blobs = re.findall(r'<script type="application/octet-stream" id="plotly-js-gz">(.*?)'
                       r"</script>", page, re.S)
    assert len(blobs) == 1
    assert gzip.decompress(base64.b64decode(blobs[0])) == plotly_bundle()
    assert "<link" not in page and "<iframe" not in page
    refs = re.findall(r'\b(?:src|href)\s*=\s*"([^"]*)"', page)
    assert refs and all(r.startswith(("data:image/png;base64,", "#")) for r in refs), \
        sorted({r[:30] for r in refs})
    assert len(re.findall(r"<script(?![^>]*\btype=)[^>]*>", page)) == 1  # the loader only
    text = re.sub(r'id="plotly-js-gz">.*?</script>', "", page, flags=re.S)
    text = re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]+", "", text)
    assert "http://" not in text and "https://" not in text and "@import" not in text


def test_report_is_deterministic_and_recorded(tmp_path, report_cli):
    build_rus_run(tmp_path / "run")
    assert report_cli(tmp_path / "run").code == 0
    first = (tmp_path / "run" / "report.html").read_bytes()
    assert report_cli(tmp_path / "run").code == 0
    assert (tmp_path / "run" / "report.html").read_bytes() == first
    doc = json.loads((tmp_path / "run" / "run.json").read_text())
    recs = [c for c in doc["commands"] if c["command"] == "report"]
    assert len(recs) == 2 and all(c["exit_status"] == 0 for c in recs)
    import hashlib

    assert recs[-1]["outputs"] == [{"path": "report.html",
                                    "sha256": hashlib.sha256(first).hexdigest()}]
    assert {"run.json", "usplan/trajectory.json", "register/sweep/subject.ply"} <= \
        {i["path"] for i in recs[-1]["inputs"]}
    assert ">report<" not in first.decode()  # its own records are not in the provenance
    assert not list((tmp_path / "run").glob(".tmp-*"))


def test_write_report_core_function_and_out(tmp_path):
    from surfcli.report.html import write_report

    build_capture_run(tmp_path / "c")
    seen: list[str] = []
    p = write_report(tmp_path / "c", out=tmp_path / "elsewhere" / "r.html", record=False,
                     on_warning=seen.append)
    assert p == tmp_path / "elsewhere" / "r.html" and p.read_text().startswith("<!DOCTYPE")
    assert seen == [] and not (tmp_path / "c" / "report.html").exists()
    doc = json.loads((tmp_path / "c" / "run.json").read_text())
    assert [c["command"] for c in doc["commands"]] == ["capture"]  # record=False


def test_failed_run_says_so(tmp_path, report_cli):
    root = tmp_path / "f"
    _records(RunDir(root), [{"command": "capture"},
                            {"command": "localize", "exit_status": 1,
                             "error": "no subject cluster found"}])
    r = report_cli(root)
    assert r.code == 0, r
    page = (root / "report.html").read_text()
    assert '<span class="badge bad">failed</span>' in page
    assert "localize: exit 1: no subject cluster found" in page
    # a later success of the same step clears it
    _records(RunDir(root), [{"command": "localize"}])
    assert report_cli(root).code == 0
    assert '<span class="badge ok">ok</span>' in (root / "report.html").read_text()


# -- bad input ---------------------------------------------------------------------------
def _one_line_error(r, code=2):
    assert r.code == code, r
    lines = [ln for ln in r.err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), r.err
    assert "Traceback" not in r.err


def test_missing_run_dir_exits_2(tmp_path, report_cli):
    r = report_cli(tmp_path / "nope")
    _one_line_error(r)
    assert "no such run directory" in r.err
    assert not (tmp_path / "nope").exists()  # nothing created


def test_folder_without_manifest_exits_2(tmp_path, report_cli):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "notes.txt").write_text("mine")
    r = report_cli(tmp_path / "x")
    _one_line_error(r)
    assert "not a surfcli run directory" in r.err
    assert sorted(p.name for p in (tmp_path / "x").iterdir()) == ["notes.txt"]


@pytest.mark.parametrize("text,what", [
    ('{"schema": "surfcli/run@2", "commands": []}', "schema version 2"),
    ('{"schema": "surfcli/capture@1"}', "expected schema 'surfcli/run@1'"),
    ("{not json", "not valid JSON"),
    ('{"schema": "surfcli/run@1", "commands": 5}', "'commands' must be a list"),
])
def test_bad_manifest_exits_2(tmp_path, report_cli, text, what):
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "run.json").write_text(text)
    r = report_cli(tmp_path / "r")
    _one_line_error(r)
    assert what in r.err
    assert not (tmp_path / "r" / "report.html").exists()


def test_out_is_a_directory_exits_2(tmp_path, report_cli):
    build_capture_run(tmp_path / "c")
    (tmp_path / "d").mkdir()
    r = report_cli(tmp_path / "c", "--out", tmp_path / "d")  # click's usage error
    assert r.code == 2 and "is a directory" in r.err and "Traceback" not in r.err
    from surfcli.errors import InputError
    from surfcli.report.html import write_report

    with pytest.raises(InputError, match="is a directory"):
        write_report(tmp_path / "c", out=tmp_path / "d")
    assert not (tmp_path / "c" / "report.html").exists()


@pytest.mark.parametrize("damage,section,what", [
    (lambda r: (r / "score" / "sweep.json").write_text('{"schema": "surfcli/score@1", '),
     "score", "not valid JSON"),
    (lambda r: (r / "eval" / "sweep.json").write_text('{"schema": "surfcli/eval@9"}'),
     "eval", "schema version 9"),
    (lambda r: (r / "localize" / "localize.png").write_bytes(b"GIF89a..."),
     "localize", "not a PNG"),
    (lambda r: (r / "optimize" / "history.csv").write_text("a,b\n1,2\n"),
     "optimize", "not an optimize history"),
    (lambda r: (r / "optimize" / "history.csv").write_text(
        "round,agent,status,score\n0,zero,ok,0.5\n"), "optimize", "row 2 is malformed"),
    (lambda r: (r / "register" / "sweep" / "subject.ply").write_bytes(b"ply\ngarbage"),
     "view3d", "subject.ply"),
    (lambda r: (r / "usplan" / "trajectory.json").write_text(
        '{"schema": "surfcli/usplan@1", "base_T_scene": [[1, 0], [0, 1]], "poses": []}'),
     "view3d", "4x4"),
])
def test_corrupt_stage_file_skips_its_section_with_a_warning(tmp_path, report_cli, damage,
                                                             section, what):
    build_rus_run(tmp_path / "run")
    damage(tmp_path / "run")
    r = report_cli(tmp_path / "run", "--json")
    assert r.code == 0, r
    out = json.loads(r.out)
    assert len(out["warnings"]) >= 1 and what in out["warnings"][0], out["warnings"]
    assert "warning:" in r.err and what in r.err.replace("\n", " ")
    page = (tmp_path / "run" / "report.html").read_text()
    m = re.search(rf'<section id="{section}" class="card"><h2>[^<]*</h2>(.*?)</section>',
                  page, re.S)
    assert m and m.group(1).startswith('<div class="alert warn">'), section
    assert "Some files could not be read" in page
    # the other sections are still there
    assert {"rig", "provenance", "register"} <= set(out["sections"])


def test_help_names_the_output(cli, monkeypatch):
    from surfcli import cli as cli_pkg

    monkeypatch.setitem(cli_pkg.COMMANDS, "report",
                        ("surfcli.cli.report", "report", "Write report.html."))
    r = cli("report", "--help")
    assert r.code == 0 and "report.html" in r.out and "--out" in r.out and "offline" in r.out


# -- the clinician's sections --------------------------------------------------------------
RIM_RADIUS = 0.03
RIM_Z = -0.2
"""The synthetic rim: a circle on the wound fixture's skin plane (z = -0.2) about its bed."""
# name: (value SI, unit, uncertainty SI, seen fraction) -> shown as (value, ± unc) in cm/cm²/ml
MEASURE_VALUES = {
    "perimeter": (2 * np.pi * RIM_RADIUS, "m", 0.0004, 1.0),
    "opening_area": (np.pi * RIM_RADIUS ** 2, "m2", 0.6e-4, 1.0),
    "opening_area_projected": (0.0028, "m2", 0.5e-4, 1.0),
    "bed_area": (0.0031, "m2", 1.0e-4, 0.97),
    "length": (0.06, "m", 0.0003, 1.0),
    "width": (0.058, "m", 0.0003, 1.0),
    "max_depth": (0.0100, "m", 0.0002, 0.97),
    "mean_depth": (0.0045, "m", 0.0002, 0.97),
    "volume": (1.4e-5, "m3", 3e-7, 0.97),
    "undermined_volume": (None, "m3", None, 0.0),
    "undermining_extent": (0.004, "m", 0.001, 0.4),
}
SHOWN = {"perimeter": ("18.85 cm", "± 0.04 cm"), "opening_area": ("28.3 cm²", "± 0.6 cm²"),
         "opening_area_projected": ("28.0 cm²", "± 0.5 cm²"),
         "bed_area": ("31.0 cm²", "± 1.0 cm²"), "length": ("6.00 cm", "± 0.03 cm"),
         "width": ("5.80 cm", "± 0.03 cm"), "max_depth": ("1.00 cm", "± 0.02 cm"),
         "mean_depth": ("0.45 cm", "± 0.02 cm"), "volume": ("14.0 ml", "± 0.3 ml"),
         "undermined_volume": ("not measured", ""), "undermining_extent": ("0.4 cm", "± 0.1 cm")}


def rim_circle(n: int = 64) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.column_stack([RIM_RADIUS * np.cos(a), RIM_RADIUS * np.sin(a), np.full(n, RIM_Z)])


def write_measure(root: Path, complete: bool = True, missing=(), **edit) -> dict:
    """A measure.json (surfcli/measure@1, the schema of docs/measure.md) and rim.json in a
    run, with known values; ``edit`` replaces top-level fields. Returns the body."""
    (root / "measure").mkdir(parents=True, exist_ok=True)
    (root / "measure" / "rim.json").write_text(json.dumps({"points": rim_circle().tolist()}))
    body = {"input": "nbv/final.ply", "units": "m", "complete": complete,
            "missing": list(missing),
            "rim": {"source": "colour", "points": 64, "file": "measure/rim.json"},
            "skin_model": "thin-plate spline through the periwound ring (5-15 mm out)",
            "measures": {k: {"value": v, "unit": u, "uncertainty": e, "seen_fraction": f,
                             "method": f"{k} by the test"}
                         for k, (v, u, e, f) in MEASURE_VALUES.items()},
            "tissue": {"red": 0.6, "yellow": 0.3, "black": 0.05,
                       "thresholds": "HSV: red H<20 or >340, yellow 20-70, black V<0.2"},
            "body_axis": "unknown"}
    body.update(edit)
    write_json(root / "measure" / "measure.json", "measure", 1, body)
    return body


def write_scene(root: Path, kind: str = "wound-venous", seed: int = 3) -> None:
    write_json(root / "scene" / "scene.json", "scene", 1, {
        "name": f"{kind}-seed{seed}", "meshes": [], "generator": {"kind": kind, "seed": seed}})


def _section(page: str, sid: str) -> str:
    m = re.search(rf'<section id="{sid}" class="[^"]*"><h2>[^<]*</h2>(.*?)</section>', page,
                  re.S)
    assert m, sid
    return m.group(1)


def _text(fragment: str) -> str:
    import html as _html

    blocks = re.sub(r"</(td|th|tr|p|li|div|h\d)>", " ", fragment)
    return " ".join(_html.unescape(re.sub(r"<[^>]+>", "", blocks)).split())


def test_wound_clinician_section_shows_measure_json_in_clinical_units(tmp_path):
    from surfcli.report.html import make_report

    build_wound_run(tmp_path / "w")
    write_scene(tmp_path / "w")
    write_measure(tmp_path / "w")
    rep = make_report(tmp_path / "w")
    assert rep.sections[0] == "clinician-wound" and rep.warnings == []
    page = rep.html
    # the clinician's card comes before the summary and the research detail
    assert page.index('<section id="clinician-wound"') < page.index('<section id="overview"') \
        < page.index('<section id="view3d-wound"')
    assert "<title>Wound recording · phantom wound-venous, seed 3 · 2026-01-01</title>" in page
    assert "<h1>Wound recording · phantom wound-venous, seed 3 · 2026-01-01</h1>" in page
    sec = _section(page, "clinician-wound")
    assert 'data-verdict="ready">Scan complete</p>' in sec
    for name, (value, unc) in SHOWN.items():
        row = re.search(rf'<tr data-measure="{name}">(.*?)</tr>', sec, re.S)
        assert row, name
        cells = [_text(c).strip() for c in re.findall(r"<td[^>]*>(.*?)</td>", row.group(1))]
        assert cells[0] == value and cells[1] == unc, (name, cells)
    assert "6.00 × 5.80 cm, area 28.3 cm², depth 1.00 cm, volume 14.0 ml" in sec
    assert re.search(r'<tr data-measure="bed_area">.*?97 %', sec, re.S)
    assert "60 % of the bed area" in sec and "30 % of the bed area" in sec and \
        "5 % of the bed area" in sec and "HSV: red" in sec
    assert "not known" in sec  # body axis unknown: the length is the wound's own axis


def test_wound_clinician_3d_view_has_rim_and_known_depths(tmp_path):
    from surfcli.report.html import make_report

    build_wound_run(tmp_path / "w")
    write_measure(tmp_path / "w")
    page = make_report(tmp_path / "w").html
    assert make_report(tmp_path / "w").html == page  # deterministic, like the rest
    fig = figure(page, "fig-clin-wound")
    rim = trace(fig, "rim")
    R = np.column_stack([rim[k] for k in "xyz"])
    np.testing.assert_allclose(R[:-1], rim_circle(), atol=1e-6)
    np.testing.assert_allclose(R[-1], R[0])  # drawn closed
    inner = trace(fig, "inside the rim")
    P = np.column_stack([typed_array(inner[k]) for k in "xyz"])
    assert np.all(np.hypot(P[:, 0], P[:, 1]) < RIM_RADIUS + 1e-6)
    # the fixture's bed is z = -0.2 - 0.01 exp(-r²/0.001): depth below the rim plane in mm
    want = 10.0 * np.exp(-(P[:, :2] ** 2).sum(1) / 0.001)
    np.testing.assert_allclose(typed_array(inner["marker"]["color"]), want, atol=1e-3)
    # seen face-on: the camera on the rim plane's normal, on the cameras' side (+z here)
    eye = fig["layout"]["scene"]["camera"]["eye"]
    np.testing.assert_allclose([eye["x"], eye["y"], eye["z"]], [0, 0, 1.9], atol=1e-3)
    outer = trace(fig, "skin around the wound")
    Q = np.column_stack([typed_array(outer[k]) for k in "xyz"])
    assert np.all(np.hypot(Q[:, 0], Q[:, 1]) > RIM_RADIUS - 1e-3)


def test_rim_depth_known_answer_on_a_tilted_plane():
    from surfcli.report.clinician import rim_depth

    # a rim on the plane through (0, 0, 0.1) tilted 30° about x; points 5 mm below it
    t = np.radians(30)
    Rx = np.array([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]])
    rim = rim_circle() - [0, 0, RIM_Z]
    rim = rim @ Rx.T + [0, 0, 0.1]
    n = Rx @ [0, 0, 1.0]
    rng = np.random.default_rng(0)
    inside_pts = (np.column_stack([rng.uniform(-0.02, 0.02, (50, 2)), np.zeros(50)]) @ Rx.T
                  + [0, 0, 0.1] - 0.005 * n)
    outside_pts = np.array([[0.05, 0, 0.1], [0, 0.06, 0.13]])
    inside, depth, normal = rim_depth(np.vstack([inside_pts, outside_pts]), rim)
    assert inside[:50].all() and not inside[50:].any()
    np.testing.assert_allclose(depth[:50], 0.005, atol=1e-9)
    np.testing.assert_allclose(normal, n, atol=1e-9)
    # turned to the given outward direction
    _, d2, n2 = rim_depth(inside_pts, rim, outward=-n)
    np.testing.assert_allclose(n2, -n, atol=1e-9)
    np.testing.assert_allclose(d2, -0.005, atol=1e-9)


def test_wound_incomplete_scan_says_what_is_missing(tmp_path):
    from surfcli.report.html import make_report

    build_wound_run(tmp_path / "w")
    write_measure(tmp_path / "w", complete=False,
                  missing=["the wound's left wall was not seen (12 % of the bed)"])
    sec = _section(make_report(tmp_path / "w").html, "clinician-wound")
    assert ('data-verdict="not-ready">Scan incomplete: the wound&#x27;s left wall was not '
            "seen (12 % of the bed)</p>") in sec
    # the NBV loop ran out of views with boundary left: said from its summary alone
    s = json.loads((tmp_path / "w" / "nbv" / "summary.json").read_text())
    s["stop_reason"] = "max views"
    write_json(tmp_path / "w" / "nbv" / "summary.json", "nbv-summary", 1,
               {k: v for k, v in s.items() if k != "schema"})
    (tmp_path / "w" / "measure" / "measure.json").unlink()
    sec = _text(_section(make_report(tmp_path / "w").html, "clinician-wound"))
    assert "Scan incomplete: the view limit (2 views) was reached before the wound was fully " \
           "seen (4 boundary points and 1 unseen surface patch still open)" in sec
    # ... unless the loop had stopped by its criterion and the views after it, aimed at the
    # unseen bed, completed it (nbv's completeness and the bed check say so)
    s["completeness"] = "complete"
    s["bed"] = {"seen_share": 0.985, "threshold": 0.98, "missing": [], "views_planned": 1,
                "loop_stop": "max views"}
    write_json(tmp_path / "w" / "nbv" / "summary.json", "nbv-summary", 1,
               {k: v for k, v in s.items() if k != "schema"})
    sec = _text(_section(make_report(tmp_path / "w").html, "clinician-wound"))
    assert "Scan complete" in sec and "view limit" not in sec
    s["bed"]["views_planned"] = 0   # the limit cut the loop short: still incomplete
    write_json(tmp_path / "w" / "nbv" / "summary.json", "nbv-summary", 1,
               {k: v for k, v in s.items() if k != "schema"})
    sec = _text(_section(make_report(tmp_path / "w").html, "clinician-wound"))
    assert "Scan incomplete: the view limit (2 views)" in sec


def test_wound_scan_with_low_ground_truth_coverage_is_incomplete(tmp_path):
    from surfcli.report.html import make_report

    build_wound_run(tmp_path / "w")
    write_json(tmp_path / "w" / "eval" / "wound.json", "eval", 1, {
        "name": "wound", "target": "wound", "tau_m": 0.002,
        "coverage": {"within_tau": 0.42}, "cloud_to_mesh": {}, "points": {}})
    sec = _text(_section(make_report(tmp_path / "w").html, "clinician-wound"))
    assert "Scan incomplete: only 42.0 % of the wound's surface was recorded (phantom ground " \
           "truth; 90 % needed)" in sec
    assert "42.0 % within 2 mm" in sec


def test_wound_without_measure_json_says_not_measured(tmp_path, report_cli):
    build_wound_run(tmp_path / "w")
    r = report_cli(tmp_path / "w", "--json")
    assert r.code == 0 and json.loads(r.out)["warnings"] == []
    sec = _text(_section((tmp_path / "w" / "report.html").read_text(), "clinician-wound"))
    assert "Scan complete" in sec and "Scan incomplete" not in sec
    assert "Wound not measured: run surfcli measure RUN" in sec
    assert "fig-clin-wound" not in sec
    # a measure that failed says why
    _records(RunDir(tmp_path / "w"), [{"command": "measure", "exit_status": 1,
                                       "error": "no wound rim found in the colour"}])
    assert report_cli(tmp_path / "w").code == 0
    sec = _text(_section((tmp_path / "w" / "report.html").read_text(), "clinician-wound"))
    assert "Wound not measured (the last surfcli measure exited 1: no wound rim found in the " \
           "colour): run surfcli measure RUN" in sec


@pytest.mark.parametrize("edit,what", [
    (lambda r: (write_measure(r), (r / "measure" / "measure.json").write_text(
        '{"schema": "surfcli/measure@1",')), "not valid JSON"),
    (lambda r: (write_measure(r), (r / "measure" / "measure.json").write_text(
        '{"schema": "surfcli/measure@2"}')), "schema version 2"),
    (lambda r: write_measure(r, measures={"perimeter": {"value": "long", "unit": "m"}}),
     "perimeter.value must be a finite number"),
    (lambda r: write_measure(r, measures={"opening_area": {"value": 0.1, "unit": "m"}}),
     "measure 'opening_area' is in m2, found 'm'"),
    (lambda r: write_measure(r, measures={"volume": {"value": 1e-5, "unit": "m3",
                                                     "seen_fraction": 1.5}}),
     "volume.seen_fraction must be within 0..1"),
    (lambda r: write_measure(r, tissue={"red": 0.8, "yellow": 0.5, "black": 0.0}),
     "the tissue shares add up to 1.300"),
    (lambda r: write_measure(r, complete="yes"), "'complete' must be true or false"),
    (lambda r: write_measure(r, tissue={"red": 0.5, "classified_share": 2}),
     "tissue.classified_share must be within 0..1"),
    (lambda r: write_measure(r, units="mm"), "units must be 'm'"),
    (lambda r: (write_measure(r), (r / "measure" / "rim.json").unlink()),
     "no such file (the rim that measure.json names)"),
    (lambda r: (write_measure(r), (r / "measure" / "rim.json").write_text(
        '{"points": [[0, 0, 0], [1, 1]]}')), "closed polyline of at least 3"),
    (lambda r: write_measure(r, rim={"source": "mask", "file": "../../etc/passwd"}),
     "outside the run directory"),
])
def test_malformed_measure_json_warns_and_the_page_still_renders(tmp_path, report_cli, edit,
                                                                  what):
    build_wound_run(tmp_path / "w")
    edit(tmp_path / "w")
    r = report_cli(tmp_path / "w", "--json")
    assert r.code == 0, r
    out = json.loads(r.out)
    assert len(out["warnings"]) == 1 and what in out["warnings"][0], out["warnings"]
    assert "warning:" in r.err and "Wound measurements not shown" in r.err
    page = (tmp_path / "w" / "report.html").read_text()
    sec = _section(page, "clinician-wound")
    # the scan line is still there (from nbv/summary.json), the measurements are not
    assert 'data-verdict="ready">Scan complete' in sec and "data-measure=" not in sec
    assert '<div class="alert warn">Wound measurements not shown' in sec
    assert "Some files could not be read" in page
    assert {"view3d-wound", "nbv", "rig"} <= set(out["sections"])


def test_rus_clinician_section_says_why_the_plan_is_not_ready(tmp_path):
    from surfcli.report.html import make_report

    build_rus_run(tmp_path / "run")
    write_scene(tmp_path / "run", "leg", 0)
    page = make_report(tmp_path / "run").html
    assert "<title>Robotic ultrasound (RUS) · phantom leg, seed 0 · 2026-01-01</title>" in page
    sec = _section(page, "clinician-rus")
    assert page.index('<section id="clinician-rus"') < page.index('<section id="overview"')
    assert ('data-verdict="not-ready">Probe plan not ready: 1 of 5 probe poses cannot be '
            "reached (joint limit); the probe path covers the vessels at only 87.5 % of its "
            "poses (phantom ground truth; 90 % needed)</p>") in sec
    assert "stitched; no registration to check" in _text(sec)


def _edit_json(p: Path, kind: str, fn) -> None:
    doc = json.loads(p.read_text())
    doc.pop("schema")
    fn(doc)
    write_json(p, kind, 1, doc)


def _all_reachable(doc: dict) -> None:
    for q in doc["poses"]:
        q["reachable"], q["reason"] = True, "ok"
    doc["summary"]["reachable"] = 5
    doc["evaluation"]["vessel_coverage"] = 0.95


def test_rus_probe_plan_ready_and_the_checks_that_stop_it(tmp_path):
    from surfcli.report.html import make_report

    root = tmp_path / "run"
    build_rus_run(root)
    _edit_json(root / "usplan" / "trajectory.json", "usplan", _all_reachable)
    sec = _section(make_report(root).html, "clinician-rus")
    assert 'data-verdict="ready">Probe plan ready</p>' in sec
    assert "95.0 %" in _text(sec) and "left side, 5 poses, 10.0 cm, 10 s at 5.0 N" in _text(sec)
    # a registration that failed its validity checks
    write_json(root / "register" / "sweep" / "transforms.json", "transforms", 1, {
        "status": "failed", "reason": "no pair is ok",
        "edges": [{"source": 1, "target": 0, "status": "failed",
                   "reasons": ["agreement", "noise"]}]})
    sec = _text(_section(make_report(root).html, "clinician-rus"))
    assert "Probe plan not ready: the registration of sweep is not valid (failed checks: " \
           "agreement, noise)" in sec
    (root / "register" / "sweep" / "transforms.json").unlink()
    # no subject in the localisation view, and a usplan that failed afterwards
    _edit_json(root / "localize" / "localize.json", "localize",
               lambda d: d.update(subject_label=None))
    _records(RunDir(root), [{"command": "usplan", "exit_status": 1,
                             "error": "the legs cannot be separated"}])
    sec = _text(_section(make_report(root).html, "clinician-rus"))
    assert "usplan failed (exit 1): the legs cannot be separated" in sec
    assert "no subject was found in the localisation view" in sec
    # no plan at all
    (root / "usplan" / "trajectory.json").unlink()
    sec = _text(_section(make_report(root).html, "clinician-rus"))
    assert "no probe plan has been made (run surfcli usplan RUN)" in sec


def test_in_loop_best_and_final_sweep_score_are_explained(tmp_path):
    from surfcli.report.html import make_report

    build_rus_run(tmp_path / "run")
    page = make_report(tmp_path / "run").html
    opt = _text(_section(page, "optimize"))
    assert "0.5200 (epoch 1, agent 1), the highest of 6 noisy sweeps" in opt
    assert "winner's curse (docs/optimize.md)" in opt
    assert "the final sweep of the chosen trajectory scored 0.4977 (score/sweep.json" in opt
    score = _text(_section(page, "score"))
    assert "score/sweep.json scored one fresh sweep of optimize's chosen trajectory" in score
    assert "in-loop best, 0.5200, is the highest of 6 noisy sweeps" in score
    summary = _text(_section(page, "overview"))
    assert "optimize: in-loop best score (highest of 6 noisy sweeps)" in summary
    assert "score (sweep): one fresh sweep of optimize's chosen trajectory" in summary
    # a score of another capture is not called the final sweep
    _edit_json(tmp_path / "run" / "score" / "sweep.json", "score",
               lambda d: d.update(input="captures/top"))
    page = make_report(tmp_path / "run").html
    assert "chosen trajectory has not been swept again" in _text(_section(page, "optimize"))
    assert "fresh sweep" not in _text(_section(page, "score"))


def test_an_optimiser_study_has_no_clinician_part(tmp_path):
    from surfcli.report.html import make_report

    build_rus_run(tmp_path / "run")
    RunDir(tmp_path / "run").set_job("study-optimize")  # a batch row's job
    rep = make_report(tmp_path / "run")
    assert not any(s.startswith("clinician") for s in rep.sections)
    assert "<title>Optimiser study (RUS sweep heights) · subject not recorded" in rep.html
    assert 'id="research"' not in rep.html


def test_title_names_an_imported_subject(tmp_path):
    from surfcli.report.clinician import page_title

    m = {"job": None, "created": "2026-03-04T05:06:07+00:00",
         "commands": [{"command": "import", "start": "2026-03-05T08:00:00+00:00",
                       "results": {"source": "/data/visit1/scan.bag", "format": "rosbag"}}]}
    assert page_title(m, tmp_path) == "Scan · imported scan.bag (rosbag) · 2026-03-05"


def test_measured_import_without_nbv_takes_completeness_from_measure_json(tmp_path):
    from surfcli.report.html import make_report

    root = tmp_path / "m"
    _records(RunDir(root), [{"command": "import", "results": {"source": "/x/visit.bag",
                                                              "format": "rosbag"}},
                            {"command": "measure"}])
    write_measure(root, input="captures/visit/cloud.obj")
    page = make_report(root).html
    assert "<title>Wound recording · imported visit.bag (rosbag) · 2026-01-01</title>" in page
    sec = _text(_section(page, "clinician-wound"))
    assert "Scan complete" in sec and "not made by surfcli nbv" in sec
    assert "No cloud to draw" in sec  # the rim alone (the input is not a cloud file here)
    write_measure(root, complete=False, missing=["the rim is closed by interpolation over "
                                                 "8 mm not seen"])
    sec = _text(_section(make_report(root).html, "clinician-wound"))
    assert "Scan incomplete: the rim is closed by interpolation over 8 mm not seen" in sec
    # neither a recording nor a measurement: incomplete, and says so
    (root / "measure" / "measure.json").unlink()
    (root / "nbv").mkdir()
    sec = _text(_section(make_report(root).html, "clinician-wound"))
    assert "Scan incomplete: the wound was not recorded (no nbv/summary.json)" in sec


def test_unreadable_nbv_summary_makes_the_scan_incomplete_not_complete(tmp_path):
    from surfcli.report.html import make_report

    build_wound_run(tmp_path / "w")
    (tmp_path / "w" / "nbv" / "summary.json").write_text('{"schema": "surfcli/nbv-summary@1"')
    rep = make_report(tmp_path / "w")
    sec = _text(_section(rep.html, "clinician-wound"))
    assert sec.startswith("Scan incomplete: nbv/summary.json could not be read (") and \
        "not valid JSON" in sec
    assert any("Wound recording section skipped" in w for w in rep.warnings)


def test_tissue_shares_of_the_classified_part_and_notes(tmp_path):
    from surfcli.report.html import make_report

    build_wound_run(tmp_path / "w")
    write_measure(tmp_path / "w", notes=["length and width in the rim's own plane"],
                  tissue={"red": 0.5, "yellow": 0.5, "black": 0.0, "classified_share": 0.8,
                          "thresholds": "CIELAB"})
    sec = _text(_section(make_report(tmp_path / "w").html, "clinician-wound"))
    assert "red (granulation) 50 % of the classified bed area" in sec
    assert "classified 80 % of the bed area has a colour class" in sec
    assert "length and width in the rim's own plane" in sec


def test_a_missing_sentence_beside_complete_true_still_makes_it_incomplete(tmp_path):
    from surfcli.report.html import make_report

    build_wound_run(tmp_path / "w")
    write_measure(tmp_path / "w", complete=True, missing=["the undermining was not seen"])
    sec = _section(make_report(tmp_path / "w").html, "clinician-wound")
    assert _text(sec).startswith("Scan incomplete: the undermining was not seen")
    # measures seen less than 95 % are marked; fully seen ones are not
    assert re.search(r'<tr data-measure="undermining_extent">.*?clin-seen partly">40 %', sec,
                     re.S)
    assert re.search(r'<tr data-measure="perimeter">.*?clin-seen">100 %', sec, re.S)
