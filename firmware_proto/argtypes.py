"""Command-line values checked where they are parsed: one line naming the option and what to type.

Every cal-* command builds its parser from `Parser` (argparse, but an error is one line, not the
usage block) and types its number and path options with the checkers here. Each checker carries
`.bad`: values it must refuse, which tests/test_bad_inputs.py feeds to every option of every
command (the bad-input table of docs/reliability.md is generated from the parsers the same way).
"""

from __future__ import annotations

import argparse
import math
import sys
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

    return _typed(parse, "integer", (f"{lo - 1}", f"{hi + 1}", "1.5", "nan", *COMMON_BAD))


def existing_file(text: str) -> Path:
    """A path to a readable file (not a directory)."""
    p = Path(text)
    if not p.is_file():
        raise argparse.ArgumentTypeError(f"{text!r} is {'a directory' if p.is_dir() else 'not a file'}; "
                                         "pass the path of an existing file")
    return p


existing_file = _typed(existing_file, "file", ("/etc", "/nonexistent/x.toml", ""))


def stderr_line(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)
