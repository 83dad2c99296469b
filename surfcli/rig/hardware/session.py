"""One hardware session: the moves of one command on the arm, and what is kept when it stops.

Every command that drives the hardware rig (``capture``, ``optimize``, ``nbv``) does the
same around its moves: SIGINT/SIGTERM and any failure after a move send the stop program
(``URArm.session``); a failure half way keeps the frames recorded so far (the
``partial_capture`` that ``rig.capture.record`` attaches to the exception); the arm and the
camera are closed whatever happens; the rig that made the recordings is written to
``rig/rig.json``. ``hardware_session`` does all of it once::

    with run.record("capture", ...) as rec:
        with hardware_session(rig, run, rec, "capture sweep", planned_frames=n) as hw:
            result = record(run, "sweep", rig, poses, config, depth_scale)
            hw.captures.append(result)     # its files become the command's outputs

The rig record is written when the session recorded something (a capture it was given, or
a partial one): ``rig/rig.json`` describes the rig of the latest recording, so a session
that failed before its first frame leaves the one of an earlier capture in place.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

from surfcli.runs import layout


@dataclass
class HardwareSession:
    """What a ``hardware_session`` block recorded."""

    captures: list[Any] = field(default_factory=list)
    """``CaptureResult``s recorded in the block: the caller appends each one; their files
    are recorded as the command's outputs when the block ends (also when it fails)."""
    partial: Any = None
    """The partial ``CaptureResult`` of a failure half way (its frames are kept)."""
    rig_record: Path | None = None
    """``rig/rig.json`` once written."""


def close_rig(rig) -> None:
    """Stop talking to the arm and the camera (either may already be closed or absent)."""
    try:
        rig.robot.close()
    finally:
        close = getattr(rig.camera, "close", None)
        if close is not None:
            close()


def print_base_placement(rig, what: str) -> None:
    """Say where the rig file puts the arm's base before anything moves: the person at the
    bedside checks it against the robot (``surfcli plan-placement`` proposes one that
    reaches the clinical region)."""
    import numpy as np

    from surfcli import console

    T = getattr(rig, "base_T_scene", None)
    if T is None:
        return
    p = np.linalg.inv(np.asarray(T, float))[:3, 3]
    console.info(f"{what}: the robot base must stand at x = {p[0]:+.3f}, y = {p[1]:+.3f}, "
                 f"z = {p[2]:+.3f} m in the scene frame (table top; the rig file's "
                 f"base_T_scene; 'surfcli plan-placement' proposes one) before it moves")


@contextmanager
def hardware_session(rig, run, rec, what: str, planned_frames: int | None = None,
                     partial_results: bool = False,
                     write_rig: bool = True) -> Iterator[HardwareSession]:
    """Run a block of moves on the executing hardware ``rig`` (see the module docstring).

    Parameters
    ----------
    rig : Rig
        The hardware rig (``rig.registry.build_hardware``), camera attached.
    run : RunDir
    rec : the ``run.record(...)`` context of the command: files kept become its outputs.
    what : str
        Names the work in the warning of a partial capture (``"capture sweep"``).
    planned_frames : int, optional
        Frames planned, for that warning ("stopped after 3 of 10 frames").
    partial_results : bool
        Also put a partial capture's summary (and ``"complete": false``) into the command's
        manifest results, as ``capture`` does (its results are one capture's).
    write_rig : bool
        Write ``rig/rig.json`` (``rig.describe()``) when something was recorded.
    """
    session = HardwareSession()
    print_base_placement(rig, what)
    try:
        with rig.robot.session():
            yield session
    except BaseException as exc:
        partial = getattr(exc, "partial_capture", None)
        if partial is not None:
            from surfcli import console

            session.partial = partial
            of = "" if planned_frames is None else f" of {planned_frames}"
            console.warn(f"{what} stopped after {partial.frames}{of} frames; kept in "
                         f"{partial.path} (trajectory.json: complete false)")
            if partial_results:
                rec.results.update({**partial.summary(), "complete": False})
        raise
    finally:
        try:
            close_rig(rig)
        finally:
            kept = [*session.captures, *([session.partial] if session.partial else [])]
            for c in kept:
                for f in c.files:
                    rec.output(f)
            if write_rig and kept:
                from surfcli.runs.jsonio import write_json

                session.rig_record = write_json(run.path(layout.RIG), "rig", 1,
                                                rig.describe())
                rec.output(session.rig_record)
