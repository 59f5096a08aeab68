"""The simulated writer: the in-training stand-in for arm + camera (docs/contracts.md).

It renders what the runtime's camera pipeline W(.) returns: the fraction of each 28x28 paper pixel
covered by the union of the inked capsules (segment + round caps, width ``Pen.width_px(z)``; no ink
when z >= contact_z). Segment semantics follow the contract: Q_1 only places the brush; segment i
(i >= 2) goes from Q_{i-1} to Q_i with the width of z_i.

Fast path (batched, torch): each paper pixel is split into ``s x s`` sub-pixels; a sub-pixel's
coverage by one capsule is the box-filtered signed distance ``clamp((r - d) * s + 1/2, 0, 1)`` (exact
for a straight edge crossing the sub-pixel), the union of capsules is the max, and the paper pixel is
the mean of its sub-pixels. x and y of the grid are separate 1-D arrays that broadcast (measured
4-8x faster than (x, y) pairs on a last axis).

Slow path (`reference_render`): per pixel, point-sample the exact union on a fine grid (default
32 x 32 per pixel) with runtime/render.py. Used by the tests to bound the error of the fast path.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from firmware_proto.profile import Pen, load_profile
from runtime.curve import POLYLINE, Curve, inked_mask, segment_path
from runtime.digits import CANVAS
from runtime.render import render_trajectory as runtime_render_trajectory


def default_pen() -> Pen:
    return load_profile().pen


def width_px(z: torch.Tensor, pen: Pen) -> torch.Tensor:
    """Vectorised `Pen.width_px`: 0 at/above contact, linear from contact width to the width at z=0."""
    press = (pen.contact_z - z.clamp(min=0.0)) / pen.contact_z
    w = pen.width_at_contact_px + press * (pen.width_at_zero_px - pen.width_at_contact_px)
    return torch.where(z >= pen.contact_z, torch.zeros_like(w), w)


@dataclass(frozen=True)
class Randomisation:
    """Domain randomisation of the simulated writer (all off by default). Recorded in model metadata.

    width_jitter: stroke width multiplied by U(1 - a, 1 + a) per drawn trajectory.
    point_jitter_px: std of Gaussian error (paper px) of where the arm actually puts each point
        (the fitness still sees the commanded Q; only the ink moves). Models servo error/lag.
    blur_sigma_px: Gaussian blur of the observed 28x28 image (camera focus / ink bleed).
    pixel_noise: std of a fixed per-draw additive noise image on the observed image (sensor noise).
    """

    width_jitter: float = 0.0
    point_jitter_px: float = 0.0
    blur_sigma_px: float = 0.0
    pixel_noise: float = 0.0

    def __post_init__(self) -> None:
        for k, v in asdict(self).items():
            if not (v >= 0.0 and math.isfinite(v)):
                raise ValueError(f"{k} must be a finite number >= 0, got {v}")
        if self.width_jitter >= 1.0:
            raise ValueError(f"width_jitter must be < 1, got {self.width_jitter}")

    @property
    def active(self) -> bool:
        return any(v > 0 for v in asdict(self).values())


@dataclass
class WriterConfig:
    pen: Pen = field(default_factory=default_pen)
    supersample: int = 2
    randomisation: Randomisation = field(default_factory=Randomisation)
    curve: Curve = POLYLINE  # the pen's path through the points (runtime/curve.py)

    def as_metadata(self) -> dict:
        return {"model": "capsule-coverage", "supersample": self.supersample, **asdict(self.randomisation),
                "curve": self.curve.as_metadata()}


def _grid(s: int, device: torch.device | None = None) -> torch.Tensor:
    """Sub-pixel centres along one axis, paper units: (j + 0.5) / s for j in 0..28s-1."""
    return (torch.arange(CANVAS * s, dtype=torch.float32, device=device) + 0.5) / s


def capsule_coverage(ax: torch.Tensor, ay: torch.Tensor, bx: torch.Tensor, by: torch.Tensor, r: torch.Tensor,
                     s: int) -> torch.Tensor:
    """Sub-pixel coverage [B, 28s, 28s] of B capsules from (ax, ay) to (bx, by) with radius r (paper px)."""
    g = _grid(s, ax.device)
    dx = (bx - ax)[:, None, None]
    dy = (by - ay)[:, None, None]
    px = (g[None, :] - ax[:, None])[:, None, :]  # [B, 1, W]
    py = (g[None, :] - ay[:, None])[:, :, None]  # [B, H, 1]
    inv_len2 = 1.0 / (dx * dx + dy * dy).clamp(min=1e-12)
    t = ((px * dx + py * dy) * inv_len2).clamp(0.0, 1.0)
    ex = px - t * dx
    ey = py - t * dy
    d = torch.sqrt(ex * ex + ey * ey)
    cov = ((r[:, None, None] - d) * s + 0.5).clamp(0.0, 1.0)
    return cov * (r[:, None, None] > 0)


def downsample(sub: torch.Tensor, s: int) -> torch.Tensor:
    """[B, 28s, 28s] sub-pixel coverage -> [B, 28, 28] paper-pixel coverage (mean of sub-pixels)."""
    if s == 1:
        return sub
    return torch.nn.functional.avg_pool2d(sub[:, None], s)[:, 0]


def gaussian_kernel(sigma: float) -> torch.Tensor:
    rad = max(1, int(math.ceil(3 * sigma)))
    x = torch.arange(-rad, rad + 1, dtype=torch.float32)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def blur(img: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of [B, 28, 28] images (zero padding: ink past the edge is lost)."""
    if sigma <= 0:
        return img
    k = gaussian_kernel(sigma).to(img)
    rad = (k.numel() - 1) // 2
    x = img[:, None]
    x = torch.nn.functional.conv2d(x, k.view(1, 1, 1, -1), padding=(0, rad))
    x = torch.nn.functional.conv2d(x, k.view(1, 1, -1, 1), padding=(rad, 0))
    return x[:, 0]


