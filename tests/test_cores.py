"""``SURFCLI_THREADS``: the cap on surfcli's own parallel loops and Embree casts, which a
batch worker sets to ``--threads-per-worker`` (surfcli/cores.py, jobs/threads.py)."""

from __future__ import annotations

import numpy as np
import pytest

from surfcli import cores
from surfcli.geometry.curvature_jit import covariances
from surfcli.jobs.threads import THREAD_VARS, thread_env
from surfcli.rig.sim.raycast import SceneRaycaster
from surfcli.rig.sim.scene import Scene
from tests.test_sensors import plane_mesh


@pytest.mark.parametrize("raw, cap", [(None, None), ("", None), ("1", 1), ("3", 3),
                                      ("0", None), ("-2", None), ("two", None)])
def test_the_cap_is_a_positive_integer_or_none(monkeypatch, raw, cap):
    if raw is None:
        monkeypatch.delenv(cores.ENV, raising=False)
    else:
        monkeypatch.setenv(cores.ENV, raw)
    assert cores.cap() == cap
    assert cores.threads(2) == (2 if cap is None else min(2, cap))
    assert cores.embree_threads() == (0 if cap is None else cap)
    assert cores.scipy_workers() == (-1 if cap is None else cap)


def test_capped_kdtree_queries_start_no_threads(monkeypatch):
    """scipy runs a ``cKDTree`` query with ``workers`` > 1 on Python threads; under a cap of
    one (a batch worker) the queries surfcli makes start none, with the same answer."""
    import threading

    from surfcli.registration.validity import own_residual

    rng = np.random.default_rng(2)
    p = np.column_stack([rng.random((20000, 2)), np.zeros(20000)])
    n = np.tile([0.0, 0.0, 1.0], (len(p), 1))
    started = []
    start = threading.Thread.start
    monkeypatch.setattr(threading.Thread, "start",
                        lambda self: (started.append(self), start(self))[1])
    monkeypatch.setenv(cores.ENV, "1")
    capped = own_residual(p, n)
    assert started == []
    monkeypatch.delenv(cores.ENV)
    free = own_residual(p, n)
    if (__import__("os").cpu_count() or 1) > 1:
        assert len(started) > 0
    assert capped == free == 0.0


def test_embree_casts_take_the_cap_unless_told(monkeypatch):
    scene = Scene("plane", [plane_mesh()])
    monkeypatch.delenv(cores.ENV, raising=False)
    assert SceneRaycaster(scene).nthreads == 0
    monkeypatch.setenv(cores.ENV, "1")
    assert SceneRaycaster(scene).nthreads == 1
    assert SceneRaycaster(scene, nthreads=2).nthreads == 2


def test_capped_covariances_are_the_two_thread_result(monkeypatch):
    rng = np.random.default_rng(3)
    p = rng.normal(size=(500, 3))
    nb = rng.integers(0, 500, size=(500, 8))
    two = covariances(p, nb, threads=2)
    monkeypatch.setenv(cores.ENV, "1")
    assert np.array_equal(covariances(p, nb), two)


def test_a_worker_caps_its_own_loops_and_one_process_does_not():
    env = thread_env(1)
    assert env[cores.ENV] == "1" and all(env[v] == "1" for v in THREAD_VARS)
    assert cores.ENV not in thread_env(1, own_loops=False)


def test_the_worker_plugin_sets_the_cap(monkeypatch):
    pytest.importorskip("distributed")
    from surfcli.jobs.threadcap import ThreadCap

    monkeypatch.delenv(cores.ENV, raising=False)
    for v in THREAD_VARS:
        monkeypatch.delenv(v, raising=False)
    import open3d as o3d

    before = o3d.utility.get_max_threads()
    plugin = ThreadCap(1)
    plugin.setup()
    try:
        assert cores.cap() == 1
        assert o3d.utility.get_max_threads() == 1     # oneTBB, which no variable reaches
    finally:
        plugin.teardown()
    assert o3d.utility.get_max_threads() == before


def test_open3d_runs_on_one_thread_inside_and_its_limit_comes_back():
    import open3d as o3d

    o3d.utility.set_max_threads(2)
    try:
        with cores.open3d_one_thread():
            assert o3d.utility.get_max_threads() == 1
        assert o3d.utility.get_max_threads() == 2
        with pytest.raises(ValueError):
            with cores.open3d_one_thread():
                raise ValueError("inside")
        assert o3d.utility.get_max_threads() == 2
    finally:
        o3d.utility.set_max_threads(0)
