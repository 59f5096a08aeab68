"""The second judge: a LeNet trained with pen-like augmentation, ``python -m trainer.evaluate.pen_classifier``.

cal-eval's own LeNet learns MNIST's brush (soft, varying strokes); a writer could exploit what that one
network happens to accept. This one sees the same t10k training images (never the evaluation set), half
of them re-drawn as a pen would draw them: the ink's skeleton (scikit-image) inked again with one
constant width drawn per image (1.4-3.4 px, coverage by distance to the skeleton), on top of the
shared affine / thickness augmentation, with another seed. Writes trainer/weights/pen_classifier.pt
and its accuracy on the evaluation set into trainer/weights/pen_classifier.json.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch

from firmware_proto.atomic import atomic_write_text

from . import classifier as C
from . import splits

PEN_WEIGHTS = C.WEIGHTS_DIR / "pen_classifier.pt"
PEN_INFO = C.WEIGHTS_DIR / "pen_classifier.json"
WIDTH_PX = (1.4, 3.4)


def pen_redraw(images: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """[n, 28, 28] in 0..1 -> the same digits' skeletons inked with a constant random width each."""
    from scipy.ndimage import distance_transform_edt
    from skimage.morphology import skeletonize

    out = np.zeros_like(images, dtype=np.float32)
    for i, im in enumerate(images):
        sk = skeletonize(im > 0.35)
        if not sk.any():
            out[i] = im
            continue
        d = distance_transform_edt(~sk)
        w = rng.uniform(*WIDTH_PX)
        out[i] = np.clip(w / 2 - d + 0.5, 0.0, 1.0)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="pen_classifier", description=__doc__.splitlines()[0])
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    tr_x, tr_y = splits.images_at(splits.classifier_train_indices())
    half = rng.random(len(tr_x)) < 0.5
    x = tr_x.copy()
    x[half] = pen_redraw(tr_x[half], rng)
    net = C.train_classifier(x, tr_y, epochs=args.epochs, seed=args.seed)
    C.save_weights(net, PEN_WEIGHTS)
    ev_x, ev_y = splits.images_at(splits.all_eval_indices())
    out = {"train_images": int(len(tr_y)), "pen_redrawn": int(half.sum()), "eval_images": int(len(ev_y)),
           "eval_accuracy": C.accuracy(net, ev_x, ev_y),
           "eval_accuracy_pen_redrawn": C.accuracy(net, pen_redraw(ev_x, np.random.default_rng(99)), ev_y),
           "epochs": args.epochs, "seed": args.seed, "width_px": list(WIDTH_PX)}
    atomic_write_text(PEN_INFO, json.dumps(out, indent=1) + "\n")
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
