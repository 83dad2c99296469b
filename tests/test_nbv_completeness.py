"""The NBV loop's completeness agrees with ``surfcli measure``'s: one bed seen share
(``measure.wound.WoundBed``) and one threshold (``UnseenConfig.min_bed_seen``), views aimed
at the unseen bed before the loop stops, and ``incomplete: ...`` when none is left."""

from __future__ import annotations

import json

import numpy as np
import pytest

from surfcli.measure.wound import MeasureConfig, measure_wound, wound_bed
from surfcli.nbv.unknown_space import UnseenConfig

from test_measure import cap_cloud


def test_one_threshold_for_nbv_and_measure():
    assert MeasureConfig().min_seen_bed == UnseenConfig().min_bed_seen == 0.98


def test_bed_seen_share_of_a_cap_with_an_unrecorded_patch_and_its_targets():
    """A disc of radius 6 mm inside the bed (centre 6 mm from the wound's, 20 mm radius)
    was not recorded: the unseen share is the disc's plan area over the rim's, less the
    plan view's fill of 1.5 point spacings at its edge; ``measure_wound`` reports the same
    share and line; the targets lie in the disc, on the cap, with the skin normal."""
    pts, col, _ = cap_cloud(step=0.001)
    c = np.array([0.006, 0.0])
    hole = np.hypot(pts[:, 0] - c[0], pts[:, 1] - c[1]) < 0.006
    pts, col = pts[~hole], col[~hole]
    b = wound_bed(pts, col)
    unseen = 1.0 - b.seen_share
    assert (4.5e-3 / 0.02) ** 2 <= unseen <= (6e-3 / 0.02) ** 2, unseen
    assert b.rim_seen_share == 1.0
    miss = b.missing(0.98)
    assert len(miss) == 1 and miss[0].startswith(f"{100 * unseen:.1f} % of the wound bed")
    m = measure_wound(pts, col)
    assert m.measures["max_depth"]["seen_fraction"] == pytest.approx(b.seen_share, abs=1e-12)
    assert not m.complete and m.missing[0] == miss[0]
    assert b.missing(1.0 - unseen - 1e-6) == []
    xyz, nrm = b.unseen_targets(1e-3)
    assert len(xyz) >= 20
    assert np.all(np.hypot(xyz[:, 0] - c[0], xyz[:, 1] - c[1]) < 0.006)
    # the height of the nearest recorded top: on the cap (8 mm deep), no deeper
    assert np.all((xyz[:, 2] <= 0.0) & (xyz[:, 2] >= -0.0081))
    assert np.allclose(nrm, [0.0, 0.0, 1.0], atol=1e-6)
    # a fully recorded cap: nothing missing, no target
    pts, col, _ = cap_cloud(step=0.001)
    b = wound_bed(pts, col)
    assert b.seen_share == 1.0 and b.missing(0.98) == [] and len(b.unseen_targets()[0]) == 0


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    from surfcli.rig.sim.phantoms import make_phantom
    from surfcli.rig.sim.scene import save_scene

    d = tmp_path_factory.mktemp("bedstop")
    return {"venous": save_scene(make_phantom("wound-venous", seed=0), d / "wv"),
            "pressure": save_scene(make_phantom("wound-pressure", seed=0), d / "pu"),
            "small": save_scene(make_phantom("wound-pressure", seed=0, wound_size=0.08),
                                d / "pu-small")}


def _nbv_then_measure(cli, run, scene, max_views):
    r = cli("nbv", run, "--scene", scene, "--max-views", str(max_views), "--json")
    assert r.code == 0, r
    s = json.loads(r.out)
    r = cli("measure", run, "--json")
    assert r.code == 0, r
    return s, json.loads(r.out)


def _agree(s, m):
    """NBV's completeness is measure's: the same verdict, seen share and missing lines."""
    assert (s["completeness"] == "complete") == m["complete"], (s["completeness"], m)
    assert s["bed"]["seen_share"] == pytest.approx(m["measures"]["max_depth"]["seen_fraction"],
                                                   abs=1e-4)
    assert s["bed"]["missing"] == m["missing"]


def test_nbv_and_measure_agree_complete_and_incomplete(cli, scenes, tmp_path):
    """The venous ulcer recorded to the loop's own stop: complete for both. The pressure
    ulcer with one view (its walls seen from above only): NBV's stop is measure's missing
    line, for both incomplete."""
    s, m = _nbv_then_measure(cli, tmp_path / "wv", scenes["venous"], 4)
    assert s["completeness"] == "complete" and m["complete"], (s, m["missing"])
    _agree(s, m)
    s, m = _nbv_then_measure(cli, tmp_path / "pu1", scenes["pressure"], 1)
    assert s["views"] == 1 and not m["complete"]
    assert s["completeness"].startswith("incomplete: ") and "of the wound bed" in \
        s["completeness"]
    assert s["stop_reason"].startswith(s["completeness"]) and "max views" in s["stop_reason"]
    assert s["bed"]["loop_stop"] == "max views" and s["bed"]["views_planned"] == 0
    _agree(s, m)


def test_nbv_plans_a_view_at_the_unseen_bed(cli, scenes, tmp_path):
    """The smaller pressure ulcer (seed 0, the bench's --compare pair): Filko's hypotheses
    run out after 3 views with 5 % of the bed unseen; the loop takes a fourth view aimed at
    it, after which both say complete. With those views off, the stop is incomplete and
    measure agrees."""
    s, m = _nbv_then_measure(cli, tmp_path / "small", scenes["small"], 4)
    assert s["bed"]["views_planned"] >= 1, s["bed"]
    why = [c["why_next"] for c in s["cycles"]]
    assert any(w.startswith("unseen bed") for w in why), why
    assert s["completeness"] == "complete" and m["complete"], (s["bed"], m["missing"])
    _agree(s, m)


def test_bed_views_off_reports_the_unseen_bed(scenes):
    from surfcli.measure.bedcheck import bed_check
    from surfcli.nbv.loop import NbvConfig, run_nbv
    from surfcli.nbv.rigs import wound_rig_file
    from surfcli.rig.capture import CaptureConfig
    from surfcli.rig.registry import build_sim
    from surfcli.rig.sim.scene import load_scene

    sc = load_scene(scenes["small"])
    rig, scale = build_sim(CaptureConfig(sensor="phoxi-m", robot="ur5e", seed=0), scene=sc,
                           rig_file=wound_rig_file("ur5e", "phoxi-m",
                                                   scenes["small"].parent / "rig"))
    cfg = NbvConfig(max_views=4)
    cfg.unseen.bed_views = False
    res = run_nbv(rig, cfg, depth_scale=scale, bed_check=bed_check)
    assert res.views == 3 and res.bed["views_planned"] == 0
    assert res.bed["seen_share"] < 0.98
    assert res.completeness.startswith("incomplete: ")
    assert res.stop_reason.startswith(res.completeness)
