"""Atomic file writes: write a temporary file beside the target, fsync, then rename.

A command killed half way leaves the run directory as it was, plus at most complete files:
``os.replace`` is atomic on POSIX within one file system, and the temporary name starts with
``.tmp-`` so a reader never mistakes it for output.
"""

from __future__ import annotations

import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Iterator


@contextmanager
def atomic_path(target: str | os.PathLike, suffix: str | None = None,
                durable: bool = True) -> Iterator[Path]:
    """Yield a temporary path beside ``target``; rename it onto ``target`` on success.

    For writers that insist on a file name (Open3D, matplotlib). The temporary file keeps the
    target's suffix so that format detection by extension still works. ``durable=False``
    skips the fsync: for files inside a temporary folder that is itself synced and renamed
    into place later (a capture's frames), where a kill cannot expose them half written.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".tmp-{target.stem}-", suffix=suffix or target.suffix,
                               dir=target.parent)
    # mkstemp makes the file 0600; give it the mode a plain open() would (0666 less umask),
    # so results stay readable by the group and others as the user's umask intends
    os.fchmod(fd, 0o666 & ~_umask())
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if durable:
            fsync_file(tmp_path)
        os.replace(tmp_path, target)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def fsync_file(path: str | os.PathLike) -> None:
    """Flush a file's data to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_open(target: str | os.PathLike, mode: str = "wb", durable: bool = True) -> Iterator[IO]:
    """Open a temporary file for writing; it becomes ``target`` only if the block succeeds."""
    if "w" not in mode:
        raise ValueError("atomic_open is for writing")
    with atomic_path(target, durable=durable) as tmp:
        with open(tmp, mode) as fh:
            yield fh


def write_bytes(target: str | os.PathLike, data: bytes) -> None:
    with atomic_open(target, "wb") as fh:
        fh.write(data)


def write_text(target: str | os.PathLike, text: str) -> None:
    with atomic_open(target, "w") as fh:
        fh.write(text)
