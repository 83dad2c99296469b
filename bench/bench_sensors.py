"""Render time of the simulated depth sensors (``surfcli/rig/sim/sensors.py``).

``run()`` returns one row per measurement for ``bench/run.py``. The scene is a 4 m table
plane and a leg-sized cylinder (r = 7 cm, 60 cm long, ~40k triangles, vertex colours, so
the barycentric colour path is timed) lying on it; the camera looks down from the sensor's
typical working distance. A second d435i case is the leg phantom (``make_phantom("leg", 0)``,
100k triangles) seen from 0.55 m, the sample data's ``leg_top`` frame. Times are wall-clock
medians; the note adds the process CPU time per frame, which is the better figure when other
work shares the machine.

The one-thread d435i rows also time, interleaved in the same process, the same sensor with
its first hits cast by Open3D's Embree BVH (``SceneRaycaster.primary = "embree"``, the
reference the issue names; the default projects the triangles, ``surfcli/rig/sim/raster.py``)
and with Embree and its numpy steps (``use_kernels=False``: the implementation before the
compiled loops of ``surfcli/rig/sim/kernels.py``), and report the ratios; a row each times
the first-hit cast alone, both ways. Run ``OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python
bench/bench_sensors.py`` for the rows alone.
"""

from __future__ import annotations

import time

import numpy as np


def _scene():
    from surfcli.rig.sim.scene import Scene, SceneMesh

    h = 2.0
    table = SceneMesh("table", "table", np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0],
                                                  [-h, h, 0.0]]),
                      np.array([[0, 1, 2], [0, 2, 3]]), np.tile([0.55, 0.57, 0.6], (4, 1)))
    na, nl, r, length = 200, 100, 0.07, 0.6
    a = np.linspace(0, 2 * np.pi, na, endpoint=False)
    x = np.linspace(-length / 2, length / 2, nl)
    A, X = np.meshgrid(a, x)
    V = np.column_stack((X.ravel(), r * np.cos(A).ravel(), r + r * np.sin(A).ravel()))
    i = (np.arange(nl - 1)[:, None] * na + np.arange(na)[None, :]).ravel()
    j = (np.arange(nl - 1)[:, None] * na + (np.arange(na)[None, :] + 1) % na).ravel()
    T = np.concatenate([np.column_stack((i, j, i + na)), np.column_stack((j, j + na, i + na))])
    C = np.column_stack((0.8 + 0.1 * np.sin(3 * A).ravel(), np.full(V.shape[0], 0.6),
                         np.full(V.shape[0], 0.5)))
    leg = SceneMesh("leg", "subject", V, T, C)
    return Scene("bench", [table, leg])


def _time(sensor, raycaster, pose, n: int) -> tuple[float, float]:
    rng = np.random.default_rng(0)
    sensor.render(raycaster, pose, rng)  # warm-up: tables, caches, compiled loops
    wall, cpu = [], []
    for _ in range(n):
        t0, c0 = time.perf_counter(), time.process_time()
        sensor.render(raycaster, pose, rng)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return float(np.median(wall)) * 1e3, float(np.median(cpu)) * 1e3


#: The configurations timed side by side: (label, SceneRaycaster.primary, use_kernels).
#: "fast" is the default; "embree" casts the first hits through Open3D's Embree BVH, as the
#: issue names it; "numpy" is also the implementation before the compiled loops.
CONFIGS = (("fast", "raster", True), ("embree", "embree", True), ("numpy", "embree", False))


def _time_configs(name: str, scene, z: float, n: int) -> dict[str, tuple[float, float]]:
    """Median wall and CPU ms per frame, one thread, of the sensor in each of ``CONFIGS``,
    frames interleaved so that all see the same machine load."""
    from surfcli.geometry.transforms import pose_from_xyz_rpy
    from surfcli.rig.sim.raycast import SceneRaycaster
    from surfcli.rig.sim.sensors import get_sensor

    pose = pose_from_xyz_rpy([0.0, 0.0, z])
    runs = {}
    for label, primary, kernels in CONFIGS:
        rc = SceneRaycaster(scene, nthreads=1)
        rc.use_kernels = kernels
        rc.primary = primary
        s = get_sensor(name)
        s.use_kernels = kernels
        rng = np.random.default_rng(0)
        s.render(rc, pose, rng)  # warm-up
        runs[label] = (s, rc, rng, [], [])
    for _ in range(n):
        for s, rc, rng, wall, cpu in runs.values():
            t0, c0 = time.perf_counter(), time.process_time()
            s.render(rc, pose, rng)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    return {k: (float(np.median(v[3])) * 1e3, float(np.median(v[4])) * 1e3)
            for k, v in runs.items()}


