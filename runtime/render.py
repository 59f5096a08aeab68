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

import math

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
        # (r0, r1, c0, c1) paper pixels of each capsule since clear(), one append per capsule; image() and
        # take_changed() fold the part they have not seen yet
        self._rects: list[tuple[int, int, int, int]] = []
        self._pooled = self._handed = 0  # how many of _rects image() / take_changed() have folded
        self._erased: tuple[int, int, int, int] | None = None  # what clear() blanked, not yet handed out

    def clear(self) -> None:
        erased = _union(self._rects, 0)
        if erased is not None:  # what was inked is now blank: a change for take_changed()
            self._erased = erased if self._erased is None else _union([self._erased, erased], 0)
        self.mask[:] = False
        self._image[:] = 0.0
        self._rects = []
        self._pooled = self._handed = 0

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
        c0 = max(math.floor((min(x0, x1) - radius) * ss), 0)
        c1 = min(math.ceil((max(x0, x1) + radius) * ss) + 1, n)
        r0 = max(math.floor((min(y0, y1) - radius) * ss), 0)
        r1 = min(math.ceil((max(y0, y1) + radius) * ss) + 1, n)
        if c0 >= c1 or r0 >= r1:
            return
        # the same arithmetic as the plain expressions (t = clip((p . d) / |d|^2, 0, 1), e = p - t d,
        # |e|^2 <= r^2), in place: at these sizes numpy's per-call and allocation costs are most of the work
        px = self._c[c0:c1][None, :] - x0
        py = self._c[r0:r1][:, None] - y0
        dx, dy = x1 - x0, y1 - y0
        ll = dx * dx + dy * dy
        if ll > 0.0:
            t = np.add(px * dx, py * dy)
            np.divide(t, ll, t)
            np.maximum(t, 0.0, out=t)
            np.minimum(t, 1.0, out=t)  # = np.clip(t, 0, 1), NaN kept
            ex = np.multiply(t, dx)
            np.subtract(px, ex, ex)
            np.multiply(t, dy, t)
            ey = np.subtract(py, t, t)
        else:
            ex, ey = np.broadcast_arrays(px, py)
        d2 = np.multiply(ex, ex)
        np.add(d2, np.multiply(ey, ey), d2)
        self.mask[r0:r1, c0:c1] |= d2 <= radius * radius
        self._rects.append((r0 // ss, -(-r1 // ss), c0 // ss, -(-c1 // ss)))

    def take_changed(self) -> tuple[int, int, int, int]:
        """(r0, r1, c0, c1) paper pixels holding every sample inked (or erased by clear) since the last call
        (all zero: none), so a consumer of the mask (vision.CanonicalView) redoes only that part."""
        new = _union(self._rects, self._handed)
        self._handed = len(self._rects)
        if self._erased is not None:
            new = self._erased if new is None else _union([self._erased, new], 0)
            self._erased = None
        return (0, 0, 0, 0) if new is None else new

    def board_image(self) -> np.ndarray:
        """The 280x280 binary view as uint8 (255 = ink), the renderer's analogue of the rectified camera view."""
        return self.mask.astype(np.uint8) * 255

    def image(self) -> np.ndarray:
        """28x28 float32 in [0, 1], 1 = ink (fraction of each paper pixel covered). A copy; only the
        pixels a segment touched since the last call are pooled again."""
        dirty = _union(self._rects, self._pooled)
        if dirty is not None:
            r0, r1, c0, c1 = dirty
            ss = self.ss
            self._image[r0:r1, c0:c1] = pool_coverage(self.mask[r0 * ss:r1 * ss, c0 * ss:c1 * ss], ss)
            self._pooled = len(self._rects)
        return self._image.copy()


def _union(rects: list[tuple[int, int, int, int]], start: int) -> tuple[int, int, int, int] | None:
    """The bounding rectangle of rects[start:] (None if there are none)."""
    if start >= len(rects):
        return None
    if start == len(rects) - 1:
        return rects[start]
    r0, r1, c0, c1 = zip(*rects[start:], strict=True)
    return min(r0), max(r1), min(c0), max(c1)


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
