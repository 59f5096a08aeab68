"""The `fit` and `export` subcommands of cal-train (registered by trainer/cli.py)."""

from __future__ import annotations

import argparse
import sys
import types
from pathlib import Path

from firmware_proto.argtypes import integer

from .data.paths import DATA_DIR_HELP

# No torch at import: `cal-train --help` and `cal-train data` build this parser too (tests/test_train_cli.py).

DEFAULT_RUNS = "runs"
DEFAULT_MODELS = str(Path(__file__).resolve().parents[1] / "runtime" / "models")


def _one_line_error(self: argparse.ArgumentParser, message: str) -> None:
    print(f"error: {self.prog}: {message}", file=sys.stderr)
    sys.exit(2)


def _which_digits(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--digit", type=integer(0, 9), help="the digit 0..9")
    g.add_argument("--all", action="store_true", help="all ten digits, one after another")


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Register `fit` and `export` on cal-train's subcommand table."""
    p = sub.add_parser("fit", help="train the GRU generator of a digit with CSO, by a recipe (default: the paper's)")
    p.error = types.MethodType(_one_line_error, p)
    _which_digits(p)
    p.add_argument("--recipe", default="paper",
                   help="a recipe in trainer/recipes/ (paper, shipped) or a path to a .toml (default paper)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="override one recipe key, after the recipe's per-digit table: particles=50, "
                        "fitness.alpha=0.4, vae.epochs=20 (repeatable; the keys are documented in trainer/fit.py)")
    p.add_argument("--seed", type=integer(0, 2**32 - 1), help="seed of the whole run (the same as --set seed=S)")
    p.add_argument("--quick", action="store_true",
                   help="tiny smoke-test scale (seconds), applied after the recipe and before --set")
    p.add_argument("--out", default=DEFAULT_RUNS, help="runs directory; the run goes to OUT/digit_D (default runs)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in OUT/digit_D from its checkpoint (with --all: digits without one start)")
    p.add_argument("--data-dir", help=DATA_DIR_HELP)
    p.add_argument("--threads", type=integer(1, 1024), help="CPU threads (default 1; results do not depend on it)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_fit)

    e = sub.add_parser("export", help="export trained runs to ONNX models for the runtime")
    e.error = types.MethodType(_one_line_error, e)
    e.add_argument("--onnx", action="store_true", required=True, help="write ONNX (the only format)")
    _which_digits(e)
    e.add_argument("--runs", default=DEFAULT_RUNS, help="runs directory written by `fit` (default runs)")
    e.add_argument("--out", default=DEFAULT_MODELS, help="models directory (default runtime/models)")
    e.set_defaults(func=cmd_export)


def build_config(args: argparse.Namespace, digit: int):
    """The TrainConfig of one digit: the recipe, then --quick's scale, then --seed/--threads and --set."""
    from .fit import quick
    from .recipe import apply_sets, load_recipe

    cfg = load_recipe(args.recipe, digit)
    if args.quick:
        cfg = quick(cfg)
    sets = [f"seed={args.seed}"] * (args.seed is not None) + [f"threads={args.threads}"] * (args.threads is not None)
    sets += ["progress=false"] * args.no_progress + list(args.sets)
    return apply_sets(cfg, sets)


def cmd_fit(args: argparse.Namespace) -> int:
    from .data.paths import DataError
    from .fit import FitError, fit, run_dir

    digits = range(10) if args.all else [args.digit]
    try:
        for d in digits:
            cfg = build_config(args, d)
            resume = args.resume
            if resume and args.all and not (run_dir(Path(args.out), d) / "checkpoint.pt").exists():
                resume = False  # --all --resume: continue the digits that have a checkpoint, start the others
            s = fit(cfg, Path(args.out), resume=resume, data_dir=args.data_dir)
            print(f"digit {d}: fitness {s['fitness_validation']:.4f} (validation), {s['generations_done']} generations "
                  f"in {s['elapsed_s']:.1f} s -> {Path(args.out) / f'digit_{d}'}")
    except (FitError, DataError, ValueError, OSError) as e:  # RecipeError is a ValueError
        print(f"error: {_one_line(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted; continue with the same command plus --resume", file=sys.stderr)
        return 130
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from .export import ExportError, export_digit

    digits = range(10) if args.all else [args.digit]
    try:
        for d in digits:
            path = export_digit(Path(args.runs), d, Path(args.out))
            print(f"digit {d}: wrote {path}")
    except (ExportError, ValueError, OSError) as e:
        print(f"error: {_one_line(e)}", file=sys.stderr)
        return 2
    return 0


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__
