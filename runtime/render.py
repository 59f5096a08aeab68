"""Coverage renderer: what a trajectory leaves on the paper, without hardware (numpy only).

This is the contract's W(.) computed from geometry instead of a camera (docs/contracts.md,
"Camera -> 28x28"): each inked segment is a capsule (a segment with round caps) of width
`Pen.width_px(z)`; the 28x28 value of a paper pixel is the fraction of it covered by the union
of the capsules. We sample that fraction on the same 10x10-per-pixel grid the vision pipeline
rectifies to (280x280, sample centres at (j + 0.5) / 10), so a perfect camera image and this
renderer give the same numbers: binarise at 280x280, then an exact 10x10 box mean (what
cv2.INTER_AREA does for an integer factor).
"""

from __future__ import annotations

import cv2
import numpy as np

from firmware_proto.profile import Pen
from runtime.curve import POLYLINE, Curve, trajectory_paths
from runtime.digits import CANVAS

SUPERSAMPLE = 10  # samples per paper unit per axis: the vision pipeline's 280 / 28


class CoverageCanvas:
    """An incremental canvas: add inked segments, read the 28x28 coverage image at any time.

    The union of capsules cannot be formed from per-pixel fractions, so the canvas keeps the
    binary 280x280 mask and pools it on demand. This is the one numpy capsule renderer for single
    trajectories (trainer/data/render.py builds on it; trainer/writer.py is the batched torch path).
    ``pen`` may be None when only `add_capsule` (explicit radii) is used.
    """

    def __init__(self, pen: Pen | None, supersample: int = SUPERSAMPLE, size: int = CANVAS) -> None:
        self.pen = pen
        self.ss = supersample
        self.size = size
        n = size * supersample
        self.mask = np.zeros((n, n), dtype=bool)
        # Sample centres in paper units, shared by every segment.
        self._c = (np.arange(n, dtype=np.float64) + 0.5) / supersample
        self._image = np.zeros((size, size), np.float32)
        self._dirty: list[int] | None = None  # [r0, r1, c0, c1] in paper pixels not yet pooled

    def clear(self) -> None:
        self.mask[:] = False
        self._image[:] = 0.0
        self._dirty = None

    def add_segment(self, p0: tuple[float, float], p1: tuple[float, float], z: float) -> None:
        """Ink the capsule from p0 to p1 (paper units) drawn at brush height z (no ink if pen up)."""
        if self.pen is None:
            raise ValueError("CoverageCanvas.add_segment needs a pen (construct the canvas with one)")
        w = self.pen.width_px(float(z))
        if w <= 0.0:
            return
        self.add_capsule(p0, p1, w / 2.0)

    def add_path(self, path: np.ndarray, z: float) -> None:
        """Ink a segment's path ([m + 1, 2] paper units, runtime/curve.py) at brush height z."""
        if self.pen is None:
            raise ValueError("CoverageCanvas.add_path needs a pen (construct the canvas with one)")
        w = self.pen.width_px(float(z))
        for j in range(len(path) - 1):
            self.add_capsule(path[j], path[j + 1], w / 2.0)

    def add_capsule(self, p0: tuple[float, float], p1: tuple[float, float], radius: float) -> None:
        """Ink every sample within ``radius`` (paper units) of the segment p0 -> p1 (round caps)."""
        if radius <= 0.0:
            return
        x0, y0 = float(p0[0]), float(p0[1])
        x1, y1 = float(p1[0]), float(p1[1])
        ss, n = self.ss, self.mask.shape[0]
        # Only the samples inside the capsule's bounding box can be inked.
        c0 = max(int(np.floor((min(x0, x1) - radius) * ss)), 0)
        c1 = min(int(np.ceil((max(x0, x1) + radius) * ss)) + 1, n)
        r0 = max(int(np.floor((min(y0, y1) - radius) * ss)), 0)
        r1 = min(int(np.ceil((max(y0, y1) + radius) * ss)) + 1, n)
        if c0 >= c1 or r0 >= r1:
            return
        px = self._c[c0:c1][None, :] - x0
        py = self._c[r0:r1][:, None] - y0
        dx, dy = x1 - x0, y1 - y0
        ll = dx * dx + dy * dy
        if ll > 0.0:
            t = np.clip((px * dx + py * dy) / ll, 0.0, 1.0)
            ex, ey = px - t * dx, py - t * dy
        else:
            ex, ey = px, py
        self.mask[r0:r1, c0:c1] |= ex * ex + ey * ey <= radius * radius
        pr0, pr1, pc0, pc1 = r0 // ss, -(-r1 // ss), c0 // ss, -(-c1 // ss)
        d = self._dirty
        self._dirty = [pr0, pr1, pc0, pc1] if d is None else [min(d[0], pr0), max(d[1], pr1), min(d[2], pc0),
                                                              max(d[3], pc1)]

    def board_image(self) -> np.ndarray:
        """The 280x280 binary view as uint8 (255 = ink), the renderer's analogue of the rectified camera view."""
        return self.mask.astype(np.uint8) * 255

    def image(self) -> np.ndarray:
        """28x28 float32 in [0, 1], 1 = ink (fraction of each paper pixel covered). A copy; only the
        pixels a segment touched since the last call are pooled again."""
        if self._dirty is not None:
            r0, r1, c0, c1 = self._dirty
            ss = self.ss
            self._image[r0:r1, c0:c1] = pool_coverage(self.mask[r0 * ss:r1 * ss, c0 * ss:c1 * ss], ss)
            self._dirty = None
        return self._image.copy()


def pool_coverage(mask: np.ndarray, ss: int) -> np.ndarray:
    """Exact ss x ss box mean of a binary mask -> float32 coverage (cv2.INTER_AREA at an integer factor
    is exactly this mean, and much faster than a numpy reshape-mean)."""
    rows, cols = mask.shape[0] // ss, mask.shape[1] // ss
    return cv2.resize(mask.view(np.uint8).astype(np.float32), (cols, rows), interpolation=cv2.INTER_AREA)


def render_trajectory(points: np.ndarray, pen: Pen, supersample: int = SUPERSAMPLE,
                      curve: Curve = POLYLINE) -> np.ndarray:
    """28x28 coverage of a whole trajectory Q_1..Q_k ([k, 3] paper units), segment semantics of the contract:
    Q_1 only places the brush; segment i (i >= 2) goes Q_{i-1} -> Q_i at height z_i along ``curve``."""
    canvas = CoverageCanvas(pen, supersample)
    q = np.asarray(points, dtype=np.float64)
    for i, path in trajectory_paths(q, pen.contact_z, curve):
        canvas.add_path(path, q[i, 2])
    return canvas.image()
