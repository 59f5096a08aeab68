"""Atomic file writes for the trainer: write a temp file in the target's directory, then os.replace.

Readers (a resuming fit, the runtime loading a model, a parallel cache user) never see half a file.
Temp names are ``<name>.<random>.tmp`` so trainer/fit.py can sweep what a kill -9 left behind.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO


@contextmanager
def atomic_open(path: Path, mode: str = "wb", fsync: bool = False) -> Iterator[IO]:
    """Open a temp file beside ``path`` for writing; on a clean exit it replaces ``path``, on error it is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file normal permissions
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: Path, data: bytes, fsync: bool = False) -> None:
    with atomic_open(path, "wb", fsync) as f:
        f.write(data)


def atomic_write_text(path: Path, text: str, fsync: bool = False) -> None:
    with atomic_open(path, "w", fsync) as f:
        f.write(text)
