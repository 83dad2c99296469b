"""Registration: stitching speed, TSDF vs voxel accuracy, pairwise and pose-graph speed, and
the known-answer errors of alignment with injected pose error (NBV views of the wound
phantoms with the phoxi-m, of the leg with the d435i; relative to the reference,
registration.evaluation)."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
from _timing import median_seconds


def _median_s(fn, repeats: int = 3) -> float:
    return median_seconds(fn, repeats)


def _distance(scene, points) -> np.ndarray:
    import open3d as o3d

    rs = o3d.t.geometry.RaycastingScene()
    for m in scene.meshes:
        rs.add_triangles(o3d.core.Tensor(m.vertices.astype(np.float32)),
                         o3d.core.Tensor(m.triangles.astype(np.uint32)))
    return rs.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def _nbv(kind: str, sensor: str, n: int = 4, tilt_deg: float = 20.0):
    """A phantom and NBV-like views of it (see tests/test_registration.py::_nbv_capture)."""
    from surfcli.registration.synthetic import nbv_poses, wound_view
    from surfcli.rig.sim.phantoms import make_phantom

    scene = make_phantom(kind, seed=0)
    if kind == "leg":
        c, nrm = scene.polylines["femoral_artery_left"][0], np.array([0.0, 0, 1])
    else:
        c, nrm = wound_view(scene)
    return scene, nbv_poses(c, nrm, 0.65 if sensor == "phoxi-m" else 0.35, tilt_deg, n), c


def _nbv_recordings(d: Path, kind: str, sensor: str, seed: int, tilt_deg: float):
    """The recordings of a 4-view NBV-like capture of ``kind`` (5 mm / 2 deg reported-pose
    error, written under ``d``), and the point its views aim at."""
    from surfcli.registration.align import capture_recordings
    from surfcli.registration.synthetic import write_capture

    sc, poses, centre = _nbv(kind, sensor, 4, tilt_deg)
    cap = write_capture(d / f"nbv-{kind}-{sensor}-{seed}-{tilt_deg:g}", sc, poses, sensor,
                        0.005, np.radians(2), seed=seed, first_exact=False)
    return capture_recordings(cap), centre


def _pair_300k(recs) -> list:
    """The first two recordings thinned to 300,000 points each (seeded): the pairwise speed
    row's pair."""
    from surfcli.registration.align import Recording

    rng = np.random.default_rng(0)
    return [Recording(r.name, r.cloud.select(rng.choice(len(r.cloud), 300_000, False)),
                      r.W_T_input, r.viewpoint, r.true_T_input) for r in recs[:2]]


