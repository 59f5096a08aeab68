"""The VAE of the paper's Sec. III.B, and the noise statistics it hands to the GRU generator.

Encoder: conv 10@5x5 (28->24) + ReLU -> maxpool 2 (->12) -> conv 20@5x5 (->8) + ReLU -> maxpool 2
(->4) -> FC 320->100 + ReLU -> two heads of 28 (mean and log-variance; the paper's "covariance" is
the diagonal, parameterised as a log-variance for a stable gradient). Decoder: FC 28->100 + ReLU,
FC 100->784 + sigmoid. Loss (Eq. 8): sum of squared errors over the 784 pixels / (2m) + KL to N(0, I),
both averaged over the m samples of a batch. Trained by Adam (backprop), seeded.

What the generator takes from it (where the paper is ambiguous; docs/training.md):
- h0 ~ N(h0_mean, h0_std^2): per digit. ``h0_mode="aggregate"`` (default) uses the moments of the
  aggregate posterior over the digit's training samples (mean of mu; std = sqrt(mean sigma^2 + var mu));
  ``"mean-posterior"`` uses mean of mu and mean of sigma. Scaled by ``h0_std_scale``.
- point_std (3 numbers, 0..1 units before T): ``point_std_mode="vae-scaled"`` (default) is
  ``point_std_scale`` times the mean encoder sigma (over samples and the 28 dims), the same for x, y, z;
  ``"fixed"`` is ``point_std_scale`` itself.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

LATENT = 28


class VAE(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(1, 10, 5)
        self.conv2 = nn.Conv2d(10, 20, 5)
        self.fc = nn.Linear(20 * 4 * 4, 100)
        self.mu = nn.Linear(100, LATENT)
        self.logvar = nn.Linear(100, LATENT)
        self.dec1 = nn.Linear(LATENT, 100)
        self.dec2 = nn.Linear(100, 784)

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x [B, 28, 28] or [B, 1, 28, 28] in 0..1 -> (mu [B, 28], logvar [B, 28])."""
        if x.dim() == 3:
            x = x[:, None]
        x = torch.max_pool2d(torch.relu(self.conv1(x)), 2)
        x = torch.max_pool2d(torch.relu(self.conv2(x)), 2)
        x = torch.relu(self.fc(x.flatten(1)))
        return self.mu(x), self.logvar(x)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.dec2(torch.relu(self.dec1(z)))).view(-1, 28, 28)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        mu, logvar = self.encode(x)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)  # Eq. 6
        return self.decode(z), mu, logvar


