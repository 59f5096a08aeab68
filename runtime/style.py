"""Per-sample handwriting style: a slant / width / height transform of the written trajectory.

Most of MNIST's variation within a digit is an affine change of one shape. The GRU writes in its
canonical frame; each sample draws a style from the distribution measured on the digit's training
images (``measure``), the arm writes the transformed points, and the camera image is mapped back to
the canonical frame (runtime/vision.py ``canonical_image``) before the GRU sees it, so the closed loop
is the one it was trained on and the CSO cannot train the style away.

A style is x' = cx + w (x - cx) + s (y - cy), y' = cy + h (y - cy) in the paper frame (y down,
pivot the canvas centre): log h, slant s and log w come from the Cholesky factor of each training
image's ink covariance relative to the mean covariance's (rows: y then x, so s is a shear of x by y).
Rotation is not separate: with second moments only it is not distinguishable from slant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np

CENTRE = 14.0  # pivot (paper units): the canvas centre, where MNIST puts the centre of mass
PARAMS = ("log_height", "slant", "log_width")
CLIP_SIGMA = 2.5  # draws beyond this Mahalanobis radius are pulled back onto it (no freak samples)


class StyleError(ValueError):
    """Style metadata or images that do not describe a style distribution."""


@dataclass(frozen=True)
class Style:
    log_height: float = 0.0
    slant: float = 0.0
    log_width: float = 0.0

    def matrix(self) -> np.ndarray:
        """2x2 A with (x', y') - c = A ((x, y) - c)."""
        return self._a.copy()

    @cached_property
    def _a(self) -> np.ndarray:
        return np.array([[math.exp(self.log_width), self.slant], [0.0, math.exp(self.log_height)]])

    @property
    def identity(self) -> bool:
        return self.log_height == 0.0 and self.slant == 0.0 and self.log_width == 0.0

    def apply(self, points: np.ndarray) -> np.ndarray:
        """[..., 3] canonical paper points -> styled ones (z unchanged). Not clipped: the caller clips."""
        return _affine(points, self._a)

    def invert(self, points: np.ndarray) -> np.ndarray:
        """The inverse of `apply`."""
        return _affine(points, np.linalg.inv(self.matrix()))

    @lru_cache(maxsize=4)  # noqa: B019 (a few frozen styles per sample, each asked once per step)
    def canonical_from_paper(self, px_per_unit: float) -> np.ndarray:
        """2x3 affine (cv2.warpAffine's M) taking an image of the styled paper, ``px_per_unit`` pixels per
        paper unit (pixel centres at (j + 0.5) / px_per_unit), to the canonical frame: dst(p) = src(M p)."""
        a = self._a
        c = CENTRE * px_per_unit
        # src = c + A (dst - c) in pixel-centre coordinates u = px_per_unit * x - 0.5
        off = (c - 0.5) - a @ np.array([c - 0.5, c - 0.5])
        return np.hstack([a, off[:, None]])


def _affine(points: np.ndarray, a: np.ndarray) -> np.ndarray:
    p = np.array(points, dtype=np.float64, copy=True)
    xy = p[..., :2] - CENTRE
    p[..., 0] = CENTRE + a[0, 0] * xy[..., 0] + a[0, 1] * xy[..., 1]
    p[..., 1] = CENTRE + a[1, 0] * xy[..., 0] + a[1, 1] * xy[..., 1]
    return p


@dataclass(frozen=True)
class StyleDistribution:
    """Zero-mean Gaussian over (log_height, slant, log_width): the writer is the centre of its digit's styles."""

    cov: tuple[tuple[float, ...], ...]
    images: int = 0
    scale: float = 1.0  # the measured spread was multiplied by this (provenance; cov already holds it)

    def __post_init__(self) -> None:
        c = np.asarray(self.cov, dtype=np.float64)
        if c.shape != (3, 3) or not np.isfinite(c).all() or not np.allclose(c, c.T, atol=1e-9):
            raise StyleError(f"style covariance must be a finite symmetric 3x3, got {c.tolist()}")
        if np.linalg.eigvalsh(c).min() < -1e-12:
            raise StyleError("style covariance must be positive semi-definite")

    def sample(self, rng: np.random.Generator) -> Style:
        c = np.asarray(self.cov)
        w, v = np.linalg.eigh(c)
        e = rng.standard_normal(3)
        r = float(np.linalg.norm(e))
        if r > CLIP_SIGMA:
            e = e * (CLIP_SIGMA / r)
        x = v @ (np.sqrt(np.clip(w, 0.0, None)) * e)
        return Style(*map(float, x))

    def as_metadata(self) -> dict:
        return {"params": list(PARAMS), "cov": [[float(f"{v:.6g}") for v in row] for row in self.cov],
                "images": self.images, "scale": self.scale, "clip_sigma": CLIP_SIGMA, "pivot": [CENTRE, CENTRE]}

    @classmethod
    def from_metadata(cls, d: dict) -> StyleDistribution:
        if not isinstance(d, dict) or d.get("params") != list(PARAMS) or "cov" not in d:
            raise StyleError(f"style metadata must name params {list(PARAMS)} and a 3x3 'cov'")
        if d.get("pivot", [CENTRE, CENTRE]) != [CENTRE, CENTRE] or d.get("clip_sigma", CLIP_SIGMA) != CLIP_SIGMA:
            raise StyleError("style metadata uses another pivot or clip radius than this runtime")
        try:
            cov = tuple(tuple(float(v) for v in row) for row in d["cov"])
        except (TypeError, ValueError):
            raise StyleError("style 'cov' must be a 3x3 list of numbers") from None
        return cls(cov=cov, images=int(d.get("images", 0)), scale=float(d.get("scale", 1.0)))


def _cholesky_yx(img: np.ndarray) -> tuple[float, float, float]:
    """(a, b, c) of the ink covariance's Cholesky factor in (y, x) order: y = a u, x = b u + c v."""
    w = np.asarray(img, dtype=np.float64)
    total = w.sum()
    if not total > 0:
        raise StyleError("an image without ink has no style")
    g = np.arange(w.shape[0]) + 0.5
    my, mx = (w.sum(1) @ g) / total, (w.sum(0) @ g) / total
    dy, dx = g[:, None] - my, g[None, :] - mx
    cyy, cxx, cxy = (w * dy * dy).sum() / total, (w * dx * dx).sum() / total, (w * dx * dy).sum() / total
    a = np.sqrt(cyy)
    b = cxy / a
    return a, b, float(np.sqrt(max(cxx - b * b, 1e-12)))


def style_params(images: np.ndarray) -> np.ndarray:
    """[n, 3] (log_height, slant, log_width) of each image relative to the set's mean ink covariance."""
    abc = np.array([_cholesky_yx(im) for im in images])
    a, b, c = abc.T
    cov_mean = np.array([[np.mean(a * a), np.mean(a * b)], [np.mean(a * b), np.mean(b * b + c * c)]])
    am = np.sqrt(cov_mean[0, 0])
    bm = cov_mean[0, 1] / am
    cm = np.sqrt(cov_mean[1, 1] - bm * bm)
    # A_j = L_j L_mean^-1 = [[a/am, 0], [b/am - c bm / (am cm), c/cm]] in (y, x): x' = (c/cm) x + slant y
    return np.column_stack([np.log(a / am), (b - c * bm / cm) / am, np.log(c / cm)])


def measure(images: np.ndarray, scale: float = 1.0) -> StyleDistribution:
    """The style distribution of a set of [n, 28, 28] images of one digit (n >= 3); ``scale`` multiplies its
    spread (1 = as measured)."""
    imgs = np.asarray(images)
    if imgs.ndim != 3 or len(imgs) < 3:
        raise StyleError(f"measuring a style needs [n >= 3, 28, 28] images, got shape {imgs.shape}")
    p = style_params(imgs)
    if not (np.isfinite(scale) and scale >= 0):
        raise StyleError(f"style scale must be a finite number >= 0, got {scale}")
    cov = np.cov(p, rowvar=False) * scale * scale
    return StyleDistribution(cov=tuple(tuple(float(v) for v in row) for row in cov), images=len(imgs), scale=scale)
