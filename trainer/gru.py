"""The GRU trajectory generator (paper Sec. III.C) held as a flat parameter vector.

A particle of the swarm is one flat float32 vector of D = 68,463 numbers. The layout is chosen so
that the batched rollout can *view* a swarm [N, D] as per-particle matrices without copying:

    W_ih^T [784, 84]   input (canvas) -> gates, pixel-major so one pixel's 84 weights are contiguous
    W_hh^T [28, 84]    hidden -> gates
    b_ih   [84]
    b_hh   [84]
    W_fc^T [28, 3]     hidden -> point mean (before the sigmoid)
    b_fc   [3]

Gate order inside the 84 is torch's GRUCell order (reset r, update z, new n), so `to_module` gives a
`torch.nn.GRUCell` + `Linear` that computes exactly what the batched rollout computes.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from runtime.digits import CANVAS, HIDDEN

INPUT = CANVAS * CANVAS  # 784
GATES = 3 * HIDDEN  # 84
OUT = 3


@dataclass(frozen=True)
class Layout:
    """Offsets of each block inside the flat vector."""

    w_ih: tuple[int, int] = (0, INPUT * GATES)
    w_hh: tuple[int, int] = (INPUT * GATES, INPUT * GATES + HIDDEN * GATES)
    b_ih: tuple[int, int] = (INPUT * GATES + HIDDEN * GATES, INPUT * GATES + HIDDEN * GATES + GATES)
    b_hh: tuple[int, int] = (INPUT * GATES + HIDDEN * GATES + GATES, INPUT * GATES + HIDDEN * GATES + 2 * GATES)
    w_fc: tuple[int, int] = (INPUT * GATES + HIDDEN * GATES + 2 * GATES,
                             INPUT * GATES + HIDDEN * GATES + 2 * GATES + HIDDEN * OUT)
    b_fc: tuple[int, int] = (INPUT * GATES + HIDDEN * GATES + 2 * GATES + HIDDEN * OUT,
                             INPUT * GATES + HIDDEN * GATES + 2 * GATES + HIDDEN * OUT + OUT)

    @property
    def size(self) -> int:
        return self.b_fc[1]


LAYOUT = Layout()
PARAM_COUNT = LAYOUT.size  # 68,463


@dataclass
class SwarmViews:
    """Per-particle weight views of a swarm [N, D] (no copies)."""

    w_ih: torch.Tensor  # [N, 784, 84]
    w_hh: torch.Tensor  # [N, 28, 84]
    b_ih: torch.Tensor  # [N, 84]
    b_hh: torch.Tensor  # [N, 84]
    w_fc: torch.Tensor  # [N, 28, 3]
    b_fc: torch.Tensor  # [N, 3]


def views(swarm: torch.Tensor) -> SwarmViews:
    """Split a swarm [N, D] (or one particle [D]) into weight views."""
    x = swarm if swarm.dim() == 2 else swarm[None]
    if x.shape[1] != PARAM_COUNT:
        raise ValueError(f"a particle has {PARAM_COUNT} parameters, got {x.shape[1]}")
    n = x.shape[0]
    L = LAYOUT
    return SwarmViews(
        w_ih=x[:, L.w_ih[0]:L.w_ih[1]].view(n, INPUT, GATES),
        w_hh=x[:, L.w_hh[0]:L.w_hh[1]].view(n, HIDDEN, GATES),
        b_ih=x[:, L.b_ih[0]:L.b_ih[1]],
        b_hh=x[:, L.b_hh[0]:L.b_hh[1]],
        w_fc=x[:, L.w_fc[0]:L.w_fc[1]].view(n, HIDDEN, OUT),
        b_fc=x[:, L.b_fc[0]:L.b_fc[1]],
    )


class GRUGenerator(nn.Module):
    """One generator step: (canvas [B,784], h [B,28]) -> (mean [B,3] in 0..1, h' [B,28])."""

    def __init__(self) -> None:
        super().__init__()
        self.cell = nn.GRUCell(INPUT, HIDDEN)
        self.fc = nn.Linear(HIDDEN, OUT)

    def forward(self, image: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h_out = self.cell(image, h)
        return torch.sigmoid(self.fc(h_out)), h_out


def to_module(flat: torch.Tensor) -> GRUGenerator:
    """A GRUGenerator whose weights are the particle ``flat`` [D] (copied, float32)."""
    if flat.dim() != 1 or flat.numel() != PARAM_COUNT:
        raise ValueError(f"expected a flat particle of {PARAM_COUNT} numbers, got shape {tuple(flat.shape)}")
    m = GRUGenerator()
    with torch.no_grad():
        load_flat(m, flat.detach().float())
    return m


def load_flat(m: GRUGenerator, flat: torch.Tensor) -> None:
    """Copy the particle ``flat`` [D] into m's weights in place (the caller holds no_grad if m trains)."""
    v = views(flat[None])
    m.cell.weight_ih.copy_(v.w_ih[0].T)
    m.cell.weight_hh.copy_(v.w_hh[0].T)
    m.cell.bias_ih.copy_(v.b_ih[0])
    m.cell.bias_hh.copy_(v.b_hh[0])
    m.fc.weight.copy_(v.w_fc[0].T)
    m.fc.bias.copy_(v.b_fc[0])


def from_module(m: GRUGenerator) -> torch.Tensor:
    """The flat particle [D] of a GRUGenerator (inverse of ``to_module``)."""
    with torch.no_grad():
        parts = [m.cell.weight_ih.T, m.cell.weight_hh.T, m.cell.bias_ih, m.cell.bias_hh, m.fc.weight.T, m.fc.bias]
        return torch.cat([p.reshape(-1) for p in parts]).float().contiguous()


def group_of_each_parameter() -> torch.Tensor:
    """int8 [D]: 0 for GRU parameters, 1 for the output layer (for per-group bounds)."""
    g = torch.zeros(PARAM_COUNT, dtype=torch.int8)
    g[LAYOUT.w_fc[0]:] = 1
    return g
