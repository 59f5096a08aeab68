"""Image-set metrics of Tables I and II (definitions in docs/evaluation.md).

All images are float [n,28,28] in 0..1 with 1 = ink (MNIST / vision W(.) convention).
Paired metrics (MAE, PSNR, SSIM, PerLoss) compare a written set with a reference set that has no
correspondence, so each is reported two ways: ``pairwise`` = mean over all (written, reference)
pairs, and ``nearest`` = for each written image the best value over the references, then the mean.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy import linalg, ndimage
from skimage.metrics import structural_similarity

PSNR_CAP_DB = 100.0  # PSNR of identical images (MSE 0) is infinite; pairs are capped here (MSE floor 1e-10)
SSIM_PARAMS = {"data_range": 1.0, "win_size": 7, "gaussian_weights": False, "use_sample_covariance": True,
               "K1": 0.01, "K2": 0.03}


def _flat(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, np.float64)
    return a.reshape(a.shape[0], -1)


def frechet_distance(feat_a: np.ndarray, feat_b: np.ndarray, eps: float = 1e-6) -> float:
    """||mu_a - mu_b||^2 + Tr(S_a + S_b - 2 (S_a S_b)^1/2) of two feature sets [n,d] (Heusel et al. 2017)."""
    a, b = _flat(feat_a), _flat(feat_b)
    if len(a) < 2 or len(b) < 2:
        raise ValueError("frechet_distance needs at least 2 samples per set")
    mu_a, mu_b = a.mean(0), b.mean(0)
    s_a, s_b = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # fewer samples than features: singular, handled below
        covmean = linalg.sqrtm(s_a @ s_b)
    if not np.isfinite(covmean).all():
        off = np.eye(len(s_a)) * eps  # singular product (few samples): regularise as in the reference code
        covmean = linalg.sqrtm((s_a + off) @ (s_b + off))
    covmean = np.real(covmean)
    d = float(((mu_a - mu_b) ** 2).sum() + np.trace(s_a) + np.trace(s_b) - 2 * np.trace(covmean))
    return max(d, 0.0)


def pairwise_mae(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[n_a, n_b] mean absolute pixel difference."""
    import torch

    fa, fb = _flat(a), _flat(b)
    with torch.no_grad():
        d = torch.cdist(torch.from_numpy(fa), torch.from_numpy(fb), p=1.0)
    return d.numpy() / fa.shape[1]


def pairwise_mse(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    fa, fb = _flat(a), _flat(b)
    sq = (fa ** 2).sum(1)[:, None] + (fb ** 2).sum(1)[None] - 2 * fa @ fb.T
    return np.maximum(sq, 0.0) / fa.shape[1]


def psnr_from_mse(mse: np.ndarray) -> np.ndarray:
    """PSNR in dB for data range 1, capped at PSNR_CAP_DB (identical images)."""
    return np.minimum(10.0 * np.log10(1.0 / np.maximum(mse, 1e-10)), PSNR_CAP_DB)


def _local_stats(x: np.ndarray, win: int) -> np.ndarray:
    return ndimage.uniform_filter(x, size=(1, win, win), mode="reflect")


def pairwise_ssim(a: np.ndarray, b: np.ndarray, block: int = 16) -> np.ndarray:
    """[n_a, n_b] SSIM with SSIM_PARAMS: the same computation as skimage.metrics.structural_similarity
    (uniform 7x7 window, sample covariance, border of 3 px cropped before the mean), vectorised over
    pairs; tests/test_eval_metrics.py checks it against skimage itself."""
    win, k1, k2 = SSIM_PARAMS["win_size"], SSIM_PARAMS["K1"], SSIM_PARAMS["K2"]
    a = np.asarray(a, np.float64).reshape(-1, 28, 28)
    b = np.asarray(b, np.float64).reshape(-1, 28, 28)
    c1, c2 = (k1 * 1.0) ** 2, (k2 * 1.0) ** 2
    norm = win * win / (win * win - 1.0)
    ua, ub = _local_stats(a, win), _local_stats(b, win)
    vaa = (_local_stats(a * a, win) - ua * ua) * norm
    vbb = (_local_stats(b * b, win) - ub * ub) * norm
    pad = (win - 1) // 2
    out = np.empty((len(a), len(b)))
    for i in range(0, len(a), block):
        ai = a[i:i + block]
        prod = (ai[:, None] * b[None]).reshape(-1, 28, 28)
        uab = _local_stats(prod, win).reshape(len(ai), len(b), 28, 28)
        vab = (uab - ua[i:i + block, None] * ub[None]) * norm
        num = (2 * ua[i:i + block, None] * ub[None] + c1) * (2 * vab + c2)
        den = (ua[i:i + block, None] ** 2 + ub[None] ** 2 + c1) * (vaa[i:i + block, None] + vbb[None] + c2)
        out[i:i + block] = (num / den)[..., pad:-pad, pad:-pad].mean((-1, -2))
    return out


def skimage_ssim(a: np.ndarray, b: np.ndarray) -> float:
    """SSIM of one pair through scikit-image itself (the reference for pairwise_ssim)."""
    return float(structural_similarity(np.asarray(a, np.float64), np.asarray(b, np.float64), **SSIM_PARAMS))


def pairwise_l1(feat_a: np.ndarray, feat_b: np.ndarray) -> np.ndarray:
    """[n_a, n_b] mean absolute difference of flattened feature maps (PerLoss)."""
    return pairwise_mae(feat_a, feat_b)


def summarise_pairs(m: np.ndarray, higher_is_better: bool) -> dict[str, float]:
    best = m.max(1) if higher_is_better else m.min(1)
    return {"pairwise": float(m.mean()), "nearest": float(best.mean())}


def diversity(images: np.ndarray, ink_threshold: float = 0.5) -> dict[str, float]:
    """Table I. variance = mean over pixels of the per-pixel variance across the set (values 0..1);
    std = mean over pixels of the per-pixel standard deviation; entropy = mean over pixels of the
    binary entropy (bits) of p_j, the fraction of images in which pixel j is ink (value >= 0.5):
    0 where every image agrees, 1 bit where half of them ink it."""
    x = _flat(images)
    p = (x >= ink_threshold).mean(0)
    q = np.clip(p, 1e-300, 1.0)
    r = np.clip(1 - p, 1e-300, 1.0)
    h = -(p * np.log2(q) + (1 - p) * np.log2(r))
    return {"variance": float(x.var(0).mean()), "std": float(x.std(0).mean()), "entropy": float(h.mean())}
