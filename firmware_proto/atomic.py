"""The project's one atomic file write: a temp file beside the target, fsynced, mode 0644, renamed over it.

Readers (a resuming fit, the runtime loading a model, a parallel cache user, a tool reading a log)
never see half a file, and a crash right after a write does not lose it. It lives here because every
part may import firmware_proto and this module imports nothing of ours. Temp names are
``<name>.<random>.tmp[<suffix>]`` so a sweep of ``*.tmp`` (trainer/fit.py) finds what a kill -9 left.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO


def temp_beside(path: str | os.PathLike, suffix: str = "") -> Path:
    """A new empty temp file in ``path``'s directory (created if missing), for a writer that wants a name.

    ``suffix`` keeps an extension some writers read (``.png`` for savefig, ``.log`` for can.Logger).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp" + suffix)
    os.close(fd)
    return Path(tmp)


def publish(tmp: str | os.PathLike, path: str | os.PathLike, executable: bool = False) -> None:
    """Make the finished ``tmp`` the file ``path``: fsync it, give it normal permissions (0644, or 0755 for
    a program), rename. (The directory is not fsynced: a crash may lose the rename, never the data of the
    old or the new file, and the runtime writes its outputs while the bridge watchdog counts host silence.)"""
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, (0o777 if executable else 0o666) & ~umask)  # mkstemp makes 0600; umask 022: 0644 / 0755
    os.replace(tmp, path)


@contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "", executable: bool = False) -> Iterator[Path]:
    """A temp path to write by name; on a clean exit it replaces ``path``, on error it is removed."""
    tmp = temp_beside(path, suffix)
    try:
        yield tmp
        publish(tmp, path, executable)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
    """An open temp file beside ``path``; on a clean exit it replaces ``path``, on error it is removed."""
    with atomic_path(path) as tmp, open(tmp, mode) as f:
        yield f


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_open(path, "wb") as f:
        f.write(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_open(path, "w") as f:
        f.write(text)
