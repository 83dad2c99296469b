"""``localize``: colour-based region growing on the real PCL captures against PCL 1.13.

On the two real captures of ``../shared/data/pcl`` after the 5 mm voxel grid (32,921 and
66,280 points) we time the kNN search (PCL's ``findPointNeighbours`` is part of
``extract``) plus the region growing, and compare the partition with the literal
transcription of PCL's loops (``surfcli.rus.region_growing_reference``) by the adjusted
Rand index on the full clouds. PCL's own times in ``../shared/data/pcl/README.md`` (2.94 s
and 1.02 s, measured elsewhere on another day) are quoted as context only: the comparison
with PCL, both sides run in the same benchmark and interleaved, is
``bench/bench_pcl_side_by_side.py``.
"""

from __future__ import annotations

import os
import statistics
import time
from pathlib import Path

import numpy as np

PCL_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "pcl"
CASES = [("table_scene_mug_stereo_textured.pcd", 32921, 100, 2.94),
         ("milk_cartoon_all_small_clorox.pcd", 66280, 25, 1.02)]
PARAMS = dict(distance_threshold_m=0.05, point_color_threshold=10.0,
              region_color_threshold=10.0, min_cluster_size=50)


def _median_s(fn, repeats: int = 5) -> tuple[float, object]:
    ts, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), out


def run() -> list[dict]:
    from surfcli.geometry.voxel_grid import voxel_downsample
    from surfcli.runs.clouds import read_cloud
    from surfcli.rus.localize import localize_cloud
    from surfcli.rus.region_growing import knn_graph, region_growing_rgb
    from surfcli.rus.region_growing_reference import (adjusted_rand_index,
                                                      region_growing_rgb_reference)

    rows: list[dict] = []
    if not all((PCL_DIR / c[0]).is_file() for c in CASES):
        return [{"name": "region growing on the real PCL captures", "value": "skipped",
                 "unit": "", "target": "", "note": f"{PCL_DIR} not present"}]
    load = os.getloadavg()[0]
    for name, n_expected, pcl_clusters, pcl_s in CASES:
        cloud = read_cloud(PCL_DIR / name)
        v = voxel_downsample(cloud.points, cloud.colors, 0.005)
        short = name.split("_")[0] + "_" + name.split("_")[1]

        def work():
            knn = knn_graph(v.points, 100, exact_cuts=(30,))  # FLANN's sets at 30 and 100
            return region_growing_rgb(v.points, v.colors, knn=knn, **PARAMS)

        secs, res = _median_s(work)
        t_knn, knn = _median_s(lambda: knn_graph(v.points, 100, exact_cuts=(30,)), 3)
        t_rg, _ = _median_s(lambda: region_growing_rgb(v.points, v.colors, knn=knn, **PARAMS),
                            3)
        rows.append({"name": f"{short}: points after the 5 mm voxel grid", "value":
                     len(v.points), "unit": "points", "target": f"{n_expected} (PCL)",
                     "note": "PCL VoxelGrid semantics (float32 binning, x-fastest order)"})
        rows.append({"name": f"{short}: region growing time (kNN + growing + merging)",
                     "value": secs, "unit": "s", "target": "",
                     "note": f"median of 5; kNN {t_knn:.3f} s + growing {t_rg:.3f} s; load "
                             f"average {load:.1f} on {os.cpu_count()} cores; context only: "
                             f"PCL's README quotes {pcl_s} s from another run (the measured "
                             "comparison is the pcl_side_by_side section)"})
        rows.append({"name": f"{short}: clusters", "value": int(res.n_clusters), "unit": "",
                     "target": f"{pcl_clusters} (PCL)",
                     "note": f"{res.n_segments} segments after growing, {res.n_regions} "
                             "regions after colour merging"})
        t0 = time.perf_counter()
        ref = region_growing_rgb_reference(v.points, v.colors, knn=knn, **PARAMS)
        t_ref = time.perf_counter() - t0
        ari = adjusted_rand_index(res.labels, ref)
        rows.append({"name": f"{short}: agreement with the literal PCL transcription",
                     "value": ari, "unit": "ARI", "target": "1.0",
                     "note": f"full cloud; identical labels: {bool(np.array_equal(res.labels, ref))}"
                             f"; the pure-Python reference takes {t_ref:.1f} s"})
        t_loc, loc = _median_s(lambda: localize_cloud(cloud), 3)
        rows.append({"name": f"{short}: whole localize_cloud ({len(cloud):,} input points)",
                     "value": t_loc, "unit": "s", "target": "",
                     "note": "median of 3; " + ", ".join(f"{k} {v:.2f}" for k, v in
                                                       loc.timings.items())})
    return rows


if __name__ == "__main__":
    for r in run():
        print(r)
