"""surfcli.malloc: glibc keeps freed memory for the next allocation (fewer page faults), a
user's own choice is kept, and a batch's workers start with the same settings."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from surfcli import malloc

REPO = Path(__file__).resolve().parents[1]

# the pattern of a stage's temporaries: arrays of a few MB made and freed over and over
PROBE = """
import resource, numpy as np
from surfcli import malloc
on = malloc.tune()
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for i in range(30):
    a = np.ones(1_000_000); b = a * 2; c = np.ones(300_000); del a, b, c
print(on, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
"""


def _probe(**env) -> tuple[bool, int]:
    clean = {k: v for k, v in os.environ.items() if k not in malloc.VARS and k != malloc.OFF}
    p = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True,
                       check=True, env={**clean, "PYTHONPATH": str(REPO), **env})
    on, faults = p.stdout.split()
    return on == "True", int(faults)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_arrays_are_reused_without_faulting_their_pages_in_again():
    on, tuned = _probe()
    off, default = _probe(**{malloc.OFF: "default"})
    assert on and not off
    # 30 rounds of 8 + 8 + 2.4 MB: by default the heap's top is trimmed after each round and
    # faulted in again (about 40-60 k faults here); kept, only the first round faults
    assert default > 20_000
    assert tuned * 5 < default


def test_a_users_own_malloc_settings_are_kept(monkeypatch):
    monkeypatch.delenv(malloc.OFF, raising=False)
    for k in malloc.VARS:
        monkeypatch.delenv(k, raising=False)
    assert malloc.wanted() and malloc.env() == {k: str(v) for k, v in malloc.VARS.items()}
    monkeypatch.setenv("MALLOC_TOP_PAD_", "1048576")
    assert not malloc.wanted() and malloc.env() == {}
    monkeypatch.delenv("MALLOC_TOP_PAD_")
    monkeypatch.setenv(malloc.OFF, "Default")
    assert not malloc.wanted() and malloc.env() == {}


def test_a_batch_starts_its_workers_with_the_settings(monkeypatch):
    pytest.importorskip("distributed")
    from surfcli.jobs.batch import BatchOptions, open_client

    monkeypatch.delenv(malloc.OFF, raising=False)
    for k in malloc.VARS:
        monkeypatch.delenv(k, raising=False)
    client, cluster = open_client(BatchOptions(workers=1))
    try:
        seen = client.run(lambda: {k: os.environ.get(k) for k in malloc.VARS})
    finally:
        client.close()
        cluster.close()
    assert list(seen.values()) == [{k: str(v) for k, v in malloc.VARS.items()}]
