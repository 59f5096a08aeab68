"""Compute every metric of one evaluation run (docs/evaluation.md has the definitions)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from . import classifier as C
from . import human, splits
from . import metrics as M
from .order import writing_order
from .sampling import Written

REFERENCE_SSIM_MAX = 300  # references per written image for the pairwise metrics (all eval images by default)


def image_quality(written: np.ndarray, ref: np.ndarray, net: C.LeNet) -> dict:
    """Table II metrics of a written set against a reference set (both [n,28,28] in 0..1)."""
    fw, fr = C.run(net, written, "features"), C.run(net, ref, "features")
    mw, mr = C.run(net, written, "midlayer"), C.run(net, ref, "midlayer")
    mse = M.pairwise_mse(written, ref)
    out = {
        "fid": M.frechet_distance(fw, fr) if len(fw) >= 2 else None,  # FID needs two samples
        "mae": M.summarise_pairs(M.pairwise_mae(written, ref), higher_is_better=False),
        "psnr": M.summarise_pairs(M.psnr_from_mse(mse), higher_is_better=True),
        "ssim": M.summarise_pairs(M.pairwise_ssim(written, ref[:REFERENCE_SSIM_MAX]), higher_is_better=True),
        "perloss": M.summarise_pairs(M.pairwise_l1(mw, mr), higher_is_better=False),
    }
    return out


def digit_metrics(w: Written, net: C.LeNet, net200: C.LeNet, with_order: bool = True,
                  net_pen: C.LeNet | None = None) -> dict:
    ref = splits.eval_images(w.digit)
    pred = C.predict(net, w.images)
    pred200 = C.predict(net200, w.images)
    out = {
        "digit": w.digit, "through": w.through, "samples": int(len(w.images)), "references": int(len(ref)),
        "recognisability": float((pred == w.digit).mean()),
        "read_as": {int(v): int(c) for v, c in zip(*np.unique(pred, return_counts=True), strict=True)},
        "gan_test": float((pred200 == w.digit).mean()),
        "quality": image_quality(w.images, ref, net),
        "diversity": M.diversity(w.images),
        "ink_mean": float(w.images.mean()),
    }
    if net_pen is not None:  # the second judge (trainer/evaluate/pen_classifier.py)
        out["recognisability_pen"] = float((C.predict(net_pen, w.images) == w.digit).mean())
    if with_order:
        out["order"] = writing_order(w.traj, w.digit, w.contact_z, curve=w.curve)
        out["order"]["writers"] = human.writer_figures(w.digit)
        out["curvature"] = {**human.written_turning(w.traj, w.contact_z, w.curve),
                            "humans": human.human_turning(w.digit)}
    return out


def real_baseline(digit: int, net: C.LeNet, weights_path=C.MAIN_WEIGHTS) -> dict:
    """The same metrics for the paper's 200 real training images against the evaluation images:
    what a writer indistinguishable from MNIST would score (context for every number). Cached in the
    data cache, keyed by the classifier weights and the split settings."""
    import hashlib
    import json

    from trainer.data.paths import atomic_write_bytes, cache_dir

    key = hashlib.sha256(Path(weights_path).read_bytes()).hexdigest()[:16]
    tag = f"v2-{key}-{splits.EVAL_PER_DIGIT}-{splits.EVAL_SEED}-{splits.WRITER_SPLIT_SEED}-{digit}"
    cache = cache_dir() / f"eval_real_baseline_{tag}.json"
    if cache.is_file():
        return json.loads(cache.read_text())
    real = splits.writer_train_images(digit)
    out = {"quality": image_quality(real, splits.eval_images(digit), net), "diversity": M.diversity(real)}
    atomic_write_bytes(cache, json.dumps(out).encode())
    return out


def gan_train(written: dict[int, np.ndarray], epochs: int = 10, seed: int = 0) -> dict:
    """Shmelkov et al. 2018 GAN-train: a fresh LeNet trained on the written images only, tested on the
    real evaluation images of the same digits (accuracy; high = the written set covers real variety)."""
    digits = sorted(written)
    if len(digits) < 2:
        return {"accuracy": None, "why": "needs at least two digits"}
    x = np.concatenate([written[d] for d in digits])
    y = np.concatenate([np.full(len(written[d]), d) for d in digits])
    with torch.random.fork_rng():
        net = C.train_classifier(x, y, epochs=epochs, seed=seed, do_augment=False)
    ex = np.concatenate([splits.eval_images(d) for d in digits])
    ey = np.concatenate([np.full(splits.EVAL_PER_DIGIT, d) for d in digits])
    pred = C.predict(net, ex)
    # restricted to the digits evaluated: logits of other classes are never trained as positives
    per = {int(d): float((pred[ey == d] == d).mean()) for d in digits}
    return {"accuracy": float((pred == ey).mean()), "per_digit": per, "digits": digits, "epochs": epochs,
            "train_images": int(len(y))}
