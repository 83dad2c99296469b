"""The sensor model's ablation switches (``rig.sim.sensors.ABLATIONS``): each turns one
height-dependent effect off, and no switch leaves the model as it is."""

from __future__ import annotations

import numpy as np
import pytest

from surfcli.errors import InputError
from surfcli.rig.sim.sensors import ABLATIONS, ablation_overrides, get_sensor


def _frame(sensor, z=0.15, seed=0):
    from surfcli.rig.sim.primitives import plane_scene
    from surfcli.rig.sim.raycast import SceneRaycaster

    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking down at the table plane
    T[2, 3] = z
    return sensor.render(SceneRaycaster(plane_scene()), T, np.random.default_rng(seed))


def test_no_switch_is_the_model_as_it_is():
    assert ablation_overrides([]) == {}
    a, b = _frame(get_sensor("d435i"), 0.3), _frame(get_sensor("d435i", **ablation_overrides(())), 0.3)
    assert np.array_equal(a.depth_m, b.depth_m)


def test_min_range_and_noise_switches_known_answers():
    # 0.15 m is inside the d435i's MinZ (0.177 m): no depth at all, unless the switch is off
    assert (_frame(get_sensor("d435i")).depth_m > 0).sum() == 0
    off = get_sensor("d435i", **ablation_overrides(["min_range"]))
    assert off.min_range == 0.0 and (_frame(off).depth_m > 0).mean() > 0.5
    # noise off: the plane 0.3 m below the camera is measured at exactly 0.3 m (float32)
    quiet = get_sensor("d435i", **ablation_overrides(["depth_noise", "flying_pixels"]))
    d = _frame(quiet, 0.3).depth_m
    assert np.allclose(d[d > 0], 0.3, atol=1e-6)
    noisy = _frame(get_sensor("d435i"), 0.3).depth_m
    assert np.std(noisy[noisy > 0] - 0.3) > 1e-4
    assert set(ablation_overrides(["all"])) >= set(ABLATIONS["occlusion"])


def test_unknown_switch_is_an_input_error():
    with pytest.raises(InputError, match="valid: min_range"):
        ablation_overrides(["projector"])
