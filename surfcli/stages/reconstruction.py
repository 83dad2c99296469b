"""The reconstruction that ``score`` and ``eval`` read: a cloud file, or a capture's composite.

``input_path`` reads a cloud (``runs/clouds.py``). A capture (named, or the run's only one)
is stitched into the composite of RUS §III-E by ``registration.composite``; its subject
cluster is then found by ``localize`` on the composite's own points, with the run's localize
settings (``stages/subject.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from surfcli.errors import InputError
from surfcli.runs import layout
from surfcli.runs.clouds import Cloud, read_cloud
from surfcli.runs.jsonio import read_base_T_scene
from surfcli.runs.rundir import RunDir


@dataclass
class Reconstruction:
    """A cloud to score or evaluate, where it came from, and its subject cluster."""

    cloud: Cloud
    name: str
    source: str
    subject_mask: np.ndarray | None = None
    base_T_scene: np.ndarray | None = None
    inputs: list[Path] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)


def _subject(run: RunDir, cloud: Cloud) -> tuple[np.ndarray | None, list[str]]:
    from surfcli.stages.subject import subject_mask

    mask, warnings = subject_mask(run, cloud)
    return mask, [f"{w}: scoring the whole cloud" for w in warnings]


def load_reconstruction(run: RunDir, capture: str | None, input_path: str | Path | None,
                        cluster: bool | None, min_points: int = 1,
                        units: str = "m") -> Reconstruction:
    """Read ``input_path`` or build the composite of ``capture``.

    ``cluster``: find the subject cluster (default: yes for a capture, no for a file, which
    is taken to be the subject already).
    """
    if input_path and capture:
        raise InputError("give --input or --capture, not both")
    if input_path:
        path = Path(input_path)
        cloud = read_cloud(path, min_points=min_points, units=units)
        rec = Reconstruction(cloud, path.stem, str(path), inputs=[path],
                             base_T_scene=read_base_T_scene(run.path(layout.RIG), "rig"))
        if cluster:
            rec.subject_mask, rec.warnings = _subject(run, cloud)
        return rec
    from surfcli.registration.composite import CompositeConfig, compose_capture

    name = run.choose_capture(capture, registered=True)
    cdir = run.capture_dir(name)
    cluster = True if cluster is None else cluster
    # Clustering is done here, not by the composite, so that the mask is on the composite's
    # own points (each point takes its localize voxel's label: rus/subject_cluster.py).
    res = compose_capture(cdir, CompositeConfig(cluster=False))
    cloud, warnings = res.cloud, list(res.warnings)
    source = f"captures/{name} (composite, surfcli.registration)"
    mask = None
    if cluster:
        mask, w = _subject(run, cloud)
        warnings += w
    if cluster and mask is None and not warnings:
        warnings = ["no subject cluster: scoring the whole cloud"]
    traj = cdir / layout.TRAJECTORY
    return Reconstruction(cloud, name, source, subject_mask=mask,
                          base_T_scene=read_base_T_scene(traj, "trajectory"),
                          inputs=[traj], warnings=warnings)
