"""Option `init="labels"` (issue 7): start the swarm near a GRU that already writes the labels.

The paper starts the CSO from uniform random positions; on this problem the swarm then converges
early onto degenerate shapes (../shared/SPIKE-NOTES.md). Here a seed particle is fitted to the five
labelled sequences by behaviour cloning: teacher-forced (the canvas input at step i is the label
written so far by the simulated writer), h0 drawn as in training, Adam on the squared error between
the GRU's mean output and label/T, projected into the swarm's position bounds after every step.
The swarm is then the seed plus uniform noise of +-``spread`` (a share ``1 - fraction`` stays
uniform random as in the paper). The CSO and the fitness are unchanged: this only moves the start.

``styles=True`` (``init="styles"``): instead of one average of the five labels, the seed writes label
l when the h0 noise falls in cell l (l = argmax of the first five standardised h0 coordinates, so each
label has probability 1/5). The five labels are medoids of five clusters of human writers, so the
generator starts out writing five human styles picked by its noise, not their blend; the runtime's
sampling is unchanged (h0 ~ N(h0_mean, h0_std^2)).

``affine=(shear_std, log_width_std)`` (``TrainConfig.init_affine``): the seed is cloned to write each
label slanted by ``shear_std * eps_0`` and widened by ``exp(log_width_std * eps_1)``, where eps is the
standardised h0 noise. Five labels show little of the slant and width people vary by; the training
images show how much (``affine_spread``), so the generator starts out with h0 choosing them.
"""

from __future__ import annotations

import numpy as np
import torch

from .cso import CSO, SwarmState, stream_generator
from .gru import GRUGenerator, from_module, load_flat
from .writer import BatchCanvas, WriterConfig


def teacher_canvases(labels: torch.Tensor, writer: WriterConfig) -> torch.Tensor:
    """[L, k, 784]: the canvas the GRU sees at step j (0-based) when it writes label l exactly.

    As in the rollout and the runtime: steps 0 and 1 see a blank canvas (Q_1 only places the brush);
    step j >= 2 sees the segments Q_0 -> Q_1, ..., Q_{j-2} -> Q_{j-1}.
    """
    L, k, _ = labels.shape
    canvas = BatchCanvas(L, writer)
    out = torch.zeros(L, k, 784)
    img = canvas.image()
    for j in range(1, k):
        if j >= 2:
            img = canvas.draw(labels[:, j - 2], labels[:, j - 1])
        out[:, j] = img.reshape(L, -1)
    return out


def fit_seed(labels: torch.Tensor, h0_mean: torch.Tensor, h0_std: torch.Tensor, T: torch.Tensor,
             writer: WriterConfig, lo: torch.Tensor, hi: torch.Tensor, seed: int, steps: int = 400,
             draws: int = 16, lr: float = 1e-2, styles: bool = False,
             affine: tuple[float, float] | None = None, pool_per_label: int = 64,
             closed_loop_steps: int = 0) -> torch.Tensor:
    """The flat seed particle [D] (within [lo, hi]) that writes the labels on average.

    h0_mean/h0_std are [28] (one Gaussian) or [n, 28] (per-image posteriors, one picked per draw)."""
    labels = labels.float()
    L, k, _ = labels.shape
    g = torch.Generator().manual_seed(int(seed) + 7919)
    if styles and (h0_mean.shape[-1] < L or h0_mean.dim() != 1):
        raise ValueError(f"styles needs one h0 Gaussian and at most {h0_mean.shape[-1]} labels")
    if affine is not None and (styles or h0_mean.dim() != 1):
        raise ValueError("affine needs one h0 Gaussian and cannot be combined with styles")
    pool_eps = None
    if affine is not None:  # a fixed pool of (h0 noise, label transformed by it) pairs
        pool_eps = torch.randn(L * pool_per_label, h0_mean.numel(), generator=g)
        labels = transformed(labels.repeat_interleave(pool_per_label, 0), pool_eps, *affine, T)
    P = labels.shape[0]
    canv = teacher_canvases(labels, writer)  # [P, k, 784]
    target = (labels / T).clamp(1e-3, 1 - 1e-3)  # [P, k, 3]
    with torch.random.fork_rng():
        torch.manual_seed(int(seed) + 7919)
        m = GRUGenerator()
    opt = torch.optim.Adam(m.parameters(), lr=lr)
    B = L * draws
    if pool_eps is None:  # every step: each label `draws` times, with fresh h0 noise
        x_in = canv[:, None].expand(L, draws, k, 784).reshape(B, k, 784)
        tgt = target[:, None].expand(L, draws, k, 3).reshape(B, k, 3)
    with torch.enable_grad():
        for step in range(steps + closed_loop_steps):
            if pool_eps is not None:  # a random batch of (transformed label, its h0) pairs
                j = torch.randint(0, P, (B,), generator=g)
                x_in, tgt, h = canv[j], target[j], h0_mean + h0_std * pool_eps[j]
            else:
                h = _h0_batch(h0_mean, h0_std, B, g, torch.arange(L).repeat_interleave(draws) if styles else None)
            own = step >= steps  # closed loop: the canvas is what the GRU's own points drew so far
            loss = _imitation_loss(m, None if own else x_in, tgt, h, T, writer)
            opt.zero_grad()
            loss.backward()
            opt.step()
            with torch.no_grad():  # keep the seed a legal swarm position
                _project(m, lo, hi)
    return from_module(m).clamp(lo, hi)