def _time_first_hits(scene, z: float, n: int) -> dict[str, tuple[float, float]]:
    """The first-hit cast alone (``SceneRaycaster._raw_cast``) of one d435i frame, projected
    triangles against Open3D's ``cast_rays``, one thread, interleaved."""
    from surfcli.geometry.transforms import pose_from_xyz_rpy
    from surfcli.rig.sim.raycast import SceneRaycaster
    from surfcli.rig.sim.sensors import get_sensor

    T = pose_from_xyz_rpy([0.0, 0.0, z])
    s = get_sensor("d435i")
    rays = s._rays(T)
    pin = (s.K, np.linalg.inv(T), s.width, s.height)
    rc = SceneRaycaster(scene, nthreads=1)
    out = {}
    for label in ("raster", "embree"):
        rc.primary = label
        rc._raw_cast(rays, pin)
        out[label] = ([], [])
    for _ in range(n):
        for label, (wall, cpu) in out.items():
            rc.primary = label
            t0, c0 = time.perf_counter(), time.process_time()
            rc._raw_cast(rays, pin)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    return {k: (float(np.median(w)) * 1e3, float(np.median(c)) * 1e3)
            for k, (w, c) in out.items()}


def run() -> list[dict]:
    from surfcli.geometry.transforms import pose_from_xyz_rpy
    from surfcli.rig.sim import kernels
    from surfcli.rig.sim.phantoms import make_phantom
    from surfcli.rig.sim.raycast import SceneRaycaster
    from surfcli.rig.sim.sensors import get_sensor

    scene = _scene()
    rows = []
    note_k = "" if kernels.HAVE_NUMBA else " (numba missing: numpy steps)"
    for label, sc, z, what in (
            ("d435i 848x480 frame render (1 thread)", scene, 0.5,
             "a table and a 40k-triangle cylinder"),
            ("d435i 848x480 frame render, leg phantom (1 thread)", make_phantom("leg", 0), 0.55,
             "the leg phantom (seed 0, 100k triangles)")):
        t = _time_configs("d435i", sc, z, 20)
        (wall, cpu), (ewall, ecpu), (rwall, rcpu) = t["fast"], t["embree"], t["numpy"]
        rows.append({"name": label, "value": round(wall, 1), "unit": "ms", "target": "< 50 ms",
                     "reference": round(ewall, 1), "ratio": round(ewall / wall, 2),
                     "note": f"median of 20{note_k}; CPU {cpu:.1f} ms/frame; interleaved with "
                             f"the first hits cast by Open3D's Embree {ewall:.1f} ms "
                             f"(CPU {ecpu:.1f}, {ewall / wall:.2f}x) and with Embree and the "
                             f"numpy steps {rwall:.1f} ms (CPU {rcpu:.1f}, {rwall / wall:.2f}x); "
                             f"camera {z} m above {what}"})
        h = _time_first_hits(sc, z, 20)
        (rw, rcp), (ew, ecp) = h["raster"], h["embree"]
        rows.append({"name": label.replace("frame render", "first hits only"),
                     "value": round(rw, 1), "unit": "ms", "target": "",
                     "reference": round(ew, 1), "ratio": round(ew / rw, 2),
                     "note": f"median of 20; projected triangles (surfcli/rig/sim/raster.py) "
                             f"CPU {rcp:.1f} ms vs Open3D cast_rays {ew:.1f} ms (CPU "
                             f"{ecp:.1f}), {ew / rw:.2f}x, interleaved"})
    cases = [("d435i 848x480 frame render (default threads)", "d435i", {}, 0, 0.5, 20,
              "< 50 ms"),
             ("phoxi-m 1032x772 frame render (1 thread)", "phoxi-m", {}, 1, 0.65, 10, ""),
             ("phoxi-m 1032x772 frame render (default threads)", "phoxi-m", {}, 0, 0.65, 10,
              ""),
             ("phoxi-m 2064x1544 frame render (default threads)", "phoxi-m",
              {"resolution": "2064x1544"}, 0, 0.65, 5, "")]
    for label, name, kw, nthreads, z, n, target in cases:
        rc = SceneRaycaster(scene, nthreads=nthreads)
        s = get_sensor(name, **kw)
        wall, cpu = _time(s, rc, pose_from_xyz_rpy([0.0, 0.0, z]), n)
        rows.append({"name": label, "value": round(wall, 1), "unit": "ms", "target": target,
                     "note": f"median of {n}; CPU {cpu:.1f} ms/frame; camera {z} m above "
                             f"a table and a 40k-triangle cylinder"})
    # What the exact shadow test would cost: every pixel's segment cast to the right imager.
    rc = SceneRaycaster(scene, nthreads=1)
    s = get_sensor("d435i", shadow_mode="raycast")
    wall, cpu = _time(s, rc, pose_from_xyz_rpy([0.0, 0.0, 0.5]), 10)
    rows.append({"name": "d435i 848x480 frame render, exact ray-cast shadows (1 thread)",
                 "value": round(wall, 1), "unit": "ms", "target": "",
                 "note": f"median of 10; CPU {cpu:.1f} ms/frame; the default image-space "
                         "shadows give the same frame"})
    return rows


if __name__ == "__main__":
    for row in run():
        print(f"{row['name']:62s} {row['value']:8.1f} {row['unit']}  {row['target']:8s} "
              f"{row['note']}")
