"""Anatomical phantoms with ground truth: ``make_phantom(kind, seed, **params) -> Scene``.

The registry ``PHANTOMS`` maps each kind to its generator (one module per phantom):

- ``leg`` (``leg.py``): lower torso with both thighs, supine, like the BPF1500-HP model of
  the RUS paper (§III-A), with femoral vessels and inguinal folds; occluders of RUS Fig. 8
  (``occluders.py``);
- ``cylinder`` (``cylinder.py``): the leg stand-in of RUS Table I;
- ``wound-venous`` (``wound_venous.py``): shallow venous ulcer on a lower leg, Filko §6.1;
- ``wound-pressure`` (``wound_pressure.py``): stage-IV sacral pressure ulcer with undermining
  and a tunnel, Filko §6.2;
- ``wound-undercut`` (``wound_undercut.py``): a deep ulcer with overhanging walls, an
  undermined pocket and a tunnel, built by exact CSG and meshed by marching tetrahedra
  (``marching_tets.py``), not smooth CSG + surface nets like the others;
- ``adult-leg`` (``adult_leg.py``): an adult-proportioned lower torso and thighs (longer,
  slimmer thighs, a wider pelvis, placement offsets on the table) from capsules and smooth
  unions, meshed by marching tetrahedra: the RUS job's check on bodies longer than one
  sweep of the arm;
- ``adult-leg-stocky``, ``adult-leg-slim``, ``adult-leg-flexed``, ``adult-leg-pannus``
  (``adult_leg.BODIES``): ``adult-leg`` with other thigh proportions, a flexed and abducted
  hip, an abdominal apron over the inguinal fold, each with femoral vessels displaced from
  its surface marking.

Every scene is in the scene frame (table top z = 0, z up, metres), has a ``table`` mesh, and is
deterministic for its seed. See ``docs/phantoms.md``.
"""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Any, Callable

from surfcli.errors import InputError
from surfcli.rig.sim.phantoms.adult_leg import BODIES, AdultLegParams, body_maker, make_adult_leg
from surfcli.rig.sim.phantoms.cylinder import make_cylinder
from surfcli.rig.sim.phantoms.leg import LegParams, make_leg
from surfcli.rig.sim.phantoms.wound_pressure import PressureParams, make_wound_pressure
from surfcli.rig.sim.phantoms.wound_undercut import UndercutParams, make_wound_undercut
from surfcli.rig.sim.phantoms.wound_venous import VenousParams, make_wound_venous
from surfcli.rig.sim.scene import Scene

PHANTOMS: dict[str, Callable[..., Scene]] = {
    "leg": make_leg,
    "cylinder": make_cylinder,
    "wound-venous": make_wound_venous,
    "wound-pressure": make_wound_pressure,
    "wound-undercut": make_wound_undercut,
    "adult-leg": make_adult_leg,
    **{kind: body_maker(kind) for kind in BODIES},
}

PHANTOM_JOB: dict[str, str | None] = {
    "leg": "rus", "adult-leg": "rus", "cylinder": None, "wound-venous": "wound",
    "wound-pressure": "wound", "wound-undercut": "wound", **{kind: "rus" for kind in BODIES}}
"""The ``scan --job`` each phantom is a subject of: legs with femoral vessels for ``rus``,
wounds for ``wound``; the cylinder is a primitive for the optimiser's studies only."""

_PARAMS: dict[str, tuple[str, ...]] = {
    "leg": tuple(LegParams.__dataclass_fields__),
    "cylinder": tuple(p for p in inspect.signature(make_cylinder).parameters if p != "seed"),
    "wound-venous": tuple(VenousParams.__dataclass_fields__),
    "wound-pressure": tuple(PressureParams.__dataclass_fields__),
    "wound-undercut": tuple(UndercutParams.__dataclass_fields__),
    "adult-leg": tuple(AdultLegParams.__dataclass_fields__),
    **{kind: tuple(AdultLegParams.__dataclass_fields__) for kind in BODIES},
}


def phantom_params(kind: str) -> tuple[str, ...]:
    """Names of the shape parameters ``kind`` accepts."""
    _check_kind(kind)
    return _PARAMS[kind]


def _check_kind(kind: str) -> None:
    if kind not in PHANTOMS:
        raise InputError(f"unknown phantom {kind!r}", hint="valid: " + ", ".join(PHANTOMS))


def make_phantom(kind: str, seed: int = 0, **params: Any) -> Scene:
    """Build the phantom ``kind`` with ``seed`` and shape ``params``.

    Raises
    ------
    InputError
        Unknown kind (the message lists the valid ones), a parameter the kind does not take
        (lists the ones it does), or an impossible shape.
    """
    _check_kind(kind)
    unknown = sorted(set(params) - set(_PARAMS[kind]))
    if unknown:
        raise InputError(f"phantom {kind!r} takes no parameter {unknown[0]!r}",
                         hint="its parameters: " + ", ".join(_PARAMS[kind]))
    try:
        seed = int(seed)
    except (TypeError, ValueError):
        raise InputError(f"seed must be an integer, got {seed!r}") from None
    if seed < 0:
        raise InputError(f"seed must be >= 0, got {seed}")
    return PHANTOMS[kind](seed, **params)


def write_phantom(scene: Scene, folder: str | Path, preview: bool = True) -> Path:
    """Write ``scene`` with ``save_scene`` (atomic per file) plus, with ``preview``,
    ``preview.png`` (without it a stale one is removed)."""
    from surfcli.rig.sim.scene import save_scene

    folder = Path(save_scene(scene, folder))
    if preview:
        from surfcli.rig.sim.phantoms.preview import write_preview

        write_preview(scene, folder / "preview.png")
    else:
        (folder / "preview.png").unlink(missing_ok=True)
    return folder


__all__ = ["PHANTOMS", "make_phantom", "phantom_params", "write_phantom"]