def _h0_batch(h0_mean: torch.Tensor, h0_std: torch.Tensor, n: int, g: torch.Generator,
              cells: torch.Tensor | None = None) -> torch.Tensor:
    """n initial hidden states: from one Gaussian ([28]; moved into the given style cells if any), or
    from the posterior of a random row of a bank ([rows, 28])."""
    if h0_mean.dim() == 2:
        j = torch.randint(0, h0_mean.shape[0], (n,), generator=g)
        return h0_mean[j] + h0_std[j] * torch.randn(n, h0_mean.shape[1], generator=g)
    eps = torch.randn(n, h0_mean.numel(), generator=g)
    return h0_mean + h0_std * (eps if cells is None else _in_cell(eps, cells, int(cells.max()) + 1))


def _imitation_loss(m: GRUGenerator, canvases: torch.Tensor | None, tgt: torch.Tensor, h: torch.Tensor,
                    T: torch.Tensor, writer: WriterConfig) -> torch.Tensor:
    """Squared error of the GRU's means against the targets tgt [B, k, 3] (0..1 units) over k steps.
    ``canvases`` [B, k, 784] is teacher forcing; None feeds back what its own (mean) points drew."""
    B, k, _ = tgt.shape
    canvas, img, prev = (BatchCanvas(B, writer), torch.zeros(B, 784), None) if canvases is None else (None, None, None)
    loss = 0.0
    for i in range(k):
        mean, h = m(img if canvases is None else canvases[:, i], h)
        loss = loss + ((mean - tgt[:, i]) ** 2).mean()
        if canvases is None:
            q = mean.detach() * T
            if prev is not None:
                img = canvas.draw(prev, q).reshape(B, 784)
            prev = q
    return loss


def transformed(labels: torch.Tensor, eps: torch.Tensor, shear_std: float, log_width_std: float,
                T: torch.Tensor) -> torch.Tensor:
    """labels [B, k, 3] slanted by shear_std * eps[:, 0] and widened by exp(log_width_std * eps[:, 1])
    about their mean vertex (x' = cx + w (x - cx + s (y - cy)), y down), clipped to the writing box."""
    out = labels.clone()
    c = labels[:, :, :2].mean(1, keepdim=True)
    s = (shear_std * eps[:, 0])[:, None]
    w = torch.exp(log_width_std * eps[:, 1])[:, None]
    out[:, :, 0] = (c[..., 0] + w * (labels[:, :, 0] - c[..., 0] + s * (labels[:, :, 1] - c[..., 1]))).clamp(0, T[0])
    return out


def shape_moments(images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(shear, width) of each image [n, 28, 28]: cov(x, y) / var(y) and the std of x of the ink."""
    ys, xs = np.mgrid[0:28, 0:28].astype(np.float64)
    w = images.reshape(len(images), 28, 28).astype(np.float64)
    w = w / np.maximum(w.sum((1, 2), keepdims=True), 1e-9)
    cx, cy = (w * xs).sum((1, 2), keepdims=True), (w * ys).sum((1, 2), keepdims=True)
    vy = (w * (ys - cy) ** 2).sum((1, 2))
    return (w * (xs - cx) * (ys - cy)).sum((1, 2)) / np.maximum(vy, 1e-9), np.sqrt((w * (xs - cx) ** 2).sum((1, 2)))


def affine_spread(train: np.ndarray, label_images: np.ndarray, scale: float = 1.0) -> tuple[float, float]:
    """(shear_std, log_width_std) that the labels lack: the training images' spread minus the labels' own."""
    (sm, wm), (sl, wl) = shape_moments(train), shape_moments(label_images)
    shear = np.sqrt(max(0.0, sm.var() - sl.var()))
    width = np.sqrt(max(0.0, np.log(np.maximum(wm, 1e-3)).var() - np.log(np.maximum(wl, 1e-3)).var()))
    return float(scale * shear), float(scale * width)


def style_of(eps: torch.Tensor, n_styles: int) -> torch.Tensor:
    """Which label's cell a standardised h0 noise falls in: argmax of its first n_styles coordinates."""
    return eps[..., :n_styles].argmax(-1)


def _in_cell(eps: torch.Tensor, cell: torch.Tensor, n_styles: int) -> torch.Tensor:
    """eps [B, H] ~ N(0, I) moved into the given cells by swapping coordinates (still N(0, I) given the cell)."""
    out = eps.clone()
    top = style_of(eps, n_styles)
    rows = torch.arange(eps.shape[0])
    out[rows, cell] = eps[rows, top]
    out[rows, top] = eps[rows, cell]
    return out


def _project(m: GRUGenerator, lo: torch.Tensor, hi: torch.Tensor) -> None:
    """Clamp m's weights in place into [lo, hi] (flat layout of trainer.gru)."""
    load_flat(m, from_module(m).clamp(lo, hi))


def seeded_init(cso: CSO, seed_x: torch.Tensor, spread: float, fraction: float) -> SwarmState:
    """A swarm of ``cso.n`` particles: ``fraction`` of them seed + U(-spread, spread), the rest uniform."""
    g = stream_generator(cso.seed, 0, 0)
    D = cso.lo.numel()
    X = torch.rand(cso.n, D, generator=g).mul_(cso.hi - cso.lo).add_(cso.lo)
    n_seed = max(1, round(fraction * cso.n))
    noise = (torch.rand(n_seed, D, generator=g) * 2 - 1) * spread
    noise[0] = 0.0  # the seed itself is one particle
    X[:n_seed] = torch.maximum(torch.minimum(seed_x[None] + noise, cso.hi), cso.lo)
    fit = cso.evaluate(X, torch.arange(cso.n), 0).double()
    b = int(torch.argmin(fit))
    return SwarmState(X=X, V=torch.zeros_like(X), fit=fit, mean=X.mean(0), best_x=X[b].clone(),
                      best_f=float(fit[b]), generation=0)