class BatchCanvas:
    """B canvases drawn segment by segment (the writer's state during a batched rollout)."""

    def __init__(self, batch: int, cfg: WriterConfig, width_scale: torch.Tensor | None = None) -> None:
        s = cfg.supersample
        if s < 1:
            raise ValueError(f"writer supersample must be >= 1, got {s}")
        self.cfg = cfg
        self.sub = torch.zeros(batch, CANVAS * s, CANVAS * s)
        self.width_scale = width_scale

    def draw(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """Ink the segments a -> b ([B, 3] paper units; width from b's z). Returns the new [B, 28, 28] image."""
        w = width_px(b[:, 2], self.cfg.pen)
        if self.width_scale is not None:
            w = w * self.width_scale
        cov = capsule_coverage(a[:, 0], a[:, 1], b[:, 0], b[:, 1], 0.5 * w, self.cfg.supersample)
        torch.maximum(self.sub, cov, out=self.sub)
        return self.image()

    def draw_segment(self, points: torch.Tensor, inked: torch.Tensor, i: int) -> torch.Tensor:
        """Ink segment i of ``points`` [B, k, 3] (drawn positions; ``inked`` [B, k]) along the writer's curve
        (runtime/curve.py), width from point i's z. Returns the new [B, 28, 28] image."""
        path = segment_path(points, inked, i, self.cfg.curve)
        w = width_px(points[:, i, 2], self.cfg.pen)
        if self.width_scale is not None:
            w = w * self.width_scale
        for j in range(path.shape[1] - 1):
            cov = capsule_coverage(path[:, j, 0], path[:, j, 1], path[:, j + 1, 0], path[:, j + 1, 1], 0.5 * w,
                                   self.cfg.supersample)
            torch.maximum(self.sub, cov, out=self.sub)
        return self.image()

    def image(self) -> torch.Tensor:
        return downsample(self.sub, self.cfg.supersample)


def segments_due(i: int, k: int, curve: Curve) -> list[int]:
    """The segments (j >= 1) inked right after point i (0-based) of k is emitted (`Curve.due`)."""
    return [j for j in curve.due(i, k) if j >= 1]


def render_batch(points: torch.Tensor, cfg: WriterConfig | None = None) -> torch.Tensor:
    """Final images [B, 28, 28] of B trajectories [B, k, 3] (paper units), no randomisation."""
    cfg = cfg or WriterConfig()
    if points.dim() != 3 or points.shape[2] != 3:
        raise ValueError(f"points must be [B, k, 3], got {tuple(points.shape)}")
    pts = points.float()
    canvas = BatchCanvas(pts.shape[0], cfg)
    img = canvas.image()
    ink = inked_mask(pts, cfg.pen.contact_z)
    for i in range(1, pts.shape[1]):
        img = canvas.draw_segment(pts, ink, i)
    return img


def render_trajectory(points: np.ndarray, pen: Pen | None = None, supersample: int = 2,
                      curve: Curve = POLYLINE) -> np.ndarray:
    """The 28x28 float32 image (1 = ink) the writer produces for one trajectory ``points`` [k, 3] (paper units)."""
    p = np.asarray(points, dtype=np.float32)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be [k, 3], got shape {p.shape}")
    cfg = WriterConfig(pen=pen or default_pen(), supersample=supersample, curve=curve)
    with torch.no_grad():
        return render_batch(torch.from_numpy(p)[None], cfg)[0].numpy()


def reference_render(points: np.ndarray, pen: Pen | None = None, samples: int = 32,
                     curve: Curve = POLYLINE) -> np.ndarray:
    """Slow exact-ish reference: per pixel, the fraction of ``samples x samples`` points inside any capsule.

    This is runtime/render.py's numpy point-sampling renderer (the one the camera pipeline is matched to),
    independent of the fast path's torch box-filtered distance."""
    return runtime_render_trajectory(np.asarray(points, dtype=np.float64), pen or default_pen(), supersample=samples,
                                     curve=curve)
