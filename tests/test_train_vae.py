"""VAE of the paper (Sec. III.B): shapes, Eq. 8 loss, training lowers the loss, noise statistics."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trainer.vae import LATENT, VAE, VAEConfig, train_vae, vae_loss

torch.set_num_threads(1)


def blobs(n: int, seed: int = 0) -> np.ndarray:
    """Synthetic digit-like images: a bright disc at a random place (learnable, not constant)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:28, 0:28]
    out = np.zeros((n, 28, 28), np.float32)
    for i in range(n):
        cx, cy, r = rng.uniform(9, 19), rng.uniform(9, 19), rng.uniform(3, 6)
        out[i] = ((xx - cx) ** 2 + (yy - cy) ** 2 <= r * r).astype(np.float32)
    return out


def test_shapes_follow_the_paper():
    m = VAE()
    x = torch.rand(5, 28, 28)
    mu, logvar = m.encode(x)
    assert mu.shape == (5, LATENT) and logvar.shape == (5, LATENT) and LATENT == 28
    with torch.no_grad():
        y, _, _ = m(x)
    assert y.shape == (5, 28, 28) and float(y.min()) >= 0 and float(y.max()) <= 1
    assert (m.conv1.out_channels, m.conv1.kernel_size) == (10, (5, 5))
    assert (m.conv2.out_channels, m.conv2.kernel_size) == (20, (5, 5))
    assert m.fc.in_features == 20 * 4 * 4
    assert (m.dec1.out_features, m.dec2.out_features) == (100, 784)


def test_loss_is_eq8():
    x = torch.rand(4, 28, 28)
    y = torch.rand(4, 28, 28)
    mu = torch.zeros(4, LATENT)
    logvar = torch.zeros(4, LATENT)
    # KL of N(0, I) to N(0, I) is 0, so the loss is the MSE term alone
    assert float(vae_loss(x, y, mu, logvar)) == pytest.approx(float(((x - y) ** 2).sum() / 8), rel=1e-6)
    assert float(vae_loss(x, x, mu + 1, logvar)) == pytest.approx(LATENT * 0.5, rel=1e-6)


def test_training_lowers_the_loss_and_is_seeded():
    imgs = blobs(60)
    cfg = VAEConfig(epochs=8, batch=20)
    _, st = train_vae(imgs, cfg, seed=3)
    assert st.loss_curve[-1] < 0.7 * st.loss_curve[0]
    _, st2 = train_vae(imgs, cfg, seed=3)
    assert st2.h0_mean == st.h0_mean and st2.loss_curve == st.loss_curve
    assert len(st.h0_mean) == len(st.h0_std) == 28 and all(s > 0 for s in st.h0_std)
    assert st.point_std == [pytest.approx(0.02 * st.mean_sigma)] * 3


def test_point_std_modes_and_bad_config():
    imgs = blobs(20)
    _, st = train_vae(imgs, VAEConfig(epochs=1, point_std_mode="fixed", point_std_scale=0.05), seed=0)
    assert st.point_std == [0.05, 0.05, 0.05]
    with pytest.raises(ValueError, match="h0_mode"):
        VAEConfig(h0_mode="nope")
    with pytest.raises(ValueError, match="must be"):
        train_vae(np.zeros((3, 27, 28), np.float32), VAEConfig(epochs=1))
