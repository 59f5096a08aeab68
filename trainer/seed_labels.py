"""``TrainConfig.init="labels"``: start the swarm near a GRU that already writes the labels.

The paper starts the CSO from uniform random positions; on this problem the swarm then converges
early onto degenerate shapes (report/README.md, "where the swarm starts"). Here a seed particle is
fitted to the five labelled sequences by behaviour cloning: teacher-forced (the canvas input at step
i is the label written so far by the simulated writer), h0 drawn as in training, Adam on the squared
error between the GRU's mean output and label/T, projected into the swarm's position bounds after
every step. The swarm is then the seed plus uniform noise of +-``spread`` (a share ``1 - fraction``
stays uniform random as in the paper). The CSO and the fitness are unchanged: this only moves the start.
"""

from __future__ import annotations

import torch

from runtime.curve import inked_mask

from .cso import CSO, SwarmState, stream_generator
from .gru import GRUGenerator, from_module, load_flat
from .writer import BatchCanvas, WriterConfig, segments_due


def teacher_canvases(labels: torch.Tensor, writer: WriterConfig) -> torch.Tensor:
    """[L, k, 784]: the canvas the GRU sees at step j (0-based) when it writes label l exactly.

    As in the rollout and the runtime: steps 0 and 1 see a blank canvas (Q_1 only places the brush);
    step j >= 2 sees the segments Q_0 -> Q_1, ..., Q_{j-2} -> Q_{j-1} (one fewer with a curve of lag 1).
    """
    L, k, _ = labels.shape
    canvas = BatchCanvas(L, writer)
    out = torch.zeros(L, k, 784)
    img = canvas.image()
    ink = inked_mask(labels, writer.pen.contact_z)
    for j in range(1, k):
        for s in segments_due(j - 1, k, writer.curve):
            img = canvas.draw_segment(labels, ink, s)
        out[:, j] = img.reshape(L, -1)
    return out


def fit_seed(labels: torch.Tensor, h0_mean: torch.Tensor, h0_std: torch.Tensor, T: torch.Tensor,
             writer: WriterConfig, lo: torch.Tensor, hi: torch.Tensor, seed: int, steps: int = 400,
             draws: int = 16, lr: float = 1e-2) -> torch.Tensor:
    """The flat seed particle [D] (within [lo, hi]) that writes the labels [L, k, 3] on average; h0 ~
    N(h0_mean, h0_std^2) ([28] each), ``draws`` fresh h0 per label and step."""
    labels = labels.float()
    L, k, _ = labels.shape
    g = torch.Generator().manual_seed(int(seed) + 7919)
    canv = teacher_canvases(labels, writer)  # [L, k, 784]
    target = (labels / T).clamp(1e-3, 1 - 1e-3)  # [L, k, 3]
    with torch.random.fork_rng():
        torch.manual_seed(int(seed) + 7919)
        m = GRUGenerator()
    opt = torch.optim.Adam(m.parameters(), lr=lr)
    B = L * draws
    x_in = canv[:, None].expand(L, draws, k, 784).reshape(B, k, 784)
    tgt = target[:, None].expand(L, draws, k, 3).reshape(B, k, 3)
    with torch.enable_grad():
        for _ in range(steps):
            h = h0_mean + h0_std * torch.randn(B, h0_mean.numel(), generator=g)
            loss = _imitation_loss(m, x_in, tgt, h, T)
            opt.zero_grad()
            loss.backward()
            opt.step()
            with torch.no_grad():  # keep the seed a legal swarm position
                _project(m, lo, hi)
    return from_module(m).clamp(lo, hi)


def _imitation_loss(m: GRUGenerator, canvases: torch.Tensor, tgt: torch.Tensor, h: torch.Tensor,
                    T: torch.Tensor) -> torch.Tensor:
    """Squared error of the GRU's means against the targets tgt [B, k, 3] (0..1 units) over k steps,
    teacher-forced: the canvas at step i is canvases[:, i] [B, 784]."""
    loss = 0.0
    for i in range(tgt.shape[1]):
        mean, h = m(canvases[:, i], h)
        loss = loss + ((mean - tgt[:, i]) ** 2).mean()
    return loss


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
