"""Normalisation into the MNIST frame: trajectories land on the ink of the mean MNIST image of their digit."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_proto.profile import load_profile
from trainer.data.labels import load_labels
from trainer.data.mnist import mean_image
from trainer.data.normalize import MNIST_COM, MNIST_STROKE_WIDTH_PX, normalize_strokes
from trainer.data.pendigits import load_pendigits
from trainer.data.render import centre_of_mass, render_points, render_strokes


@pytest.fixture(scope="module")
def unit_means() -> np.ndarray:
    m = np.stack([mean_image(d).ravel() for d in range(10)])
    return m / np.linalg.norm(m, axis=1, keepdims=True)


def _cosines(img: np.ndarray, unit_means: np.ndarray) -> np.ndarray:
    v = img.ravel()
    return unit_means @ (v / np.linalg.norm(v))


def test_placement_is_mnist_like() -> None:
    samples = load_pendigits()
    for s in samples[::500]:
        img = render_strokes(normalize_strokes(s.strokes), MNIST_STROKE_WIDTH_PX)
        cx, cy = centre_of_mass(img)
        assert abs(cx - MNIST_COM[0]) < 0.15 and abs(cy - MNIST_COM[1]) < 0.15
        rows, cols = np.flatnonzero(img.any(axis=1)), np.flatnonzero(img.any(axis=0))
        span = max(rows[-1] - rows[0], cols[-1] - cols[0]) + 1
        assert 20 <= span <= 21  # ink spans the 20 px box (plus a partly covered edge pixel)


def test_pen_digits_samples_overlap_their_digits_mean_image(unit_means: np.ndarray) -> None:
    # Measured (seed 0, 10 samples per digit): mean cosine 0.737, nearest-mean-image accuracy 0.72.
    # The control, centre of mass placed 2 px off, drops to about 0.54 / 0.26.
    rng = np.random.default_rng(0)
    samples = load_pendigits()
    own, off, hits, off_hits = [], [], 0, 0
    for d in range(10):
        for i in rng.choice([s.index for s in samples if s.label == d], 10, replace=False):
            strokes = normalize_strokes(samples[i].strokes)
            c = _cosines(render_strokes(strokes, MNIST_STROKE_WIDTH_PX), unit_means)
            moved = [s - 2.0 for s in strokes]
            c_off = _cosines(render_strokes(moved, MNIST_STROKE_WIDTH_PX), unit_means)
            own.append(c[d])
            off.append(c_off[d])
            hits += int(np.argmax(c) == d)
            off_hits += int(np.argmax(c_off) == d)
    n = len(own)
    assert np.mean(own) > 0.68 and hits / n > 0.55
    assert np.mean(off) < np.mean(own) - 0.1 and off_hits / n < hits / n - 0.2


def test_labels_lie_on_the_ink_of_their_digits_mean_image(unit_means: np.ndarray) -> None:
    # Measured on the 50 labels (seed 0): mean cosine 0.75 (min 0.58), nearest-mean accuracy 0.74,
    # 97% of the label's ink on pixels where the mean image is >= 0.1. Shifted 2 px: cosine 0.53.
    pen = load_profile().pen
    own, on_mask, hits, shifted = [], [], 0, []
    for d in range(10):
        mean = mean_image(d)
        for q in load_labels(d):
            img = render_points(q, pen.width_px)
            c = _cosines(img, unit_means)
            own.append(c[d])
            hits += int(np.argmax(c) == d)
            on_mask.append(float((img * (mean >= 0.1)).sum() / img.sum()))
            moved = q.copy()
            moved[:, :2] += 2.0
            shifted.append(_cosines(render_points(moved, pen.width_px), unit_means)[d])
    assert np.mean(own) > 0.7 and min(own) > 0.5
    assert hits / len(own) >= 0.6
    assert np.mean(on_mask) > 0.9
    assert np.mean(shifted) < np.mean(own) - 0.1
