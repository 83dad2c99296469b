"""Registration known-answer suite (surfcli/registration/validity_suite.py): 200+ cases of
random rigid motions up to 180 deg and 0.3 m, 30-70 % overlaps and exact copies, noise and
outliers, on PCL's real scans, simulated d435i frames of the phantoms and a cluttered table,
and symmetric shapes that must be refused. Counts false "ok" (ok with an error above 1 deg or
5 mm; target 0) per scan group and case kind, the exact-copy accuracy (target 0.05 deg,
0.5 mm), the share of cases marked ok per rotation x overlap bin, and the time of the full
209k-point mug pair, with the ICP and scoring of ``pairwise`` against Open3D's
``registration_icp`` / ``evaluate_registration`` in the same run.

``SURFCLI_SUITE_CASES`` (default 242: 11 rounds of 22) sets the number of cases,
``SURFCLI_SUITE_POINTS`` (default 12,000) the points each scan is thinned to and
``SURFCLI_SUITE_WORKERS`` (default 2) the processes that run them,
``SURFCLI_SUITE_PAIR_REPEATS`` (default 1) the repeats of the mug-pair timing; every case's row
is written to ``bench/out/registration_suite.jsonl`` as it finishes."""

from __future__ import annotations

import json
import os
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
PCL = HERE.parent.parent / "shared" / "data" / "pcl"


@contextmanager
def _open3d_icp():
    """``pairwise`` with Open3D's ICP and evaluation (each call builds its own tree): the
    reference the timing is compared with."""
    import open3d as o3d

    from surfcli.registration import pairwise

    reg = o3d.pipelines.registration

    def icp(source, target, distance, init, iterations, relative=1e-7, trees=None):
        return reg.registration_icp(
            source, target, distance, init, reg.TransformationEstimationPointToPlane(),
            reg.ICPConvergenceCriteria(relative_fitness=relative, relative_rmse=relative,
                                       max_iteration=iterations))

    def score(source, target, T, distance):
        f = reg.evaluate_registration(source.fine_subject, target.fine_subject, distance, T)
        b = reg.evaluate_registration(target.fine_subject, source.fine_subject, distance,
                                      np.linalg.inv(T))
        return float(f.fitness), float(b.fitness), float(f.inlier_rmse), int(len(
            f.correspondence_set))

    old = pairwise._icp, pairwise._score
    pairwise._icp, pairwise._score = icp, score
    try:
        yield
    finally:
        pairwise._icp, pairwise._score = old


def _pair_seconds(name: str = "table_scene_mug_stereo_textured.pcd", repeats: int = 2):
    """prepare, and align, of the full mug scan (NaNs dropped) against a copy moved 26 deg /
    41 mm (the motion of the report that started the validity rules); align with this
    module's ICP and with Open3D's, alternately, ``repeats`` times each (medians)."""
    from scipy.spatial.transform import Rotation

    from surfcli.geometry.transforms import make_pose
    from surfcli.registration.features import prepare
    from surfcli.registration.pairwise import align_pair
    from surfcli.registration.validity_suite import errors
    from surfcli.runs.clouds import Cloud, read_cloud

    c = read_cloud(PCL / name)
    T = make_pose(Rotation.from_rotvec(np.radians(26) * np.array([0.6, 0.64, 0.48])).as_matrix(),
                  [0.041, 0, 0])
    m = Cloud(c.points @ T[:3, :3].T + T[:3, 3], c.colors)
    t_prep, t_new, t_ref, out = [], [], [], {}
    for _ in range(repeats):
        t0 = time.perf_counter()
        a, b = prepare(m), prepare(c)
        t_prep.append(time.perf_counter() - t0)
        for key, ts in (("new", t_new), ("open3d", t_ref)):
            for pc in (a, b):  # no cache carried from one run to the next
                for k in ("_trees", "_medium", "_own_noise", "_polish_noise"):
                    pc.__dict__.pop(k, None)
            t0 = time.perf_counter()
            if key == "new":
                r = align_pair(a, b)
            else:
                with _open3d_icp():
                    r = align_pair(a, b)
            ts.append(time.perf_counter() - t0)
            out[key] = (r.ok, *errors(r.target_T_source, T, c.points))
    return (float(np.median(t_prep)), float(np.median(t_new)), float(np.median(t_ref)), out,
            len(c))


