"""Which MNIST t10k images the evaluation scores against, and which the classifiers may learn from.

Only the 10k test split of MNIST exists here. Per digit, the trainer's seeded 200-image training
split (``training_split_indices(digit, 200, 0)``) is the writer's data; from the held-out rest we draw
``EVAL_PER_DIGIT`` images (seeded, independent of everything else) as the *evaluation set*: every
quality metric compares written digits with these images only. The shipped classifier is trained on
all other t10k images (the writer's 200 included) and its test accuracy is measured on the evaluation
set, so the classifier never saw an image the metrics score against.
"""

from __future__ import annotations

import os

import numpy as np

from trainer.data import mnist

EVAL_PER_DIGIT = 300
EVAL_SEED = 7  # independent of the trainer's split seed (0)
WRITER_TRAIN_N = 200
WRITER_SPLIT_SEED = 0


def eval_indices(digit: int, data_dir: str | os.PathLike[str] | None = None) -> np.ndarray:
    """t10k indices of the evaluation images of ``digit`` (sorted, EVAL_PER_DIGIT of them)."""
    _, heldout = mnist.training_split_indices(digit, WRITER_TRAIN_N, WRITER_SPLIT_SEED, data_dir)
    perm = np.random.default_rng([EVAL_SEED, int(digit)]).permutation(heldout.size)
    return np.sort(heldout[perm[:EVAL_PER_DIGIT]])


def writer_train_indices(digit: int, data_dir: str | os.PathLike[str] | None = None) -> np.ndarray:
    """t10k indices of the paper's 200 training images of ``digit`` (the trainer's split)."""
    tr, _ = mnist.training_split_indices(digit, WRITER_TRAIN_N, WRITER_SPLIT_SEED, data_dir)
    return tr


def all_eval_indices(data_dir: str | os.PathLike[str] | None = None) -> np.ndarray:
    return np.sort(np.concatenate([eval_indices(d, data_dir) for d in range(10)]))


def classifier_train_indices(data_dir: str | os.PathLike[str] | None = None) -> np.ndarray:
    """Every t10k index that is not an evaluation image."""
    _, labels = mnist.load_images("t10k", data_dir)
    mask = np.ones(labels.size, bool)
    mask[all_eval_indices(data_dir)] = False
    return np.flatnonzero(mask)


def images_at(idx: np.ndarray, data_dir: str | os.PathLike[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(float32 [n,28,28] in 0..1, int64 labels [n]) of t10k at ``idx``."""
    images, labels = mnist.load_images("t10k", data_dir)
    return images[idx].astype(np.float32) / 255.0, labels[idx].astype(np.int64)


def eval_images(digit: int, data_dir: str | os.PathLike[str] | None = None) -> np.ndarray:
    return images_at(eval_indices(digit, data_dir), data_dir)[0]


def writer_train_images(digit: int, data_dir: str | os.PathLike[str] | None = None) -> np.ndarray:
    return images_at(writer_train_indices(digit, data_dir), data_dir)[0]
