"""Pixel coverage of inked capsules for the data layer, on top of runtime/render.py's CoverageCanvas.

Used to place trajectories by the centre of mass of their ink and to check labels against MNIST.
Pixel (r, c) covers x in [c, c+1), y in [r, r+1); its value is the fraction of its area under ink,
sampled on an s x s grid per pixel (the runtime renderer, at this module's coarser default s = 4).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from runtime.render import CoverageCanvas

SUPERSAMPLE = 4  # the data layer only needs centres of mass and shape checks: 4x4 samples per pixel suffice


def render_strokes(strokes: list[np.ndarray], width_px: float, size: int = 28,
                   supersample: int = SUPERSAMPLE) -> np.ndarray:
    """Coverage of pen-down polylines (each [n,2] in paper units) drawn with a constant width."""
    canvas = CoverageCanvas(None, supersample, size)
    for s in strokes:
        s = np.asarray(s, np.float64).reshape(-1, 2)
        if len(s) == 1:
            s = np.vstack([s, s])  # a dot still leaves a round blot
        for a, b in zip(s[:-1], s[1:], strict=True):
            canvas.add_capsule(a, b, width_px / 2.0)
    return canvas.image()


def render_points(points: np.ndarray, width_of_z: Callable[[float], float], size: int = 28,
                  supersample: int = SUPERSAMPLE) -> np.ndarray:
    """Coverage of a k-point trajectory [k,3] under the segment semantics of docs/contracts.md.

    Q_1 only places the brush; segment i (Q_{i-1} -> Q_i) is drawn with width ``width_of_z(z_i)``,
    which is 0 (no ink) for a pen-up point.
    """
    q = np.asarray(points, np.float64)
    canvas = CoverageCanvas(None, supersample, size)
    for i in range(1, len(q)):
        canvas.add_capsule(q[i - 1, :2], q[i, :2], width_of_z(float(q[i, 2])) / 2.0)
    return canvas.image()


def centre_of_mass(img: np.ndarray) -> tuple[float, float]:
    """(x, y) centre of mass in the paper frame (pixel centres at c+0.5, r+0.5)."""
    img = np.asarray(img, np.float64)
    m = img.sum()
    if m <= 0:
        raise ValueError("centre of mass of an empty image")
    c = np.arange(img.shape[1]) + 0.5
    r = np.arange(img.shape[0]) + 0.5
    return float((img.sum(axis=0) * c).sum() / m), float((img.sum(axis=1) * r).sum() / m)
