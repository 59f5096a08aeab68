"""The five labels per digit: shape, units, pen-lift encoding, determinism, caching."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from firmware_proto.profile import load_profile
from runtime.digits import K_PER_DIGIT, LABELS_PER_DIGIT
from trainer.data import labels as labels_mod
from trainer.data.labels import default_z, derive_labels, label_set, load_labels
from trainer.data.paths import resolve_data_dir

CONTACT_Z = load_profile().pen.contact_z


@pytest.mark.parametrize("digit", range(10))
def test_shape_range_and_pen_lifts(digit: int) -> None:
    q = load_labels(digit)
    k = K_PER_DIGIT[digit]
    assert q.shape == (LABELS_PER_DIGIT, k, 3) and q.dtype == np.float32
    assert np.all((q[..., :2] >= 0) & (q[..., :2] <= 28)) and np.all((q[..., 2] >= 0) & (q[..., 2] <= 5))
    assert np.all(q[:, 0, 2] >= CONTACT_Z)  # Q_1 is reached in the air
    ls = label_set(digit)
    lifts = (q[:, 1:, 2] >= CONTACT_Z).sum(axis=1)
    assert np.all(lifts == ls.strokes - 1)  # one air move between consecutive strokes
    assert np.all(q[:, 1:, 2][q[:, 1:, 2] < CONTACT_Z] == pytest.approx(default_z(load_profile().pen)[0]))
    # Labels have a real extent (not collapsed) and distinct points.
    assert np.all(np.ptp(q[..., 1], axis=1) > 10)
    assert np.all(np.linalg.norm(np.diff(q[..., :2], axis=1), axis=-1).max(axis=1) > 3)


def test_writing_order_of_simple_digits() -> None:
    ones = load_labels(1)
    assert np.all(ones[:, -1, 1] > ones[:, 1, 1] + 10)  # the stem of 1 is written top to bottom
    sevens = load_labels(7)
    bar = sevens[:, 1, :2] - sevens[:, 0, :2]
    assert np.all(bar[:, 0] > 4) and np.all(np.abs(bar[:, 1]) < 4)  # 7: the bar first, left to right
    assert np.all(sevens[:, 2, 1] > sevens[:, 1, 1] + 10)  # then the diagonal down
    zeros = load_labels(0)
    # 0 starts near the top and goes counter-clockwise on screen: with y down that is a negative shoelace area.
    x, y = zeros[..., 0], zeros[..., 1]
    area = 0.5 * (x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y).sum(axis=1)
    assert np.all(area < 0) and np.all(zeros[:, 0, 1] < 14)


def test_fives_have_a_pen_lift_before_the_bar() -> None:
    q = load_labels(5)
    assert label_set(5).strokes == 2
    lift = np.argmax(q[:, 1:, 2] >= CONTACT_Z, axis=1) + 1
    assert np.all(q[np.arange(5), lift - 1, 1] > q[np.arange(5), lift, 1] + 8)  # air move back up to the top
    assert len(set(lift.tolist())) == 1  # all five lift at the same vertex, so their mean z is "up" there


def test_common_lift_pattern_prefers_the_pattern_most_clusters_can_use() -> None:
    from trainer.data.labels import _common_lift_pattern

    assert _common_lift_pattern([[(0, 5), (0, 6)], [(0, 6)], [(0, 6), (0, 5)]]) == (0, 6)
    assert _common_lift_pattern([[(0, 5), (0, 6)], [(0, 6), (0, 5)]]) == (0, 5)  # tie: the first cluster's best
    assert _common_lift_pattern([[(0,)], [(0,)]]) == (0,)


def test_deterministic_for_a_seed() -> None:
    a = derive_labels(7, seed=0)
    b = derive_labels(7, seed=0)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.points, load_labels(7, seed=0))
    c = derive_labels(7, seed=1)
    assert not np.array_equal(a.points, c.points)


@pytest.mark.parametrize(("digit", "k"), [(4, 5), (1, 2), (0, 12)])
def test_any_k_from_two_works(digit: int, k: int) -> None:
    q = load_labels(digit, k=k)
    assert q.shape == (5, k, 3)
    if (digit, k) == (4, 5):  # with 5 points the common two-stroke 4 fits: L, lift, stem
        assert label_set(4, k=5).strokes == 2
    with pytest.raises(ValueError, match="k must be >= 2"):
        load_labels(digit, k=1)


def test_cache_is_written_atomically_and_reused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real = resolve_data_dir()
    (tmp_path / "pendigits").symlink_to(real / "pendigits")  # a writable data dir over the real files
    labels_mod._label_set_cached.cache_clear()
    first = load_labels(7, data_dir=tmp_path)
    files = sorted((tmp_path / "cache").glob("labels-d7-k3-s0-*.npz"))
    assert len(files) == 1 and not list((tmp_path / "cache").glob("*.tmp"))
    labels_mod._label_set_cached.cache_clear()

    def boom(*a, **kw):
        raise AssertionError("derive_labels called although a cache entry exists")

    monkeypatch.setattr(labels_mod, "derive_labels", boom)
    np.testing.assert_array_equal(load_labels(7, data_dir=tmp_path), first)
    labels_mod._label_set_cached.cache_clear()
