"""Command-line values checked where they are parsed: one line naming the option and what to type.

Every cal-* command builds its parser from `Parser` (argparse, but an error is one line, not the
usage block) and types its number and path options with the checkers here. Each checker carries
`.bad`: values it must refuse, which tests/test_bad_inputs.py feeds to every option of every
command (the bad-input table of docs/reliability.md is generated from the parsers the same way).
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

COMMON_BAD = ("", "x")


class Parser(argparse.ArgumentParser):
    """argparse with a one-line error: `prog: error: MESSAGE (see prog --help)`, exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _typed(fn: Callable[[str], object], name: str, bad: tuple[str, ...]) -> Callable[[str], object]:
    fn.__name__ = name  # argparse names the type in "invalid <name> value"
    fn.bad = bad  # type: ignore[attr-defined]
    return fn


def number(lo: float, hi: float, *, lo_open: bool = False) -> Callable[[str], float]:
    """A finite float in [lo, hi] (or (lo, hi] with lo_open)."""
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not math.isfinite(v) or v > hi or v < lo or (lo_open and v == lo):
            raise argparse.ArgumentTypeError(f"{text} is outside {'(' if lo_open else '['}{lo:g}, {hi:g}]")
        return v

    bad = ("nan", "inf", "-inf", f"{hi * 10 + 1:g}", f"{lo - 1:g}", *COMMON_BAD) + ((f"{lo:g}",) if lo_open else ()) \
        + (("1e-300",) if lo > 0 or lo_open else ())
    return _typed(parse, "number", tuple(dict.fromkeys(bad)))


def integer(lo: int, hi: int) -> Callable[[str], int]:
    """An integer (decimal or 0x hex) in [lo, hi]."""
    def parse(text: str) -> int:
        try:
            v = int(text, 0)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{v} is outside {lo}..{hi}")
        return v

    below = (f"{lo - 1}",) + (("-1",) if lo > 0 else ())  # a count of -1 is what a careless user types
    return _typed(parse, "integer", (*below, f"{hi + 1}", "1.5", "nan", *COMMON_BAD))


def existing_file(text: str) -> Path:
    """A path to a readable file (not a directory)."""
    p = Path(text)
    if not p.is_file():
        raise argparse.ArgumentTypeError(f"{text!r} is {'a directory' if p.is_dir() else 'not a file'}; "
                                         "pass the path of an existing file")
    return p


existing_file = _typed(existing_file, "file", ("/etc", "/nonexistent/x.toml", ""))


def device_id(*, broadcast: bool = False) -> Callable[[str], int]:
    """A Protocol 2.0 device id: 0..252, or also 254 (broadcast) where a command may address every device.
    253 is reserved by the protocol."""
    def parse(text: str) -> int:
        try:
            v = int(text, 0)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an id") from None
        if not (0 <= v <= 252 or (broadcast and v == 254)):
            raise argparse.ArgumentTypeError(f"id {v} is not a device id: use 0..252"
                                             + (" or 254 (broadcast)" if broadcast else ""))
        return v

    return _typed(parse, "id", ("253", "300", "-3", "x", *(() if broadcast else ("254",))))


class OutputDirError(OSError):
    """A directory the command must write into is not writable (checked before any work)."""


def check_writable_dir(path: str | Path, option: str = "--save") -> Path:
    """Create `path` if needed and prove a file can be written there; OutputDirError (one line) if not."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputDirError(f"{option} {p}: exists and is not a directory; pass a directory")
    try:
        p.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".cal-write-check-", dir=p)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise OutputDirError(f"{option} {p}: cannot write there ({e.strerror or e}); pass a writable "
                             "directory") from None
    return p


def writable_dir(option: str) -> Callable[[str], Path]:
    """An argparse type: a directory that exists or can be made, and can be written."""
    def parse(text: str) -> Path:
        try:
            return check_writable_dir(text, option)
        except OutputDirError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    return _typed(parse, "directory", ("/proc/cal-robot-out", "/etc/hostname"))
