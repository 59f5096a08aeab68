"""The bad-input table: every checkable option of every cal-* command, fed its bad values.

The cases are generated from the argparse parsers themselves (subcommands included): an option with
`choices` gets a value outside them, one typed with a firmware_proto.argtypes checker gets that
checker's `.bad` values, a plain int or float gets what argparse refuses. Each case runs the
command's `main()` in this process and must end with a non-zero exit and exactly one line on stderr
(no traceback). A parse error happens before anything is opened, so nothing moves and nothing is
written. Options that take free text (ports, paths, names) are listed as such: they are checked
where they are used (tests/test_runtime_faults.py and the tests of each command).

  python -m tools.bad_inputs            # the table of docs/reliability.md (markdown), then a summary line
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from importlib import import_module

# command -> module with build_parser() and main(argv)
COMMANDS = {"cal-runtime": "runtime.cli", "cal-hil": "hil_sim.cli", "cal-proto": "tools.cal_proto.cli",
            "cal-train": "trainer.cli", "cal-eval": "trainer.evaluate.cli"}
PLAIN_BAD = {int: ("x", "1.5", ""), float: ("x", "")}


@dataclass(frozen=True)
class Case:
    command: str
    argv: tuple[str, ...]
    option: str
    value: str


def _bad_values(action: argparse.Action) -> tuple[str, ...]:
    if action.choices is not None and not isinstance(action, argparse._SubParsersAction):
        return ("no-such-choice",)
    bad = getattr(action.type, "bad", None)
    if bad is not None:
        return tuple(bad)
    if getattr(action.type, "__name__", "") == "int_auto":  # link_backends' decimal-or-hex integer
        return PLAIN_BAD[int][:2]
    if getattr(action.type, "__name__", "") == "_positive_float":  # cal-proto's durations and rates
        return ("x", "0", "-1", "nan")
    return PLAIN_BAD.get(action.type, ())


def _walk(parser: argparse.ArgumentParser, prefix: tuple[str, ...]
          ) -> Iterator[tuple[tuple[str, ...], argparse.Action, list]]:
    positionals = [a for a in parser._actions
                   if not a.option_strings and not isinstance(a, argparse._SubParsersAction)]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _walk(sub, (*prefix, name))
        elif action.nargs != 0:
            yield prefix, action, positionals


def cases(commands: dict[str, str] = COMMANDS) -> Iterator[Case | tuple[str, str, str]]:
    """Every case; options with no checkable bad value come back as (command, subcommand path, option)."""
    for command, module in commands.items():
        parser = import_module(module).build_parser()
        for prefix, action, positionals in _walk(parser, ()):
            name = action.option_strings[0] if action.option_strings else action.dest
            bad = _bad_values(action)
            if not bad:
                yield command, " ".join(prefix), name
                continue
            for value in bad:
                if action.option_strings:
                    argv = (*prefix, f"{name}={value}" if value.startswith("-") else name, *(
                        () if value.startswith("-") else (value,)))
                else:  # a positional: the others get a harmless placeholder
                    argv = (*prefix, *(value if p is action else "1" for p in positionals))
                yield Case(command, argv, " ".join((*prefix, name)), value)


def run(case: Case) -> tuple[int, str]:
    """(exit status, stderr) of the command's main() on the case's argv."""
    main: Callable[[list[str]], int] = import_module(COMMANDS[case.command]).main
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            rc = main(list(case.argv))
        except SystemExit as e:
            rc = e.code if isinstance(e.code, int) else 1
    return int(rc or 0), err.getvalue()


def verdict(rc: int, err: str) -> str | None:
    """None when the case behaved (non-zero exit, one line on stderr, no traceback), else why not."""
    lines = [ln for ln in err.splitlines() if ln.strip()]
    if rc == 0:
        return "exit status 0"
    if "Traceback" in err:
        return "traceback"
    if len(lines) != 1:
        return f"{len(lines)} lines on stderr"
    return None


def main(argv: list[str] | None = None) -> int:
    argparse.ArgumentParser(prog="bad_inputs", description=__doc__).parse_args(argv)
    bad = n = 0
    free: list[str] = []
    print("| command | option | bad value | exit | stderr (one line) |\n| --- | --- | --- | --- | --- |")
    for c in cases():
        if not isinstance(c, Case):
            free.append(f"{c[0]} {c[1]} {c[2]}".replace("  ", " "))
            continue
        rc, err = run(c)
        why = verdict(rc, err)
        n += 1
        bad += why is not None
        line = err.strip().splitlines()[-1] if err.strip() else ""
        print(f"| {c.command} | `{c.option}` | `{c.value or '(empty)'}` | {rc} | {why or ''}{' ' if why else ''}"
              f"{line.replace('|', '/')[:140]} |")
    print(f"\nfree-text options (checked where used): {', '.join(free)}")
    print(f"cases={n} misbehaved={bad}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
