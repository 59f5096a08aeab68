"""Train and ship the evaluation classifiers: ``python -m trainer.evaluate.train_classifier``.

Writes trainer/weights/mnist_classifier.{pt,onnx} (t10k minus the evaluation set) and
trainer/weights/mnist200_classifier.pt (the paper's 200 training images per digit; GAN-test), and
prints both accuracies on the evaluation set (docs/evaluation.md).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch

from . import classifier as C
from . import splits


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="train_classifier", description=__doc__)
    ap.add_argument("--epochs", type=int, default=14)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    ev_x, ev_y = splits.images_at(splits.all_eval_indices())
    tr_x, tr_y = splits.images_at(splits.classifier_train_indices())
    net = C.train_classifier(tr_x, tr_y, epochs=args.epochs, seed=args.seed)
    C.save_weights(net, C.MAIN_WEIGHTS)
    C.export_onnx(net, C.MAIN_ONNX)
    p_idx = np.concatenate([splits.writer_train_indices(d) for d in range(10)])
    p_x, p_y = splits.images_at(p_idx)
    net200 = C.train_classifier(p_x, p_y, epochs=args.epochs * 3, seed=args.seed)
    C.save_weights(net200, C.PAPER200_WEIGHTS)
    out = {"main": {"train_images": int(len(tr_y)), "eval_images": int(len(ev_y)),
                    "eval_accuracy": C.accuracy(net, ev_x, ev_y)},
           "paper200": {"train_images": int(len(p_y)), "eval_accuracy": C.accuracy(net200, ev_x, ev_y)},
           "epochs": args.epochs, "seed": args.seed}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