def run() -> list[dict]:
    from surfcli.registration.validity_suite import (category_table, load_scans, make_cases,
                                                     ok_table, run_suite)

    n = int(os.environ.get("SURFCLI_SUITE_CASES", "242"))
    rows = []
    npts = int(os.environ.get("SURFCLI_SUITE_POINTS", "12000"))
    workers = int(os.environ.get("SURFCLI_SUITE_WORKERS", "2"))
    scans = load_scans(PCL if PCL.is_dir() else None, max_points=npts)
    cases = make_cases(list(scans), n, seed=1)
    out_file = HERE / "out" / "registration_suite.jsonl"
    out_file.parent.mkdir(exist_ok=True)
    t0 = time.perf_counter()
    with open(out_file, "w") as fh:
        res = run_suite(scans, cases, workers=workers, on_case=lambda r: (fh.write(json.dumps(
            r.row(), default=float) + "\n"), fh.flush()))
    secs = time.perf_counter() - t0
    exact = [r for r in res if r.case.exact and r.case.angle_deg <= 30
             and r.case.group != "symmetric"]
    exact_ok = [r for r in exact if r.status == "ok"]
    sym = [r for r in res if r.case.group == "symmetric"]
    ok_all = [r for r in res if r.status == "ok"]
    rows += [
        {"name": "false ok (ok with error > 1 deg or > 5 mm)",
         "value": sum(r.false_ok for r in res), "unit": f"of {len(res)} cases", "target": "0",
         "note": f"{len(scans)} scans: {', '.join(scans)}"},
        {"name": "cases marked ok", "value": len(ok_all), "unit": f"of {len(res)}",
         "target": "-", "note": "wrong answers among the failed: "
                                f"{sum(r.wrong for r in res if r.status != 'ok')}"},
        {"name": "worst error of an ok case",
         "value": f"{max((r.rotation_error_deg for r in ok_all), default=float('nan')):.3f} / "
                  f"{1000 * max((r.displacement_error_m for r in ok_all), default=float('nan')):.3f}",
         "unit": "deg / mm", "target": "1 / 5", "note": "mean point displacement"},
        {"name": "symmetric shapes marked ok", "value": sum(r.status == "ok" for r in sym),
         "unit": f"of {len(sym)}", "target": "0 wrong",
         "note": f"of them wrong (false ok): {sum(r.false_ok for r in sym)}"},
        {"name": "exact copy <= 30 deg: worst rotation error (ok cases)",
         "value": max((r.rotation_error_deg for r in exact_ok), default=float("nan")),
         "unit": "deg", "target": "0.05",
         "note": f"{len(exact_ok)} of {len(exact)} ok (symmetric shapes excluded)"},
        {"name": "exact copy <= 30 deg: worst mean displacement (ok cases)",
         "value": 1000 * max((r.displacement_error_m for r in exact_ok), default=float("nan")),
         "unit": "mm", "target": "0.5", "note": ""},
        {"name": "seconds per case (median)", "value": float(np.median([r.seconds for r in res])),
         "unit": "s", "target": "-",
         "note": f"suite {secs:.0f} s in {workers} processes; scans of {npts:,} points"},
    ]
    for c in category_table(res):
        worst = ("-" if c["worst_ok_deg"] is None else
                 f"worst ok {c['worst_ok_deg']:.3f} deg / {c['worst_ok_mm']:.3f} mm")
        rows.append({"name": f"category {c['category']}: ok / cases",
                     "value": f"{c['ok']}/{c['cases']}", "unit": "cases",
                     "target": "0 false ok",
                     "note": f"false ok {c['false_ok']}; wrong among failed "
                             f"{c['wrong_failed']}; {worst}"})
    for row in ok_table([r for r in res if r.case.group != "symmetric"])[1:]:
        rows.append({"name": f"ok / cases, rotation {row[0]}", "value": " ".join(row[1:-1]),
                     "unit": "overlap 0.30-0.45, 0.45-0.65, 0.65-0.99, exact copy",
                     "target": "-", "note": f"all {row[-1]}"})
    # The timing last: the suite's rows are the ones that must not be lost to a time limit.
    if PCL.is_dir():
        load0 = os.getloadavg()[0]
        prep, new, ref, out, n_mug = _pair_seconds(repeats=int(os.environ.get(
            "SURFCLI_SUITE_PAIR_REPEATS", "1")))
        fmt = {k: f"{'ok' if v[0] else 'failed'} {v[1]:.4f} deg / {1000 * v[2]:.3f} mm"
               for k, v in out.items()}
        rows += [
            {"name": "mug scan vs moved copy: prepare both clouds", "value": prep, "unit": "s",
             "target": "-", "note": f"{n_mug:,} points each; load {load0:.0f} on 2 cores"},
            {"name": "mug scan vs moved copy: align_pair", "value": new, "unit": "s",
             "target": "a few s", "reference": ref, "ratio": ref / new,
             "note": f"Open3D's ICP and evaluation in the same pipeline {ref:.1f} s "
                     f"({ref / new:.1f}x); answers {fmt['new']} vs {fmt['open3d']}"}]
    return rows
