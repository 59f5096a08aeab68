"""Quick check of a models directory: recognisability, stroke counts and pixel variance per digit.

    python -m tools.recognise MODELS_DIR [--digits 3 5 8] [--samples 100] [--seed 0] [--h0]

The fast inner loop used while choosing training options (cal-eval is the full measurement): each
digit's model writes `--samples` digits through the simulated writer (trainer/evaluate/sampling.py)
and the shipped evaluation LeNet reads them. One line per digit.

`--h0` adds a line on what the h0 noise chooses: the correlation of its first two standardised
coordinates with the written digit's slant and log width (init_affine aims for both), and, for a
model with an h0 bank (h0_source=sample), whether a digit written from training image j's posterior
resembles image j more than the other training images (mean cosine, own vs others).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

BANK_ROWS = 40  # training images probed by the own-vs-others check
PER_ROW = 10  # digits written from each


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="recognise", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("models", type=Path)
    ap.add_argument("--digits", type=int, nargs="+", default=list(range(10)))
    ap.add_argument("--samples", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--h0", action="store_true", help="also measure what the h0 noise chooses (see above)")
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
            if args.h0:
                print(f"digit {d}: {h0_effect(pol, args.samples, args.seed)}", flush=True)
    except (ModelError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


def h0_effect(pol, n: int, seed: int) -> str:
    """One line: corr(eps_0, slant), corr(eps_1, log width), and for a bank model own-vs-others cosine."""
    from runtime.digits import HIDDEN
    from trainer.evaluate.sampling import write_sim
    from trainer.seed_labels import shape_moments

    rng = np.random.default_rng([seed, pol.digit, 2])
    eps = rng.standard_normal((n, HIDDEN)).astype(np.float32)
    if pol.info.h0_bank is not None:  # each sample from a random training image's posterior
        bm, bs = pol.info.h0_bank
        j = rng.integers(bm.shape[0], size=n)
        mean, std = bm[j], bs[j]
    else:
        mean, std = pol.info.h0_mean[None], pol.info.h0_std[None]
    w = write_sim(pol, n, seed, hidden=list((mean + std * eps)[:, None, :]))
    shear, width = shape_moments(w.images)
    out = (f"corr(eps_0, slant)={np.corrcoef(eps[:, 0], shear)[0, 1]:.2f} "
           f"corr(eps_1, log width)={np.corrcoef(eps[:, 1], np.log(np.maximum(width, 1e-3)))[0, 1]:.2f} "
           f"slant std={shear.std():.3f} log width std={np.log(np.maximum(width, 1e-3)).std():.3f}")
    if pol.info.h0_bank is None:
        return out
    from trainer.data.mnist import training_split

    cfg = json.loads(pol.info.raw.get("train_config", "{}"))
    train, _ = training_split(pol.digit, n=int(cfg.get("n_train", 200)), seed=int(cfg.get("data_seed", 0)))
    x = train.reshape(len(train), -1)[:BANK_ROWS]
    bm, _ = pol.info.h0_bank
    own, other = [], []
    for r in range(min(BANK_ROWS, bm.shape[0])):  # h0 = image r's posterior mean, the point noise as usual
        imgs = write_sim(pol, PER_ROW, seed + r, hidden=[bm[r][None].copy() for _ in range(PER_ROW)]).images
        imgs = imgs.reshape(PER_ROW, -1)
        cos = (imgs @ x.T) / (np.linalg.norm(imgs, axis=1)[:, None] * np.linalg.norm(x, axis=1)[None] + 1e-8)
        own.append(cos[:, r].mean())
        other.append(np.delete(cos, r, axis=1).mean())
    return out + f" cosine to its own training image={np.mean(own):.3f}, to the others={np.mean(other):.3f}"


if __name__ == "__main__":
    sys.exit(main())
