"""de Jong's MNIST stroke sequences: alignment with the MNIST test images."""

from __future__ import annotations

import io
import tarfile

import numpy as np

from trainer.data import mnist
from trainer.data.paths import resolve_data_dir
from trainer.data.strokes_mnist import load_sequences, load_strokes, sequence_to_strokes


def _points_txt(n: int) -> list[np.ndarray]:
    sample = resolve_data_dir() / "mnist-stroke-sequences" / "test-sequences-sample.tar.gz"
    with tarfile.open(sample, "r:gz") as tf:
        text = tf.extractfile(f"sequences/testimg-{n}-points.txt").read().decode()
    strokes, cur = [], []
    for line in io.StringIO(text).read().splitlines()[1:]:
        x, y = (int(v) for v in line.split(","))
        if x < 0:
            if cur:
                strokes.append(np.array(cur, float))
            cur = []
        else:
            cur.append((x, y))
    return strokes


def test_labels_and_shapes_match_mnist() -> None:
    seqs, labels = load_sequences("test")
    assert seqs.shape == (10000, 117, 4) and seqs.dtype == np.int8
    np.testing.assert_array_equal(labels, mnist.load_images()[1])


def test_strokes_equal_the_original_points_files() -> None:
    for n in (0, 3, 4, 8):  # digits 7, 0, 4, 5 (4 and 5 have several strokes)
        got = load_strokes(n)
        want = _points_txt(n)
        assert len(got) == len(want)
        for g, w in zip(got, want, strict=True):
            np.testing.assert_array_equal(g, w + 0.5)  # pixel centres in the paper frame


def test_traced_points_lie_on_the_ink_of_their_own_image() -> None:
    seqs, _ = load_sequences("test")
    images = mnist.load_images()[0]
    idx = np.random.default_rng(0).choice(10000, 500, replace=False)

    def on_ink(pairing: np.ndarray) -> float:
        hits = total = 0
        for i, j in zip(idx, pairing, strict=True):
            pts = np.clip(np.vstack(sequence_to_strokes(seqs[i])) - 0.5, 0, 27).astype(int)
            hits += int((images[j][pts[:, 1], pts[:, 0]] > 0).sum())
            total += len(pts)
        return hits / total

    assert on_ink(idx) > 0.9  # README: 94.4% over the whole test set
    assert on_ink(np.roll(idx, 1)) < 0.65  # and ~50% against other images
