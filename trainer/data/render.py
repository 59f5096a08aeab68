"""A small numpy rasteriser: pixel coverage of inked capsules (segments with round caps) in the paper frame.

Used by the data layer to place trajectories by the centre of mass of their ink and to check labels
against MNIST. Pixel (r, c) covers x in [c, c+1), y in [r, r+1); its value is the fraction of its
area under ink, estimated on an s x s grid of sub-pixel samples.
"""

from __future__ import annotations

import numpy as np


def _sample_grid(size: int, supersample: int) -> tuple[np.ndarray, np.ndarray]:
    offs = (np.arange(supersample) + 0.5) / supersample
    coords = (np.arange(size)[:, None] + offs[None, :]).ravel()  # size*s sample positions per axis
    return np.meshgrid(coords, coords, indexing="xy")  # X varies along columns, Y along rows


def render_segments(starts: np.ndarray, ends: np.ndarray, widths: np.ndarray, size: int = 28,
                    supersample: int = 4) -> np.ndarray:
    """Coverage float32 [size,size] in 0..1 of the union of capsules starts[i]->ends[i] of width widths[i]."""
    starts = np.asarray(starts, np.float64).reshape(-1, 2)
    ends = np.asarray(ends, np.float64).reshape(-1, 2)
    widths = np.broadcast_to(np.asarray(widths, np.float64), (len(starts),))
    X, Y = _sample_grid(size, supersample)
    ink = np.zeros(X.shape, dtype=bool)
    for (ax, ay), (bx, by), w in zip(starts, ends, widths, strict=True):
        if w <= 0:
            continue
        r = w / 2.0
        # Only the samples inside the capsule's bounding box can be inked.
        x0, x1 = min(ax, bx) - r, max(ax, bx) + r
        y0, y1 = min(ay, by) - r, max(ay, by) + r
        c0, c1 = np.searchsorted(X[0], [x0, x1])
        r0, r1 = np.searchsorted(Y[:, 0], [y0, y1])
        if c0 >= c1 or r0 >= r1:
            continue
        px, py = X[r0:r1, c0:c1], Y[r0:r1, c0:c1]
        dx, dy = bx - ax, by - ay
        L2 = dx * dx + dy * dy
        t = np.zeros_like(px) if L2 == 0 else np.clip(((px - ax) * dx + (py - ay) * dy) / L2, 0.0, 1.0)
        d2 = (px - ax - t * dx) ** 2 + (py - ay - t * dy) ** 2
        ink[r0:r1, c0:c1] |= d2 <= r * r
    s = supersample
    return ink.reshape(size, s, size, s).mean(axis=(1, 3)).astype(np.float32)


def render_strokes(strokes: list[np.ndarray], width_px: float, size: int = 28, supersample: int = 4) -> np.ndarray:
    """Coverage of pen-down polylines (each [n,2] in paper units) drawn with a constant width."""
    starts, ends = [], []
    for s in strokes:
        s = np.asarray(s, np.float64)
        if len(s) == 1:
            s = np.vstack([s, s])  # a dot still leaves a round blot
        starts.append(s[:-1])
        ends.append(s[1:])
    if not starts:
        return np.zeros((size, size), np.float32)
    a, b = np.vstack(starts), np.vstack(ends)
    return render_segments(a, b, np.full(len(a), width_px), size, supersample)


def render_points(points: np.ndarray, width_of_z, size: int = 28, supersample: int = 4) -> np.ndarray:
    """Coverage of a k-point trajectory [k,3] under the segment semantics of docs/contracts.md.

    Q_1 only places the brush; segment i (Q_{i-1} -> Q_i) is drawn with width ``width_of_z(z_i)``,
    which is 0 (no ink) for a pen-up point.
    """
    q = np.asarray(points, np.float64)
    widths = np.array([width_of_z(float(z)) for z in q[1:, 2]])
    return render_segments(q[:-1, :2], q[1:, :2], widths, size, supersample)


def centre_of_mass(img: np.ndarray) -> tuple[float, float]:
    """(x, y) centre of mass in the paper frame (pixel centres at c+0.5, r+0.5)."""
    img = np.asarray(img, np.float64)
    m = img.sum()
    if m <= 0:
        raise ValueError("centre of mass of an empty image")
    c = np.arange(img.shape[1]) + 0.5
    r = np.arange(img.shape[0]) + 0.5
    return float((img.sum(axis=0) * c).sum() / m), float((img.sum(axis=1) * r).sum() / m)