def run() -> list[dict]:
    from surfcli.registration.align import (AlignConfig, align_recordings,
                                            capture_recordings)
    from surfcli.registration.composite import CompositeConfig, compose_capture
    from surfcli.registration.features import prepare
    from surfcli.registration.pairwise import align_pair
    from surfcli.registration.pose_graph import optimize
    from surfcli.registration.synthetic import cluttered_scene, ring_poses, write_capture
    from surfcli.rig.trajectory import sweep_poses

    rows = []
    scene = cluttered_scene()
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        # -- stitching a 400-frame d435i sweep ------------------------------------------
        sweep = write_capture(d / "sweep", scene, sweep_poses((-0.2, 0), (0.2, 0), 0.3,
                                                              0.4 / 399), "d435i", 0.005,
                              np.radians(2), seed=1)
        cfg = CompositeConfig(cluster=False)
        res = compose_capture(sweep, cfg)  # warm the page cache once
        secs = _median_s(lambda: compose_capture(sweep, cfg))
        rows.append({"name": "stitch 400-frame d435i 848x480 sweep (voxel 2 mm, stride 3)",
                     "value": 400 / secs, "unit": "frames/s", "target": ">= 30",
                     "note": f"median of 3; {res.samples:,} samples -> {len(res.cloud):,} "
                             "points"})
        # -- accuracy against ground truth: voxel vs TSDF (first 100 frames) -------------
        for pose in ("true", "reported"):
            for fusion in ("voxel", "tsdf"):
                c = CompositeConfig(cluster=False, fusion=fusion, pose=pose, frame_step=4)
                t0 = time.perf_counter()
                r = compose_capture(sweep, c)
                dt = time.perf_counter() - t0
                dist = _distance(scene, r.cloud.points)
                rows.append({"name": f"{fusion} fusion, {pose} poses: distance to ground truth",
                             "value": 1000 * float(np.median(dist)), "unit": "mm (median)",
                             "target": "",
                             "note": f"p90 {1000 * np.percentile(dist, 90):.2f} mm; "
                                     f"{len(r.cloud):,} points; 100 frames in {dt:.1f} s"})
        # -- known answers: pose error 5 mm / 2 deg per recording (the reference's too) ---
        from surfcli.registration.evaluation import relative_pose_errors

        cases = [("wound-venous", "phoxi-m", s, 20.0) for s in (3, 5, 7)] + \
            [("wound-pressure", "phoxi-m", s, 20.0) for s in (3, 5)] + \
            [("wound-venous", "phoxi-m", 3, 30.0), ("leg", "d435i", 3, 20.0),
             ("leg", "d435i", 5, 30.0), ("wound-venous", "d435i", 3, 20.0)]
        for kind, sensor, seed, tilt in cases:
            recs, centre = _nbv_recordings(d, kind, sensor, seed, tilt)
            res = align_recordings(recs, AlignConfig(), trusted_prior=True)
            e = relative_pose_errors(res.ref_T_input, [r.true_T_input for r in recs], 0,
                                     centre)
            target = (0.5, 0.1) if sensor == "phoxi-m" else (2.0, 0.5)
            ok = res.failed is None
            rows.append({"name": f"align 4 NBV views of {kind} ({sensor}, {tilt:g} deg tilt, "
                                 f"seed {seed}), 5 mm / 2 deg error: worst pose error",
                         "value": 1000 * e.translation_m.max() if ok else float("nan"),
                         "unit": "mm", "target": f"< {target[0]}",
                         "note": f"rotation {e.rotation_deg.max():.4f} deg (target < "
                                 f"{target[1]}); at the wound "
                                 f"{1000 * e.translation_at_point_m.max():.3f} mm; "
                                 f"{res.summary()['pairs_ok']}/{len(res.edges)} pairs ok; "
                                 f"{res.seconds:.1f} s"})
        # The cluttered scene seen from above: a degenerate case (docs/registration.md)
        cap = write_capture(d / "views-cluttered", scene, ring_poses((0, 0, 0.05), 0.15, 0.6, 4),
                            "phoxi-m", 0.005, np.radians(2), seed=3)
        recs = capture_recordings(cap)
        res = align_recordings(recs, AlignConfig(), trusted_prior=True)
        e = relative_pose_errors(res.ref_T_input, [r.true_T_input for r in recs], 0,
                                 np.array([0.0, 0, 0.05]))
        rows.append({"name": "align 4 phoxi-m ring views of the cluttered boxes (degenerate: "
                             "no box side seen), 5 mm / 2 deg: worst pose error",
                     "value": 1000 * e.translation_m.max(), "unit": "mm",
                     "target": "none (unobservable)",
                     "note": f"rotation {e.rotation_deg.max():.3f} deg; at the centre "
                             f"{1000 * e.translation_at_point_m.max():.2f} mm"})
        # -- pairwise speed: two 300k-point recordings -----------------------------------
        two = _pair_300k(capture_recordings(d / "nbv-wound-venous-phoxi-m-3-20"))
        prep_s = _median_s(lambda: [prepare(r.cloud, None, r.viewpoint) for r in two])
        p = [prepare(r.cloud, None, r.viewpoint) for r in two]
        pair_s = _median_s(lambda: align_pair(p[1], p[0], None, 0.02, True))
        rows.append({"name": "pairwise alignment of two 300k-point recordings (RANSAC + 2 ICP)",
                     "value": pair_s, "unit": "s", "target": "< 1",
                     "note": f"median of 3; preparing both (voxels, normals, FPFH) "
                             f"{prep_s:.2f} s more"})
        # -- pose graph over 10 recordings -----------------------------------------------
        sc, poses, _ = _nbv("wound-venous", "phoxi-m", 10, 20.0)
        cap10 = write_capture(d / "nbv10", sc, poses, "phoxi-m", 0.005, np.radians(2), seed=4,
                              first_exact=False)
        recs10 = capture_recordings(cap10)
        t0 = time.perf_counter()
        res10 = align_recordings(recs10, AlignConfig(), trusted_prior=True)
        full = time.perf_counter() - t0
        ok_edges = [e for e in res10.edges if e.ok]
        graph_s = _median_s(lambda: optimize(10, ok_edges)) if ok_edges else float("nan")
        rows.append({"name": "pose-graph optimisation over 10 recordings", "value": graph_s,
                     "unit": "s", "target": "< 5",
                     "note": f"{len(ok_edges)} edges; the whole alignment (preparing 10 "
                             f"recordings, {len(res10.edges)} pairs, graph) took {full:.1f} s; "
                             f"status {res10.summary()['status']}"})
    return rows
