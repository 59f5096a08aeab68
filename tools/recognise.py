"""Quick check of a models directory: recognisability, stroke counts and pixel variance per digit.

    python -m tools.recognise MODELS_DIR [--digits 3 5 8] [--samples 100] [--seed 0]

The fast inner loop used while choosing training options (cal-eval is the full measurement): each
digit's model writes `--samples` digits through the simulated writer (trainer/evaluate/sampling.py)
and the shipped evaluation LeNet reads them. One line per digit.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="recognise", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("models", type=Path)
    ap.add_argument("--digits", type=int, nargs="+", default=list(range(10)))
    ap.add_argument("--samples", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    from runtime.policy import ModelError, load_policy
    from trainer.evaluate import classifier as C
    from trainer.evaluate.metrics import diversity
    from trainer.evaluate.order import strokes_from_trajectory
    from trainer.evaluate.sampling import write_sim

    try:
        net = C.load_classifier()
        for d in args.digits:
            pol = load_policy(args.models, d)
            w = write_sim(pol, args.samples, args.seed)
            read = C.predict(net, w.images)
            reads = dict(zip(*(a.tolist() for a in np.unique(read, return_counts=True)), strict=True))
            strokes = [len(strokes_from_trajectory(t, w.contact_z)) for t in w.traj]
            hist = dict(zip(*(a.tolist() for a in np.unique(strokes, return_counts=True)), strict=True))
            print(f"digit {d}: k={w.traj.shape[1]} recognisability={100 * np.mean(read == d):.0f}% read_as={reads} "
                  f"strokes={hist} variance={diversity(w.images)['variance']:.4f}", flush=True)
    except (ModelError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
