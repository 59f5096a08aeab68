"""Where the data files live and where derived caches go (docs/data.md, "Where the files are looked for").

Resolution order: an explicit ``data_dir`` (the ``--data-dir`` flag), then ``$CAL_DATA_DIR``, then the
repository's own ``data/`` (a checkout carries the files it needs), then the per-user data directory
that ``cal-train data fetch`` fills for an installed package (``$XDG_DATA_HOME/cal-robot/data``).
Implicit candidates only count if they hold one of the known dataset folders.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from firmware_proto.atomic import (
    atomic_write_bytes as atomic_write_bytes,  # the data layer's writes (labels, plots, caches)
)

REPO_ROOT = Path(__file__).resolve().parents[2]
DATASET_DIRS = ("mnist", "pendigits", "mnist-stroke-sequences")
ENV_VAR = "CAL_DATA_DIR"
DATA_DIR_HELP = ("data directory (default: $CAL_DATA_DIR, else the checkout's data/, else the per-user one "
                 "that `cal-train data fetch` fills; docs/data.md)")
HOW_TO_OBTAIN = ("a checkout carries it in data/; for an installed package run `cal-train data fetch`, "
                 "or pass --data-dir / set $CAL_DATA_DIR; see docs/data.md")


class DataError(Exception):
    """Base of the data layer's errors; the message is one line naming the file and the remedy."""


class DataMissingError(DataError, FileNotFoundError):
    """A data directory or file is absent."""


class DataCorruptError(DataError, ValueError):
    """A data file exists but is truncated, has the wrong checksum or cannot be parsed."""


def checkout_data_dir() -> Path | None:
    """``<repository>/data`` when running from a checkout (not from an installed wheel), else None."""
    return REPO_ROOT / "data" if (REPO_ROOT / "pyproject.toml").is_file() else None


def user_data_dir() -> Path:
    """Where `cal-train data fetch` puts the files outside a checkout: ``$XDG_DATA_HOME/cal-robot/data``."""
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "cal-robot" / "data"


def _candidates() -> list[Path]:
    repo = checkout_data_dir()
    return ([repo] if repo is not None else []) + [user_data_dir()]


def _has_datasets(p: Path) -> bool:
    return any((p / d).is_dir() for d in DATASET_DIRS)


def _explicit(data_dir: str | os.PathLike[str] | None) -> tuple[Path, str] | None:
    if data_dir is not None:
        return Path(data_dir).expanduser(), "--data-dir"
    env = os.environ.get(ENV_VAR)
    return (Path(env).expanduser(), f"${ENV_VAR}") if env else None


def resolve_data_dir(data_dir: str | os.PathLike[str] | None = None) -> Path:
    """The data directory to read from; raises DataMissingError if none is found."""
    given = _explicit(data_dir)
    if given is not None:
        p, source = given
        if not p.is_dir():
            raise DataMissingError(f"data directory {p} (from {source}) does not exist; {HOW_TO_OBTAIN}")
        return p
    for p in _candidates():
        if p.is_dir() and _has_datasets(p):
            return p
    tried = ", ".join(str(p) for p in _candidates())
    raise DataMissingError(f"no data directory found (tried {tried}); {HOW_TO_OBTAIN}")


def fetch_target(data_dir: str | os.PathLike[str] | None = None) -> Path:
    """Where `cal-train data fetch` writes: --data-dir / $CAL_DATA_DIR, else the checkout's data/, else the
    per-user data directory. Unlike resolve_data_dir, the directory need not exist yet."""
    given = _explicit(data_dir)
    if given is not None:
        return given[0]
    return checkout_data_dir() or user_data_dir()


def _writable_dir(p: Path) -> bool:
    # Mode bits as well as os.access: root passes os.access everywhere, but a read-only (r-x)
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
