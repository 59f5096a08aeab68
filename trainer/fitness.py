"""The fitness of the paper (Eq. 14) and its ablation (Eq. 20). Lower is better, as in the paper.

Eq. 13: psi(p, q) = p.q / (|p| |q| + eta).
Eq. 14: f = -alpha psi(P, P') - beta psi(Q, Q') + center_sign * gamma psi(M, M')
Eq. 20: F' = -lam psi(P, P') - (1 - lam) psi(Q, Q')

P' is the written image (28x28 flattened), P the shape target; Q' the generated trajectory (k x 3,
paper units, flattened), Q a human label sequence; M, M' the same with their centroid subtracted.
The fields of FitnessConfig are documented beside them; docs/training.md says why each choice.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

FITNESS_NAMES = ("eq14", "eq20")


@dataclass(frozen=True)
class FitnessConfig:
    """The fitness of one written result (recipe table ``[fitness]``); the defaults are the paper's Eq. 14."""

    name: str = "eq14"  # "eq14" (the paper's fitness) or "eq20" (its ablation without the centre term)
    alpha: float = 0.2  # Eq. 14 weight of the shape term psi(P, P')
    beta: float = 0.5  # Eq. 14 weight of the sequence term psi(Q, Q')
    gamma: float = 0.3  # Eq. 14 weight of the centred term psi(M, M')
    # Sign of the centred term: -1 rewards similarity (what the text says the term is for); +1 as printed
    center_sign: float = -1.0
    lam: float = 0.4  # Eq. 20: -lam psi(P, P') - (1 - lam) psi(Q, Q')
    label_combine: str = "mean"  # how the similarities to the five labels combine: "mean" or "max"
    # Which image P is: "sample" (one training image per noise draw, the paper's "a numeral sample"),
    # "mean" (the mean training image), or "nearest" (beyond the paper: the mean of the shape_topk best
    # cosines over all training images, "looks like some real digit"). The fit loop supplies P.
    shape_target: str = "sample"
    eta: float = 1e-8  # Eq. 13's guard against a zero norm
    shape_topk: int = 5  # shape_target="nearest": how many best-matching training images are averaged

    def __post_init__(self) -> None:
        if self.name not in FITNESS_NAMES:
            raise ValueError(f"name must be one of {', '.join(FITNESS_NAMES)}, got {self.name!r}")
        if self.center_sign not in (-1.0, 1.0):
            raise ValueError(f"center_sign must be -1 (reward similarity) or +1 (as printed), got {self.center_sign}")
        if self.label_combine not in ("mean", "max"):
            raise ValueError(f"label_combine must be 'mean' or 'max', got {self.label_combine!r}")
        if self.shape_target not in ("sample", "mean", "nearest"):
            raise ValueError(f"shape_target must be 'sample', 'mean' or 'nearest', got {self.shape_target!r}")
        if self.shape_topk < 1:
            raise ValueError(f"shape_topk must be >= 1, got {self.shape_topk}")
        if not self.eta > 0:
            raise ValueError(f"eta must be > 0, got {self.eta}")
        if not 0.0 <= self.lam <= 1.0:
            raise ValueError(f"lam must be in [0, 1], got {self.lam}")

    def as_dict(self) -> dict:
        return asdict(self)


def cosine(a: torch.Tensor, b: torch.Tensor, eta: float) -> torch.Tensor:
    """Eq. 13 over the last axis, broadcasting."""
    return (a * b).sum(-1) / (a.norm(dim=-1) * b.norm(dim=-1) + eta)


@dataclass
class Similarities:
    shape: torch.Tensor  # psi(P, P') [...]
    sequence: torch.Tensor  # combined psi(Q, Q') [...]
    centred: torch.Tensor  # combined psi(M, M') [...]


def similarities(image: torch.Tensor, target: torch.Tensor, traj: torch.Tensor, labels: torch.Tensor,
                 cfg: FitnessConfig) -> Similarities:
    """image [..., 784] and target (broadcastable to it); traj [..., k, 3]; labels [L, k, 3] (paper units)."""
    if labels.dim() != 3 or labels.shape[1:] != traj.shape[-2:]:
        raise ValueError(f"labels must be [L, {traj.shape[-2]}, 3] to match the trajectory, got {tuple(labels.shape)}")
    # psi(P, P') with the norms taken on the un-broadcast tensors (the target is shared by many images)
    if cfg.shape_target == "nearest":  # target: every training image [T, 784]
        cos = (image @ target.T) / (image.norm(dim=-1, keepdim=True) * target.norm(dim=-1) + cfg.eta)
        shape = cos.topk(min(cfg.shape_topk, target.shape[0]), dim=-1).values.mean(-1)
    else:
        dot = (image * target).sum(-1)
        shape = dot / (image.norm(dim=-1) * target.norm(dim=-1) + cfg.eta)
    lead = traj.shape[:-2]
    q = traj.reshape(*lead, 1, -1)  # [..., 1, 3k]
    ql = labels.reshape(labels.shape[0], -1)  # [L, 3k]
    m = (traj - traj.mean(-2, keepdim=True)).reshape(*lead, 1, -1)
    ml = (labels - labels.mean(1, keepdim=True)).reshape(labels.shape[0], -1)
    seq = cosine(q, ql, cfg.eta)  # [..., L]
    cen = cosine(m, ml, cfg.eta)
    if cfg.label_combine == "mean":
        seq, cen = seq.mean(-1), cen.mean(-1)
    else:
        seq, cen = seq.max(-1).values, cen.max(-1).values
    return Similarities(shape, seq, cen)


def eq14(s: Similarities, cfg: FitnessConfig) -> torch.Tensor:
    return -cfg.alpha * s.shape - cfg.beta * s.sequence + cfg.center_sign * cfg.gamma * s.centred


def eq20(s: Similarities, cfg: FitnessConfig) -> torch.Tensor:
    return -cfg.lam * s.shape - (1.0 - cfg.lam) * s.sequence


FITNESS_FUNCTIONS = {"eq14": eq14, "eq20": eq20}


def fitness(image: torch.Tensor, target: torch.Tensor, traj: torch.Tensor, labels: torch.Tensor,
            cfg: FitnessConfig) -> torch.Tensor:
    """Fitness [...] (lower is better) of written results against their targets and the labels."""
    return FITNESS_FUNCTIONS[cfg.name](similarities(image, target, traj, labels, cfg), cfg)
