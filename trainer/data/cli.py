"""cal-train data: draw the five labels of a digit over its mean MNIST image; `cal-train data fetch`."""

from __future__ import annotations

import argparse
import sys

from firmware_proto.argtypes import integer
from runtime.digits import K_RANGE

from .paths import DATA_DIR_HELP, DataError


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser("data", help="draw a digit's five labels over its mean MNIST image; data fetch",
                              description=__doc__)
    p.add_argument("--digit", type=int, choices=range(10), metavar="D", help="digit 0..9")
    p.add_argument("--out", help="PNG file to write")
    p.add_argument("--data-dir", default=None, help=DATA_DIR_HELP)
    p.add_argument("--k", type=integer(K_RANGE.start, K_RANGE.stop - 1), default=None,
                   help="points per label (default: the digit spec's k)")
    p.add_argument("--seed", type=integer(0, 2**32 - 1), default=0, help="seed of the label derivation")
    p.set_defaults(func=run)
    sub = p.add_subparsers(dest="data_cmd", metavar="fetch")
    f = sub.add_parser("fetch", help="download the data files a data directory lacks (docs/data.md)",
                       description="Download the shipped data files the data directory lacks (an installed package "
                                   "carries none) and, with --full, the training splits that are not shipped; "
                                   "resumable, sha256-verified.")
    f.add_argument("--full", action="store_true", help="also the MNIST train images/labels and de Jong train sequences")
    f.add_argument("--data-dir", default=None, help="where to put them (default: $CAL_DATA_DIR, else the checkout's "
                   "data/, else $XDG_DATA_HOME/cal-robot/data)")
    f.add_argument("--mirror", default=None, metavar="URL",
                   help="fetch <URL>/<path> instead of each file's canonical mirror (a copy of a data directory)")
    f.set_defaults(func=run_fetch)
    return p


def run_fetch(args: argparse.Namespace) -> int:
    from .fetch import fetch, wanted
    from .paths import fetch_target

    target = fetch_target(args.data_dir)
    try:
        written, unavailable = fetch(target, wanted(args.full), mirror=args.mirror)
    except DataError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    for w in written:
        print(f"fetched {w}")
    if unavailable:
        print(f"error: no mirror serves {', '.join(unavailable)} in the shipped form: copy them from a checkout's "
              "data/ or pass --mirror URL of a copy (docs/data.md)", file=sys.stderr)
        return 1
    if not written:
        print(f"all present in {target}")
    return 0


def run(args: argparse.Namespace) -> int:
    if args.digit is None or args.out is None:
        print("error: cal-train data needs --digit D and --out FILE.png (or: cal-train data fetch [--full])",
              file=sys.stderr)
        return 2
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