def vae_loss(x: torch.Tensor, y: torch.Tensor, mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """Eq. 8: sum_i ||x_i - y_i||^2 / (2m) + mean_i KL(N(mu_i, sigma_i^2) || N(0, I))."""
    m = x.shape[0]
    mse = ((x - y) ** 2).sum() / (2 * m)
    kl = (-0.5 * (1 + logvar - mu ** 2 - logvar.exp()).sum(dim=1)).mean()
    return mse + kl


@dataclass(frozen=True)
class VAEConfig:
    """VAE pretraining and the noise statistics taken from it (recipe table ``[vae]``; the module docstring
    says what each mode computes)."""

    epochs: int = 100  # Adam epochs over the digit's training images
    batch: int = 50
    lr: float = 2e-3
    h0_mode: str = "aggregate"  # h0's Gaussian: "aggregate" posterior of the digit, or "mean-posterior"
    h0_std_scale: float = 1.0  # multiplies h0's std (1 = the paper's reading)
    point_std_mode: str = "vae-scaled"  # point noise std: "vae-scaled" (x mean encoder sigma) or "fixed"
    point_std_scale: float = 0.02  # the scale of either mode

    def __post_init__(self) -> None:
        if self.h0_mode not in ("aggregate", "mean-posterior"):
            raise ValueError(f"h0_mode must be 'aggregate' or 'mean-posterior', got {self.h0_mode!r}")
        if self.point_std_mode not in ("vae-scaled", "fixed"):
            raise ValueError(f"point_std_mode must be 'vae-scaled' or 'fixed', got {self.point_std_mode!r}")
        for name in ("epochs", "batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("lr", "h0_std_scale", "point_std_scale"):
            v = getattr(self, name)
            if not (v > 0 if name == "lr" else v >= 0):
                raise ValueError(f"{name} must be {'> 0' if name == 'lr' else '>= 0'}, got {v}")


@dataclass
class NoiseStats:
    """What the generator needs from the VAE (all float lists, JSON-friendly)."""

    h0_mean: list[float]
    h0_std: list[float]
    point_std: list[float]
    mean_sigma: float
    loss_curve: list[float]

    def as_dict(self) -> dict:
        return asdict(self)


class Adam:
    """Plain Adam (Kingma & Ba) with bias correction. torch.optim's constructor imports torch._dynamo,
    which costs ~5 s per process on this machine; the VAE needs nothing more than this."""

    def __init__(self, params: list[torch.Tensor], lr: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8) -> None:
        self.params, self.lr, self.betas, self.eps, self.t = params, lr, betas, eps, 0
        self.m = [torch.zeros_like(p) for p in params]
        self.v = [torch.zeros_like(p) for p in params]

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        self.t += 1
        b1, b2 = self.betas
        c1, c2 = 1 - b1 ** self.t, 1 - b2 ** self.t
        for p, m, v in zip(self.params, self.m, self.v, strict=True):
            if p.grad is None:
                continue
            m.mul_(b1).add_(p.grad, alpha=1 - b1)
            v.mul_(b2).addcmul_(p.grad, p.grad, value=1 - b2)
            p.addcdiv_(m, (v / c2).sqrt_().add_(self.eps), value=-self.lr / c1)


def train_vae(images: np.ndarray, cfg: VAEConfig, seed: int = 0) -> tuple[VAE, NoiseStats]:
    """Train the VAE on ``images`` [n, 28, 28] in 0..1 (seeded) and derive the noise statistics."""
    x = torch.as_tensor(np.asarray(images, dtype=np.float32))
    if x.dim() != 3 or tuple(x.shape[1:]) != (28, 28):
        raise ValueError(f"VAE images must be [n, 28, 28], got {tuple(x.shape)}")
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)  # parameter init
    model = VAE()
    opt = Adam(list(model.parameters()), lr=cfg.lr)
    n = x.shape[0]
    curve: list[float] = []
    for _ in range(cfg.epochs):
        perm = torch.randperm(n, generator=gen)
        total = 0.0
        for i in range(0, n, cfg.batch):
            xb = x[perm[i:i + cfg.batch]]
            mu, logvar = model.encode(xb)
            z = mu + torch.randn(mu.shape, generator=gen) * torch.exp(0.5 * logvar)
            loss = vae_loss(xb, model.decode(z), mu, logvar)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * xb.shape[0]
        curve.append(total / n)
    return model, noise_stats(model, x, cfg, curve)


def noise_stats(model: VAE, x: torch.Tensor, cfg: VAEConfig, curve: list[float]) -> NoiseStats:
    with torch.no_grad():
        mu, logvar = model.encode(x)
    sigma = torch.exp(0.5 * logvar)
    h0_mean = mu.mean(0)
    if cfg.h0_mode == "aggregate":
        h0_std = torch.sqrt((sigma ** 2).mean(0) + mu.var(0, unbiased=False))
    else:
        h0_std = sigma.mean(0)
    h0_std = h0_std * cfg.h0_std_scale
    mean_sigma = float(sigma.mean())
    ps = cfg.point_std_scale * (mean_sigma if cfg.point_std_mode == "vae-scaled" else 1.0)
    return NoiseStats(h0_mean=[float(v) for v in h0_mean], h0_std=[float(v) for v in h0_std],
                      point_std=[ps, ps, ps], mean_sigma=mean_sigma, loss_curve=curve)
