"""The clinical region of a run's localize result, for the stages that sweep it (``optimize``,
``plan-placement``): read localize's output and subject cloud once, find the region
(``rus.sweep_extent.clinical_region``) and map it to the scene frame
(``rus.localize_frame``)."""

from __future__ import annotations

from typing import Any


def localize_output(run) -> dict[str, Any]:
    """The body of ``localize/localize.json`` (base frame); InputError when absent or not
    a base-frame result."""
    from surfcli.errors import InputError
    from surfcli.runs import layout
    from surfcli.runs.jsonio import read_json

    run.require()
    path = run.path(layout.LOCALIZE_JSON)
    if not path.exists():
        raise InputError(f"{run.root}: no localize output ({path} is missing)",
                         hint="run 'surfcli localize RUN_DIR' first")
    loc = read_json(path, "localize", 1)
    if loc.get("frame") != "base":
        raise InputError(f"{path}: frame {loc.get('frame')!r}; a sweep needs a localize run "
                         "on a capture (base frame)")
    return loc


def run_region(run, loc: dict[str, Any], base_T_scene, config):
    """(ClinicalRegion in localize's frame, (start, end) in the scene frame), or
    ``(None, None)`` when localize wrote no subject cloud or the legs cannot be told apart
    (then only the whole-subject sweep is possible)."""
    from surfcli import console
    from surfcli.errors import NoAnswerError
    from surfcli.runs import layout
    from surfcli.runs.clouds import read_cloud
    from surfcli.rus.localize_frame import ends_in_scene
    from surfcli.rus.sweep_extent import clinical_region

    path = run.path(layout.LOCALIZE_SUBJECT)
    if not path.exists():
        return None, None
    pts = read_cloud(path, min_points=10).points
    try:
        region = clinical_region(pts, loc["start"], loc["end"], config)
    except NoAnswerError as exc:
        console.warn(f"no clinical region: {exc.message}; the sweep covers the whole subject")
        return None, None
    return region, ends_in_scene(region.start, region.end, base_T_scene)
