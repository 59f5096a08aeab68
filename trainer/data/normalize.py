"""Put a pen trajectory into the MNIST frame, the way MNIST placed its digits.

MNIST (LeCun et al.) fitted each NIST digit into a 20x20 box keeping the aspect ratio, then
translated it so the centre of mass of its pixels sits at the centre of the 28x28 field. We do
the same to the trajectory:

1. scale uniformly about the bounding box of all pen-down points so the *ink* (centre line plus
   the stroke width) spans 20 px along its longer side;
2. translate so the centre of mass of the ink is at ``MNIST_COM``: first by the arc-length
   centroid of the strokes, then corrected by the centre of mass of the strokes rendered at that
   width (``render.render_strokes``), which accounts for overlaps and round caps.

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


def ink_centroid(strokes: list[np.ndarray]) -> tuple[float, float]:
    """Arc-length weighted centroid of the strokes: the ink's centre of mass if overlaps and caps are ignored."""
    segs = [(np.asarray(s, np.float64)[:-1], np.asarray(s, np.float64)[1:]) for s in strokes if len(s) > 1]
    if segs:
        a = np.vstack([x[0] for x in segs])
        b = np.vstack([x[1] for x in segs])
        w = np.linalg.norm(b - a, axis=1)
        if w.sum() > 0:
            c = ((a + b) / 2.0 * w[:, None]).sum(axis=0) / w.sum()
            return float(c[0]), float(c[1])
    c = np.vstack(strokes).mean(axis=0)
    return float(c[0]), float(c[1])


def normalize_strokes(strokes: list[np.ndarray], width_px: float = MNIST_STROKE_WIDTH_PX,
                      box_px: float = MNIST_BOX_PX, com: tuple[float, float] = MNIST_COM,
                      rendered_com: bool = True) -> list[np.ndarray]:
    """Strokes ([n,2] arrays, any units, y down) -> the same strokes in paper units (0..28), MNIST-placed.

    The centre of mass is first placed from the arc-length centroid; with ``rendered_com`` it is then
    corrected from the rendered ink (exact for overlaps and round caps, ~10 ms more).
    """
    if not strokes or any(len(s) == 0 for s in strokes):
        raise ValueError("normalize_strokes needs at least one non-empty stroke")
    pts = np.vstack([np.asarray(s, np.float64) for s in strokes])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    extent = float((hi - lo).max())
    scale = 0.0 if extent == 0 else (box_px - width_px) / extent
    out = [(np.asarray(s, np.float64) - lo) * scale for s in strokes]
    cx, cy = ink_centroid(out)
    out = [s + np.array([com[0] - cx, com[1] - cy]) for s in out]
    if rendered_com:
        cx, cy = centre_of_mass(render_strokes(out, width_px))
        out = [s + np.array([com[0] - cx, com[1] - cy]) for s in out]
    return out
