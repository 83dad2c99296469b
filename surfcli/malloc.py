"""glibc's malloc told to keep freed memory for the next allocation instead of handing it
back to the kernel (docs/batch.md "Memory").

By default glibc serves a block of more than its mmap threshold (128 KiB, raised as such
blocks are freed, to at most 32 MiB) with a fresh ``mmap`` and unmaps it on ``free``. surfcli's
stages allocate and free arrays of tens to hundreds of MB many times over (a sweep's voxel
grid of 30 M cells is rebuilt as it grows; each frame's rays, depths and masks): every one
of them is a new mapping whose pages the kernel zeroes and faults in one by one. A quick
RUS scan took 314 k page faults.

``tune()`` sets the threshold to glibc's largest (32 MiB) and a top pad of
``TOP_PAD_BYTES``: blocks below 32 MiB, and larger ones while the heap's free top has room,
come from the heap, which grows by the pad at a time and keeps up to the pad free for
reuse. The same quick scan then took 118-123 k faults and about 8 % less time in one
process (31.0 and 30.7 s against 33.5 s; docs/batch.md "Memory"); the cost is up to
``TOP_PAD_BYTES`` more resident memory at rest. Both settings are glibc's documented
``mallopt`` parameters, the ones its ``MALLOC_TOP_PAD_`` and ``MALLOC_MMAP_THRESHOLD_``
variables set.

A pad alone is worse than nothing: glibc then freezes the threshold at 128 KiB, and every
block above it that the top cannot hold is mapped afresh (a 256 MiB pad alone: 458 k faults).
Hence both, or neither. A user who sets either variable keeps their own choice; with
``SURFCLI_MALLOC=default`` nothing is changed. On a C library other than glibc nothing is
changed either.
"""

from __future__ import annotations

import ctypes
import os

TOP_PAD_BYTES = 256 << 20
"""The heap grows by this much at a time and keeps this much free at its top."""
MMAP_THRESHOLD_BYTES = 32 << 20
"""glibc's largest mmap threshold on 64-bit (``DEFAULT_MMAP_THRESHOLD_MAX``)."""

_M_TOP_PAD, _M_MMAP_THRESHOLD = -2, -3   # <malloc.h>
VARS = {"MALLOC_TOP_PAD_": TOP_PAD_BYTES, "MALLOC_MMAP_THRESHOLD_": MMAP_THRESHOLD_BYTES}
"""The environment of a process that should start with the same settings (batch workers)."""
OFF = "SURFCLI_MALLOC"

_done: bool | None = None


def wanted(environ=os.environ) -> bool:
    """False when the user chose: ``SURFCLI_MALLOC=default``, or either glibc variable set."""
    return environ.get(OFF, "").strip().lower() != "default" and \
        not any(k in environ for k in VARS)


def env(environ=os.environ) -> dict[str, str]:
    """The variables for a child process (empty when the user chose otherwise)."""
    return {k: str(v) for k, v in VARS.items()} if wanted(environ) else {}


def tune() -> bool:
    """Apply the settings to this process once (``mallopt``); True if they are in effect."""
    global _done
    if _done is not None:
        return _done
    _done = False
    if not wanted():
        return False
    try:
        libc = ctypes.CDLL(None)  # the process's own symbols: libc's, with no search
        mallopt = libc.mallopt
        if not hasattr(libc, "gnu_get_libc_version"):
            return False       # mallopt's parameter numbers are glibc's
    except (OSError, AttributeError, TypeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    # the threshold first: should the pad be refused, the threshold alone does no harm
    _done = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and \
        bool(mallopt(_M_TOP_PAD, TOP_PAD_BYTES))
    return _done
