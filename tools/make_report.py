"""Ablation / option comparison tables from several cal-eval result directories.

    python -m tools.make_report --variant NAME=EVAL_DIR [--variant ...] [--out FILE] [--append FILE]

Each EVAL_DIR holds a results.json written by cal-eval. One table row per variant (means over its
digits), then per-digit recognisability and human direction, so every choice is judged by numbers.
For the committed report, the variants and their numbers are listed in report/ablations.json and
cal-eval appends their tables to report/README.md itself (trainer/evaluate/ablations.py).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from firmware_proto.atomic import atomic_write_text
from trainer.evaluate.ablations import load, render


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="make_report", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variant", action="append", required=True, metavar="NAME=DIR")
    ap.add_argument("--title", default="Options and ablations")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--append", type=Path, default=None, help="append the section to this markdown file")
    args = ap.parse_args(argv)
    try:
        variants = []
        for v in args.variant:
            if "=" not in v:
                raise ValueError(f"--variant takes NAME=DIR, got {v!r}")
            name, d = v.rsplit("=", 1)
            variants.append((name, load(Path(d))))
    except (ValueError, FileNotFoundError, json.JSONDecodeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    text = render(variants, args.title)
    if args.out:
        atomic_write_text(args.out, text)
    if args.append:
        old = args.append.read_text() if args.append.is_file() else ""
        atomic_write_text(args.append, old.rstrip("\n") + "\n\n" + text)
    if not args.out and not args.append:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
