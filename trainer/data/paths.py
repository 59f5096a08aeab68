"""Where the data files live and where derived caches go (docs/contracts.md, "Data directory").

Resolution order: an explicit ``data_dir`` (the ``--data-dir`` flag), then ``$CAL_DATA_DIR``, then
``./data``, then ``../shared/data`` (each relative to the repository root and to the current
directory). Implicit candidates only count if they hold one of the known dataset folders, so an
empty ``./data`` (e.g. only a cache) does not hide the shared copy.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from ..atomic import atomic_write_bytes as atomic_write_bytes  # the data layer's writes (labels, plots, caches)

REPO_ROOT = Path(__file__).resolve().parents[2]
DATASET_DIRS = ("mnist", "pendigits", "mnist-stroke-sequences")
ENV_VAR = "CAL_DATA_DIR"
HOW_TO_OBTAIN = ("it should hold mnist/, pendigits/ and mnist-stroke-sequences/; docs/data.md lists the sources "
                 "(MNIST, UCI pen-digits id 81, de Jong stroke sequences)")


class DataError(Exception):
    """Base of the data layer's errors; the message is one line naming the file and the remedy."""


class DataMissingError(DataError, FileNotFoundError):
    """A data directory or file is absent."""


class DataCorruptError(DataError, ValueError):
    """A data file exists but is truncated, has the wrong checksum or cannot be parsed."""


def _candidates() -> list[Path]:
    cwd = Path.cwd()
    out: list[Path] = []
    for p in (cwd / "data", REPO_ROOT / "data", REPO_ROOT.parent / "shared" / "data", cwd.parent / "shared" / "data"):
        if p not in out:
            out.append(p)
    return out


def _has_datasets(p: Path) -> bool:
    return any((p / d).is_dir() for d in DATASET_DIRS)


def resolve_data_dir(data_dir: str | os.PathLike[str] | None = None) -> Path:
    """The data directory to read from; raises DataMissingError if none is found."""
    if data_dir is not None:
        p = Path(data_dir).expanduser()
        if not p.is_dir():
            raise DataMissingError(f"data directory {p} (from --data-dir) does not exist; {HOW_TO_OBTAIN}")
        return p
    env = os.environ.get(ENV_VAR)
    if env:
        p = Path(env).expanduser()
        if not p.is_dir():
            raise DataMissingError(f"data directory {p} (from ${ENV_VAR}) does not exist; {HOW_TO_OBTAIN}")
        return p
    for p in _candidates():
        if p.is_dir() and _has_datasets(p):
            return p
    tried = ", ".join(str(p) for p in _candidates())
    raise DataMissingError(f"no data directory found (tried {tried}); pass --data-dir or set ${ENV_VAR}; "
                           f"{HOW_TO_OBTAIN}")


def _writable_dir(p: Path) -> bool:
    # Mode bits as well as os.access: root passes os.access everywhere, but a read-only (r-x) shared
    # data folder is meant to stay untouched.
    parent = p if p.is_dir() else p.parent
    try:
        if not parent.stat().st_mode & stat.S_IWUSR or not os.access(parent, os.W_OK | os.X_OK):
            return False
        p.mkdir(exist_ok=True)
    except OSError:
        return False
    return bool(p.stat().st_mode & stat.S_IWUSR) and os.access(p, os.W_OK | os.X_OK)


def cache_dir(data_dir: str | os.PathLike[str] | None = None) -> Path:
    """``<data-dir>/cache`` if it can be written, else ``~/.cache/cal-robot`` (created on demand)."""
    try:
        root = resolve_data_dir(data_dir)
    except DataMissingError:
        root = None
    if root is not None and _writable_dir(root / "cache"):
        return root / "cache"
    home = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "cal-robot"
    home.mkdir(parents=True, exist_ok=True)
    return home
