"""cal-train data: draw the five labels of a digit over its mean MNIST image."""

from __future__ import annotations

import argparse
import sys

from .paths import DATA_DIR_HELP, DataError


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser("data", help="draw a digit's five labels over its mean MNIST image",
                              description=__doc__)
    p.add_argument("--digit", type=int, required=True, choices=range(10), metavar="D", help="digit 0..9")
    p.add_argument("--out", required=True, help="PNG file to write")
    p.add_argument("--data-dir", default=None, help=DATA_DIR_HELP)
    p.add_argument("--k", type=int, default=None, help="points per label (default: the digit spec's k)")
    p.add_argument("--seed", type=int, default=0, help="seed of the label derivation")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from firmware_proto.profile import load_profile

    from .labels import label_set
    from .mnist import mean_image
    from .plot import plot_labels

    try:
        ls = label_set(args.digit, k=args.k, data_dir=args.data_dir, seed=args.seed)
        background = mean_image(args.digit, data_dir=args.data_dir)
    except (DataError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    captions = [f"writer {w}, rms {e:.2f} px" for w, e in zip(ls.writers, ls.rms_px, strict=True)]
    title = (f"digit {ls.digit}: five labels, k={ls.k} ({ls.strokes}-stroke group, {ls.group_size} samples); "
             "dashed = pen up")
    try:
        out = plot_labels(ls.points, background, args.out, load_profile().pen.contact_z, title, captions)
    except OSError as e:
        print(f"error: cannot write {args.out}: {e}", file=sys.stderr)
        return 1
    print(out)
    return 0
