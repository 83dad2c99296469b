from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
PCL = SHARED_DATA / "pcl"

os.environ.setdefault("SURFCLI_QUIET", "1")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


class CliResult:
    def __init__(self, code: int, out: str, err: str):
        self.code, self.out, self.err = code, out, err

    def __repr__(self) -> str:
        return f"CliResult(code={self.code}, out={self.out[-300:]!r}, err={self.err[-500:]!r})"


@pytest.fixture
def cli(capsys):
    """Run ``surfcli ARGS`` in-process through the real entry point (error mapping
    included) and return its exit code, stdout and stderr."""
    from surfcli.cli import main

    def run(*args: str) -> CliResult:
        capsys.readouterr()
        try:
            main([str(a) for a in args])
            code = 0
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
        cap = capsys.readouterr()
        return CliResult(code, cap.out, cap.err)

    return run


def needs_pcl(name: str) -> Path:
    p = PCL / name
    if not p.is_file():
        pytest.skip(f"real capture {p} not present")
    return p


def make_cylinder_run(root: Path, localize: bool = False) -> tuple[Path, Path]:
    """A 0.2 m cylinder phantom (seed 0) in ``root/cyl`` and a run ``root/run`` with one
    frame from 0.45 m (capture ``top``), localized if asked; returns (scene, run)."""
    from surfcli.cli import main

    scene, run = root / "cyl", root / "run"

    def call(*a):
        try:
            main([str(v) for v in a])
        except SystemExit as e:
            assert e.code == 0, a
    call("sim", "phantom", "cylinder", "--seed", "0", "--length", "0.2", "--out", scene)
    call("capture", run, "--scene", scene, "--pose", "0,0,0.45", "--name", "top")
    if localize:
        call("localize", run)
    return scene, run


def refused_import(r, run: Path, *words) -> None:
    """An import refused as bad input: exit 2, one line without a traceback naming
    ``words``, and no capture left in ``run``."""
    assert r.code == 2, r
    assert "Traceback" not in r.err and len(r.err.strip().splitlines()) == 1, r.err
    for w in words:
        assert w in r.err, (w, r.err)
    caps = run / "captures"
    assert not caps.exists() or not any(caps.iterdir()), list(caps.iterdir())


def inverted_split(sp):
    """The same leg split pointing the other way (knees toward the trunk): u and v negated
    (``roi.LegSplit``), for the tests that a turned split is caught."""
    import dataclasses

    import numpy as np

    return dataclasses.replace(
        sp, u=-sp.u, v=-sp.v, split_line=np.array([-sp.split_line[0], sp.split_line[1]]),
        slices_u=-sp.slices_u[::-1], slices_split_v=-sp.slices_split_v[::-1],
        slices_depth=sp.slices_depth[::-1], u_bifurcation=float(-sp.slices_u[-1]))
