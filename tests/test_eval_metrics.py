"""Metric tests on hand-made cases: identical sets, shifted / noised sets move each metric the right way."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trainer.evaluate import classifier as C
from trainer.evaluate import metrics as M
from trainer.evaluate import splits

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def real() -> np.ndarray:
    return splits.eval_images(3)[:40]


@pytest.fixture(scope="module")
def net() -> C.LeNet:
    return C.load_classifier()


def shifted(x: np.ndarray, px: int) -> np.ndarray:
    return np.roll(x, px, axis=-1)


def noised(x: np.ndarray, sigma: float, seed: int = 0) -> np.ndarray:
    return np.clip(x + sigma * np.random.default_rng(seed).standard_normal(x.shape), 0, 1)


def test_fid_identical_is_zero_and_grows_with_shift(real, net):
    f = C.run(net, real, "features")
    assert M.frechet_distance(f, f) == pytest.approx(0.0, abs=1e-3)
    d = [M.frechet_distance(C.run(net, shifted(real, s), "features"), f) for s in (1, 3, 6)]
    assert 0 < d[0] < d[1] < d[2]


def test_fid_of_gaussians_matches_closed_form():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(4000, 3))
    b = rng.normal(size=(4000, 3)) * 2 + np.array([1.0, 0, 0])
    # ||mu||^2 + tr(I + 4I - 2*2I) = 1 + 3
    assert M.frechet_distance(a, b) == pytest.approx(4.0, rel=0.08)


def test_fid_needs_two_samples():
    with pytest.raises(ValueError, match="at least 2"):
        M.frechet_distance(np.zeros((1, 4)), np.zeros((5, 4)))


def test_ssim_identical_is_one_and_matches_skimage(real):
    s = M.pairwise_ssim(real[:6], real[:6])
    assert np.diag(s) == pytest.approx(1.0, abs=1e-9)
    for i, j in [(0, 1), (2, 5), (4, 3)]:
        assert s[i, j] == pytest.approx(M.skimage_ssim(real[i], real[j]), abs=1e-9)
    n = noised(real[:6], 0.2)
    assert M.pairwise_ssim(n[:1], real[:1])[0, 0] == pytest.approx(M.skimage_ssim(n[0], real[0]), abs=1e-9)


def test_ssim_falls_with_noise_and_shift(real):
    base = np.diag(M.pairwise_ssim(real, real)).mean()
    n1 = np.diag(M.pairwise_ssim(noised(real, 0.1), real)).mean()
    n2 = np.diag(M.pairwise_ssim(noised(real, 0.3), real)).mean()
    s2 = np.diag(M.pairwise_ssim(shifted(real, 2), real)).mean()
    assert base > n1 > n2
    assert s2 < base


def test_psnr_identical_is_capped_not_inf(real):
    p = M.psnr_from_mse(M.pairwise_mse(real[:5], real[:5]))
    assert np.all(np.isfinite(p))
    assert np.diag(p) == pytest.approx(M.PSNR_CAP_DB)
    a = np.diag(M.psnr_from_mse(M.pairwise_mse(noised(real, 0.05), real))).mean()
    b = np.diag(M.psnr_from_mse(M.pairwise_mse(noised(real, 0.2), real))).mean()
    assert M.PSNR_CAP_DB > a > b > 0


def test_mae_and_perloss_zero_for_identical_and_grow_with_shift(real, net):
    assert np.diag(M.pairwise_mae(real, real)) == pytest.approx(0.0, abs=1e-12)
    m = [np.diag(M.pairwise_mae(shifted(real, s), real)).mean() for s in (1, 2, 4)]
    assert 0 < m[0] < m[1] < m[2]
    ref = C.run(net, real, "midlayer")
    assert np.diag(M.pairwise_l1(ref, ref)) == pytest.approx(0.0, abs=1e-9)
    p = [np.diag(M.pairwise_l1(C.run(net, shifted(real, s), "midlayer"), ref)).mean() for s in (1, 3, 6)]
    assert 0 < p[0] < p[1] < p[2]


def test_nearest_summary_finds_the_identical_image(real, net):
    from trainer.evaluate.evaluate import image_quality

    q = image_quality(real[:10], real, net)
    assert q["mae"]["nearest"] == pytest.approx(0.0, abs=1e-9)
    assert q["ssim"]["nearest"] == pytest.approx(1.0, abs=1e-9)
    assert q["psnr"]["nearest"] == pytest.approx(M.PSNR_CAP_DB)
    assert q["mae"]["pairwise"] > 0.05  # other references differ
    worse = image_quality(noised(real[:10], 0.3), real, net)
    assert worse["mae"]["nearest"] > q["mae"]["nearest"] and worse["ssim"]["pairwise"] < q["ssim"]["pairwise"]
    assert worse["fid"] > image_quality(real[:40], splits.eval_images(3)[40:80], net)["fid"]


def test_diversity_zero_for_copies_and_higher_for_mixed_sets(real):
    copies = np.repeat(real[:1], 20, axis=0)
    d0 = M.diversity(copies)
    assert d0["variance"] == pytest.approx(0.0, abs=1e-12) and d0["entropy"] == pytest.approx(0.0, abs=1e-9)
    one = M.diversity(real[:20])
    mixed = M.diversity(np.concatenate([real[:10], shifted(real[10:20], 6)]))
    assert one["variance"] > 0 and one["entropy"] > 0
    assert mixed["variance"] > one["variance"] and mixed["entropy"] > one["entropy"]
    # binary entropy: a pixel inked in exactly half of the images contributes 1 bit / 784
    half = np.zeros((2, 28, 28))
    half[0, 0, 0] = 1
    assert M.diversity(half)["entropy"] == pytest.approx(1 / 784)
