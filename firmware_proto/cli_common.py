"""What every cal-robot command line shares: the exit codes (one table, shown in each --help), -v / -q, and a
quiet exit when the reader of stdout goes away (`| head`)."""

from __future__ import annotations

import argparse
import contextlib
import os
import sys

# (code, meaning): the one table of exit codes; each CLI's --help shows it (exit_codes_epilog)
EXIT_CODES = (
    (0, "done"),
    (1, "an error the message names (device, link, model, file, a refusal before any motion)"),
    (2, "a usage error (a bad or missing option)"),
    (130, "interrupted (Ctrl-C): pen up, holding, partial record saved"),
    (141, "the reader of stdout went away (`| head`): stopped quietly"),
    (143, "terminated (SIGTERM): as Ctrl-C"),
)
QUIET, NORMAL, VERBOSE = -1, 0, 1


def exit_codes_epilog() -> str:
    return "exit codes:\n" + "\n".join(f"  {code:>3}  {text}" for code, text in EXIT_CODES)


def add_verbosity(ap: argparse.ArgumentParser) -> None:
    g = ap.add_mutually_exclusive_group()
    g.add_argument("-v", "--verbose", action="store_const", dest="verbosity", const=VERBOSE, default=NORMAL,
                   help="say more (each point of a written sample)")
    g.add_argument("-q", "--quiet", action="store_const", dest="verbosity", const=QUIET,
                   help="errors and warnings only (and --json output)")


def closed_pipe() -> int:
    """After a BrokenPipeError on stdout: point stdout at /dev/null (so the interpreter's final flush is
    silent too) and return 141, what a shell reports for a writer killed by SIGPIPE."""
    with contextlib.suppress(OSError, ValueError):  # stdout already closed or not a real file
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 141
