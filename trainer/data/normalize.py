"""Put a pen trajectory into the MNIST frame, the way MNIST placed its digits.

MNIST (LeCun et al.) fitted each NIST digit into a 20x20 box keeping the aspect ratio, then
translated it so the centre of mass of its pixels sits at the centre of the 28x28 field. We do
the same to the trajectory:

1. scale uniformly about the bounding box of all pen-down points so the *ink* (centre line plus
   the stroke width) spans 20 px along its longer side;
2. render the pen-down strokes at that width (``render.render_strokes``) and translate so the
   centre of mass of that ink is at ``MNIST_COM`` (repeated once, the rendering is sampled).

``MNIST_COM`` = (14.5, 14.5) in the paper frame: the measured centre of mass of the t10k images is
at pixel index (13.99, 14.01) (rows, cols), and pixel index c has its centre at x = c + 0.5.
"""

from __future__ import annotations

import numpy as np

from .render import centre_of_mass, render_strokes

MNIST_BOX_PX = 20.0
MNIST_COM = (14.5, 14.5)
# Measured: t10k ink mass / skeleton length (skimage), corrected for diagonal steps, is ~2.6 px.
MNIST_STROKE_WIDTH_PX = 2.6


def normalize_strokes(strokes: list[np.ndarray], width_px: float = MNIST_STROKE_WIDTH_PX,
                      box_px: float = MNIST_BOX_PX, com: tuple[float, float] = MNIST_COM) -> list[np.ndarray]:
    """Strokes ([n,2] arrays, any units, y down) -> the same strokes in paper units (0..28), MNIST-placed."""
    if not strokes or any(len(s) == 0 for s in strokes):
        raise ValueError("normalize_strokes needs at least one non-empty stroke")
    pts = np.vstack([np.asarray(s, np.float64) for s in strokes])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    extent = float((hi - lo).max())
    scale = 0.0 if extent == 0 else (box_px - width_px) / extent
    mid = (lo + hi) / 2.0
    out = [(np.asarray(s, np.float64) - mid) * scale + 14.0 for s in strokes]
    for _ in range(2):
        cx, cy = centre_of_mass(render_strokes(out, width_px))
        shift = np.array([com[0] - cx, com[1] - cy])
        out = [s + shift for s in out]
    return out
