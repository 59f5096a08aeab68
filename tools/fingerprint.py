"""Fingerprint of what the trainer and the shipped models produce, to show a refactor changed nothing.

    python -m tools.fingerprint OUT.npz                 # write the fingerprint of this checkout
    python -m tools.fingerprint --compare A.npz B.npz   # exit 0 iff bit-identical, else name what differs

The fingerprint holds the trajectories and images of SAMPLES samples (seed 0) of every shipped model
(runtime/models) written through the simulated writer (trainer/evaluate/sampling.py), and the final
weights and noise statistics of three quick-scale fits (tiny swarm, few generations): the paper's
recipe for digit 3 and the shipped recipe for 4 (k = 5) and 9 (16 draws). Run it before and after a
change, then compare. It takes about a minute on one core.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

SAMPLES = 20
FITS = {"paper_3": ("paper", 3), "shipped_4": ("shipped", 4), "shipped_9": ("shipped", 9)}


def fingerprint() -> dict[str, np.ndarray]:
    from runtime.policy import DEFAULT_MODELS_DIR, load_policy
    from trainer.checkpoint import safe_torch_load
    from trainer.evaluate.sampling import write_sim
    from trainer.fit import fit, quick
    from trainer.recipe import load_recipe

    out: dict[str, np.ndarray] = {}
    for d in range(10):
        w = write_sim(load_policy(DEFAULT_MODELS_DIR, d), SAMPLES, 0)
        out[f"traj_{d}"], out[f"images_{d}"] = w.traj, w.images
    for name, (recipe, d) in FITS.items():
        cfg = replace(quick(load_recipe(recipe, d)), progress=False)
        with tempfile.TemporaryDirectory() as tmp:
            fit(cfg, Path(tmp), plots=False)
            res = safe_torch_load(Path(tmp) / f"digit_{d}" / "result.pt")
        st = res["stats"]
        out[f"weights_{name}"] = res["particle"].numpy()
        out[f"stats_{name}"] = np.array(st["h0_mean"] + st["h0_std"] + st["point_std"])
    return out


def differences(a: dict, b: dict) -> list[str]:
    keys = sorted(set(a) | set(b))
    return [k for k in keys if k not in a or k not in b or a[k].shape != b[k].shape or a[k].tobytes() != b[k].tobytes()]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="fingerprint", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", nargs="?", type=Path, help="write the fingerprint here (.npz)")
    ap.add_argument("--compare", nargs=2, type=Path, metavar=("A", "B"))
    args = ap.parse_args(argv)
    if args.compare:
        try:
            a, b = (dict(np.load(p)) for p in args.compare)
        except (OSError, ValueError) as e:
            print(f"error: cannot read a fingerprint ({e})", file=sys.stderr)
            return 2
        diff = differences(a, b)
        print(f"bit-identical ({len(a)} arrays)" if not diff else f"DIFFERENT: {', '.join(diff)}")
        return 1 if diff else 0
    if args.out is None:
        ap.error("give OUT.npz or --compare A B")
    fp = fingerprint()
    np.savez(args.out, **fp)
    for k, v in fp.items():
        print(f"{k}: {hashlib.sha256(v.tobytes()).hexdigest()[:16]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
