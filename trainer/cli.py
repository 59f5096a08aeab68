"""cal-train: data inspection, CSO training and ONNX export."""

from __future__ import annotations

import argparse
import sys

from firmware_proto.argtypes import Parser
from firmware_proto.cli_common import exit_codes_epilog


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="cal-train", description=__doc__, epilog=exit_codes_epilog(),
                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", metavar="COMMAND")
    from trainer.data.cli import add_parser as add_data_parser

    add_data_parser(sub)
    from trainer.train_cli import add_parsers as add_train_parsers

    add_train_parsers(sub)
    from trainer.sweep.cli import add_parser as add_sweep_parser

    add_sweep_parser(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.cmd is None:
        ap.print_help()
        return 2
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
