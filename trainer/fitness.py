"""The fitness of the paper (Eq. 14) and its ablation (Eq. 20). Lower is better, as in the paper.

Eq. 13: psi(p, q) = p.q / (|p| |q| + eta).
Eq. 14: f = -alpha psi(P, P') - beta psi(Q, Q') + center_sign * gamma psi(M, M')
Eq. 20: F' = -lam psi(P, P') - (1 - lam) psi(Q, Q')

P' is the written image (28x28 flattened), P the shape target; Q' the generated trajectory (k x 3,
paper units, flattened), Q a human label sequence; M, M' the same with their centroid subtracted.
Choices (docs/training.md explains each):
- ``center_sign`` -1 (default) rewards similarity of the centred trajectories, which is what the text
  says the term is for; +1 is the sign as printed in Eq. 14.
- ``label_combine``: how the five labels combine: "mean" (default) or "max" of the similarities.
- ``shape_target``: which image P is: "sample" (default: one training image per noise draw, the
  paper's "a numeral sample"), "mean" (the mean training image), or "nearest" (beyond the paper:
  psi(P, P') is the mean of the ``shape_topk`` best cosines over all training images, i.e. "looks
  like some real digit" rather than "overlaps one random digit"). The fit loop supplies P.
- ``diversity`` (beyond the paper, default 0): the fitness of one evaluation is lowered by
  ``diversity`` x the spread of its R written images (draw_spread: mean cosine distance of each to
  their mean image). With shape_target="nearest" each draw must still look like some real digit, so
  the generator is pushed to write different real-looking digits from different noise, not one.
- ``draw_combine`` (beyond the paper): how the fitness of the noise draws of one evaluation combine:
  "mean" (default) or "worst_half" (the mean of the worse half: a generator whose unlucky draws
  write an unreadable digit scores worse than one that is reliably good).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch

FITNESS_NAMES = ("eq14", "eq20")


@dataclass(frozen=True)
class FitnessConfig:
    name: str = "eq14"
    alpha: float = 0.2
    beta: float = 0.5
    gamma: float = 0.3
    center_sign: float = -1.0
    lam: float = 0.4
    label_combine: str = "mean"
    shape_target: str = "sample"
    eta: float = 1e-8
    # Options beyond the paper (issue 7); the defaults are the paper's setting.
    shape_blur_px: float = 0.0  # Gaussian blur sigma of P and P' before psi(P, P'): signal before strokes overlap
    seq_metric: str = "cosine"  # "cosine" (Eq. 13) or "distance": exp(-mean_i |Q_i - Q'_i|^2 / (2 sigma^2))
    seq_sigma_px: float = 4.0  # sigma of the "distance" similarity, in paper px (z scaled by 28/5)
    shape_topk: int = 5  # shape_target="nearest": how many best-matching training images are averaged
    draw_combine: str = "mean"  # "mean" (paper) or "worst_half" over the noise draws of one evaluation
    diversity: float = 0.0  # weight of the draws' spread (draw_spread) subtracted from the fitness; paper: 0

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
        if self.draw_combine not in ("mean", "worst_half"):
            raise ValueError(f"draw_combine must be 'mean' or 'worst_half', got {self.draw_combine!r}")
        if not (math.isfinite(self.diversity) and self.diversity >= 0):
            raise ValueError(f"diversity must be >= 0, got {self.diversity}")
        if not self.eta > 0:
            raise ValueError(f"eta must be > 0, got {self.eta}")
        if self.seq_metric not in ("cosine", "distance"):
            raise ValueError(f"seq_metric must be 'cosine' or 'distance', got {self.seq_metric!r}")
        if not (self.shape_blur_px >= 0 and self.seq_sigma_px > 0):
            raise ValueError("shape_blur_px must be >= 0 and seq_sigma_px > 0")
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
    if cfg.shape_blur_px > 0:
        image, target = _blurred(image, cfg.shape_blur_px), _blurred(target, cfg.shape_blur_px)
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
    if cfg.seq_metric == "distance":
        seq = _distance_similarity(traj, labels, cfg.seq_sigma_px)
        cen = _distance_similarity(traj - traj.mean(-2, keepdim=True), labels - labels.mean(1, keepdim=True),
                                   cfg.seq_sigma_px)
    else:
        seq = cosine(q, ql, cfg.eta)  # [..., L]
        cen = cosine(m, ml, cfg.eta)
    if cfg.label_combine == "mean":
        seq, cen = seq.mean(-1), cen.mean(-1)
    else:
        seq, cen = seq.max(-1).values, cen.max(-1).values
    return Similarities(shape, seq, cen)


_PX_PER_UNIT = torch.tensor([1.0, 1.0, 28.0 / 5.0])  # z (0..5) on the scale of x, y (0..28)


def _distance_similarity(traj: torch.Tensor, labels: torch.Tensor, sigma_px: float) -> torch.Tensor:
    """exp(-mean_i |Q_i - Q'_i|^2 / (2 sigma^2)) per label: [..., L]. Unlike the uncentred cosine of
    all-positive coordinates (~0.98 for almost anything) it is not saturated and not scale-invariant."""
    d = (traj[..., None, :, :] - labels) * _PX_PER_UNIT.to(traj)  # [..., L, k, 3]
    return torch.exp(-(d * d).sum(-1).mean(-1) / (2 * sigma_px * sigma_px))


def _blurred(img: torch.Tensor, sigma: float) -> torch.Tensor:
    from .writer import blur

    lead = img.shape[:-1]
    return blur(img.reshape(-1, 28, 28), sigma).reshape(*lead, 784)


def eq14(s: Similarities, cfg: FitnessConfig) -> torch.Tensor:
    return -cfg.alpha * s.shape - cfg.beta * s.sequence + cfg.center_sign * cfg.gamma * s.centred


def eq20(s: Similarities, cfg: FitnessConfig) -> torch.Tensor:
    return -cfg.lam * s.shape - (1.0 - cfg.lam) * s.sequence


FITNESS_FUNCTIONS = {"eq14": eq14, "eq20": eq20}


def fitness(image: torch.Tensor, target: torch.Tensor, traj: torch.Tensor, labels: torch.Tensor,
            cfg: FitnessConfig) -> torch.Tensor:
    """Fitness [...] (lower is better) of written results against their targets and the labels."""
    return FITNESS_FUNCTIONS[cfg.name](similarities(image, target, traj, labels, cfg), cfg)


def combine_draws(f: torch.Tensor, cfg: FitnessConfig) -> torch.Tensor:
    """[P, R] fitness of R noise draws -> [P]: their mean, or the mean of the worse (higher) half."""
    if cfg.draw_combine == "mean" or f.shape[-1] == 1:
        return f.mean(-1)
    return f.topk((f.shape[-1] + 1) // 2, dim=-1).values.mean(-1)


def draw_spread(images: torch.Tensor, eta: float = 1e-8) -> torch.Tensor:
    """[P, R, 784] written images of R noise draws -> [P]: mean over r of 1 - psi(P'_r, mean_r P'_r)."""
    centre = images.mean(-2, keepdim=True)
    return (1.0 - cosine(images, centre, eta)).mean(-1)
