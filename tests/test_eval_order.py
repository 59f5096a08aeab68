"""Writing order against the pen-digits writers: DTW correctness, direction, start point, stroke count."""

from __future__ import annotations

import numpy as np
import pytest

from trainer.data.pendigits import load_pendigits
from trainer.evaluate import order as O


def brute_dtw(x: np.ndarray, y: np.ndarray) -> float:
    L = len(x)
    c = np.linalg.norm(x[:, None] - y[None], axis=-1)
    D = np.full((L + 1, L + 1), np.inf)
    D[0, 0] = 0
    for i in range(1, L + 1):
        for j in range(1, L + 1):
            D[i, j] = c[i - 1, j - 1] + min(D[i - 1, j - 1], D[i - 1, j], D[i, j - 1])
    return D[L, L] / (2 * L)


def test_dtw_matches_brute_force_and_is_zero_on_itself():
    rng = np.random.default_rng(0)
    a, b = rng.random((6, 12, 2)), rng.random((6, 12, 2))
    got = O.dtw_many(a, b)
    assert got == pytest.approx([brute_dtw(a[i], b[i]) for i in range(6)], abs=1e-5)
    assert O.dtw_many(a, a) == pytest.approx(0.0, abs=1e-6)


def as_trajectory(sample, contact_z: float = 4.0) -> np.ndarray:
    """A human sample as a trajectory in paper units: a pen-up move to each stroke, then its points inked."""
    rows = []
    for st in sample.strokes:
        st = st / 500 * 28
        rows.append(np.c_[st[:1], [[contact_z + 0.5]]])
        rows.append(np.c_[st, np.full((len(st), 1), 1.0)])
    return np.vstack(rows)


def pad(trajs: list[np.ndarray]) -> np.ndarray:
    k = max(len(t) for t in trajs)
    return np.stack([np.vstack([t, np.repeat(t[-1:], k - len(t), 0)]) for t in trajs])


@pytest.mark.parametrize("digit", [2, 4, 7])
def test_human_samples_are_in_human_direction_and_reversed_are_not(digit):
    humans = [s for s in load_pendigits("tra") if s.label == digit][:8]
    fwd = pad([as_trajectory(s) for s in humans])
    res = O.writing_order(fwd, digit, contact_z=4.0)
    assert res["human_direction"] >= 0.85
    assert res["start_error"] < 0.15
    rev = pad([as_trajectory(s)[::-1] for s in humans])
    # reversed: the inked points are now walked backwards (pen-up rows shift but stay pen-up)
    res_r = O.writing_order(rev, digit, contact_z=4.0)
    assert res_r["human_direction"] <= 0.15
    assert res_r["start_error"] > res["start_error"] + 0.2


def test_stroke_count_follows_pen_lifts():
    one = np.array([[5, 5, 5.0], [10, 5, 1], [10, 20, 1], [15, 20, 1]])
    two = np.array([[5, 5, 5.0], [10, 5, 1], [10, 20, 5], [15, 20, 1]])
    none = np.array([[5, 5, 5.0], [10, 5, 5], [10, 20, 5], [15, 20, 5]])
    assert len(O.strokes_from_trajectory(one, 4.0)) == 1
    assert len(O.strokes_from_trajectory(two, 4.0)) == 2
    assert O.strokes_from_trajectory(none, 4.0) == []
    res = O.writing_order(np.stack([two, two, none]), 4, contact_z=4.0)
    assert res["strokes_hist"] == {0: 1, 2: 2}
    assert res["human_strokes_mode"] == 2  # most pen-digits writers draw a 4 in two strokes
    assert res["stroke_agreement"] == pytest.approx(2 / 3)
    assert res["no_ink"] == 1
