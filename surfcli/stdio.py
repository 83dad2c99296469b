"""Keep native libraries' log lines off stdout, where ``--json`` results go.

depthai (spdlog), ur_rtde's and ur_analytic_ik's C++ code and Open3D's readers print to file descriptor 1
directly, so Python's ``sys.stdout`` redirection cannot catch them. ``native_stdout_to_stderr`` points fd 1 at
stderr for the duration of a call: the lines stay visible, and stdout keeps only results.
"""

from __future__ import annotations

import os
import sys
from contextlib import contextmanager
from typing import Iterator


@contextmanager
def native_stdout_to_stderr() -> Iterator[None]:
    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError):  # no real fd 1 (embedded, captured): nothing to protect
        yield
        return
    try:
        os.dup2(2, 1)
        yield
    finally:
        try:
            sys.stdout.flush()
        except ValueError:
            pass
        try:
            import ctypes

            ctypes.CDLL(None).fflush(None)  # C stdio buffers before fd 1 is restored
        except OSError:
            pass
        os.dup2(saved, 1)
        os.close(saved)
