"""The ``phantom`` stage: write a scene folder for the simulated rig (docs/scenes.md).

An anatomical phantom with ground truth (``rig/sim/phantoms``: leg, cylinder, wound-venous,
wound-pressure; docs/phantoms.md) or, with ``primitive``, a primitive scene for sensor tests
(``rig/sim/primitives``: plane, box, cylinder).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from surfcli.stages.result import StageResult


@dataclass
class Config:
    """Which scene ``phantom`` writes and where."""

    kind: str
    """The phantom (leg, cylinder, wound-venous, wound-pressure) or, with ``primitive``, the
    primitive scene (plane, box, cylinder)."""
    out: str | None = None
    """Scene folder to write (created; existing scene files replaced). Default: the run's
    ``scene/`` folder."""
    seed: int = 0
    """Seed for colour noise, occluder placement and wound shape (a primitive records it for
    provenance)."""
    primitive: bool = False
    """Write a primitive scene instead of a phantom."""
    params: dict[str, Any] = field(default_factory=dict)
    """Shape parameters in the generator's names (metres; docs/phantoms.md); one the kind
    does not take is refused, naming the ones it takes."""
    preview: bool = True
    """Draw a phantom's preview.png (a ray-cast picture of the scene)."""


def run(run, config: Config) -> StageResult:
    """Build the scene and write it (with a phantom's ``preview.png``). ``run`` (a RunDir or
    None) only gives the default folder: a scene is not a stage of the run's manifest."""
    from pathlib import Path

    from surfcli import console
    from surfcli.errors import InputError
    from surfcli.rig.sim.scene import scene_summary

    if config.out is None and run is None:
        raise InputError("the phantom stage needs an output folder (out) or a run directory")
    if config.out is not None:
        out = config.out
    else:
        from surfcli.runs import layout

        out = str(run.path(layout.SCENE))
    if config.primitive:
        from surfcli.rig.sim.primitives import make_primitive
        from surfcli.rig.sim.scene import save_scene

        scene = make_primitive(config.kind, **{"seed": config.seed, **config.params})
        folder = save_scene(scene, out)
        summary = scene_summary(scene) | {"path": out}
        return StageResult("phantom", Path(out), summary, f"scene {config.kind}", [
            (m["name"], f"{m['role']}, {m['triangles']} triangles")
            for m in summary["meshes"]], files=_files(folder))
    from surfcli.rig.sim.phantoms import make_phantom, write_phantom

    console.info(f"building phantom {config.kind} (seed {config.seed})")
    scene = make_phantom(config.kind, config.seed, **config.params)
    folder = write_phantom(scene, out, preview=config.preview)
    summary = scene_summary(scene) | {"path": str(folder),
                                      "preview": str(folder / "preview.png")
                                      if config.preview else None}
    return StageResult(
        "phantom", folder, summary, f"phantom {config.kind} -> {folder}",
        [(m["name"], f"{m['role']}, {m['vertices']} vertices, {m['triangles']} triangles")
         for m in summary["meshes"]] + [("polylines", ", ".join(summary["polylines"]) or "-")],
        files=_files(folder))


def _files(folder):
    """The files of the scene folder (what ``save_scene`` and the preview wrote)."""
    return [p for p in sorted(folder.rglob("*")) if p.is_file()]
