"""Polyline helpers for the label derivation: arc-length resampling and the optimal k-vertex approximation."""

from __future__ import annotations

import numpy as np


def arc_length(stroke: np.ndarray) -> float:
    s = np.asarray(stroke, np.float64)
    return float(np.linalg.norm(np.diff(s, axis=0), axis=1).sum()) if len(s) > 1 else 0.0


def resample(stroke: np.ndarray, n: int) -> np.ndarray:
    """``n`` >= 2 points evenly spaced by arc length along ``stroke`` [m,2] (endpoints kept)."""
    s = np.asarray(stroke, np.float64)
    if len(s) == 1:
        return np.repeat(s, n, axis=0)
    seg = np.linalg.norm(np.diff(s, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if cum[-1] == 0:
        return np.repeat(s[:1], n, axis=0)
    keep = np.concatenate([[True], seg > 0])  # np.interp needs increasing x
    t = np.linspace(0.0, cum[-1], n)
    return np.stack([np.interp(t, cum[keep], s[keep, 0]), np.interp(t, cum[keep], s[keep, 1])], axis=1)


def densify(stroke: np.ndarray, max_step: float) -> np.ndarray:
    """Keep the recorded points (people slow down at corners, so they cluster there), drop repeats,
    and split any gap longer than ``max_step`` evenly. A stroke of one distinct point stays one point."""
    s = np.asarray(stroke, np.float64)
    if len(s) > 1:
        keep = np.concatenate([[True], np.linalg.norm(np.diff(s, axis=0), axis=1) > 1e-9])
        s = s[keep]
    if len(s) == 1:
        return s.copy()
    seg = np.diff(s, axis=0)
    m = np.ceil(np.linalg.norm(seg, axis=1) / max_step).astype(int)  # pieces per recorded gap
    which = np.repeat(np.arange(len(seg)), m)
    frac = (np.arange(len(which)) - np.repeat(np.cumsum(m) - m, m) + 1) / np.repeat(m, m)
    return np.vstack([s[:1], s[which] + frac[:, None] * seg[which]])


def resample_path(strokes: list[np.ndarray], n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points along the pen-down path of all strokes (air moves not counted), and their stroke ids.

    Points are shared out to strokes in proportion to their length, at least 2 per stroke.
    """
    lengths = np.array([arc_length(s) for s in strokes])
    if n < 2 * len(strokes):
        raise ValueError(f"need n >= {2 * len(strokes)} points for {len(strokes)} strokes, got {n}")
    share = np.maximum(2, np.round(n * lengths / max(lengths.sum(), 1e-9)).astype(int))
    while share.sum() > n:  # take surplus from the longest shares
        share[np.argmax(share)] -= 1
    while share.sum() < n:
        share[np.argmax(lengths / share)] += 1
    pts = [resample(s, m) for s, m in zip(strokes, share, strict=True)]
    ids = np.concatenate([np.full(m, i) for i, m in enumerate(share)])
    return np.vstack(pts), ids


def _chord_costs(p: np.ndarray) -> np.ndarray:
    """cost[i, j] (i < j) = sum of squared distances of p[i+1..j-1] to the segment p[i]p[j]."""
    n = len(p)
    p = p.astype(np.float32)
    x, y = p[:, 0], p[:, 1]
    abx, aby = x[None, :] - x[:, None], y[None, :] - y[:, None]  # [i, j]
    l2 = abx * abx + aby * aby
    inv = np.where(l2 > 0, 1.0 / np.where(l2 > 0, l2, 1.0), 0.0).astype(np.float32)
    amx, amy = x[None, :] - x[:, None], y[None, :] - y[:, None]  # [i, m]: p_m - p_i
    # t[i, j, m]: projection of p_m onto the chord i->j, clipped to the segment.
    t = (amx[:, None, :] * abx[:, :, None] + amy[:, None, :] * aby[:, :, None]) * inv[:, :, None]
    np.clip(t, 0.0, 1.0, out=t)
    dx = amx[:, None, :] - t * abx[:, :, None]
    dy = amy[:, None, :] - t * aby[:, :, None]
    d2 = dx * dx + dy * dy
    idx = np.arange(n)
    between = (idx[None, None, :] > idx[:, None, None]) & (idx[None, None, :] < idx[None, :, None])
    return np.where(between, d2, 0.0).sum(-1, dtype=np.float64)


def reduce_to_k(strokes: list[np.ndarray], k: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Best k-vertex polyline through the points of ``strokes`` (dense [n,2] arrays), pen lifts kept.

    Vertices are chosen among the given points (in order) to minimise the summed squared distance of
    the skipped points to their chords (optimal polygonal approximation by dynamic programming). The
    first and last point of every stroke are forced vertices: the only way from one stroke to the
    next is the air move from its last point to the next stroke's first point.
    Returns (vertices [k,2], in_air [k] bool: the move *to* this vertex is pen-up; True for the
    first, rms distance in px of all points to the approximation). Needs k >= 2 * len(strokes).
    """
    if k < 2 * len(strokes):
        raise ValueError(f"k={k} cannot hold {len(strokes)} strokes (needs k >= {2 * len(strokes)})")
    p = np.vstack(strokes)
    n = len(p)
    if n < k:
        raise ValueError(f"only {n} points for k={k} vertices; densify the strokes first")
    cost = np.full((n, n), np.inf)
    first, start = [], 0
    for s in strokes:
        end = start + len(s)
        c = _chord_costs(p[start:end])
        cost[start:end, start:end] = np.where(np.triu(np.ones_like(c, bool), 1), c, np.inf)
        first.append(start)
        start = end
    for f in first[1:]:
        cost[f - 1, f] = 0.0  # the air move: last point of a stroke -> first point of the next
    acc = np.full((k, n), np.inf)
    back = np.zeros((k, n), dtype=int)
    acc[0, 0] = 0.0
    for v in range(1, k):
        tot = acc[v - 1][:, None] + cost
        back[v] = np.argmin(tot, axis=0)
        acc[v] = tot[back[v], np.arange(n)]
    if not np.isfinite(acc[k - 1, n - 1]):
        raise ValueError(f"no {k}-vertex approximation exists for these strokes")
    chosen = [n - 1]
    for v in range(k - 1, 0, -1):
        chosen.append(back[v, chosen[-1]])
    chosen = np.array(chosen[::-1])
    starts = set(first)
    in_air = np.array([i in starts for i in chosen])
    rms = float(np.sqrt(acc[k - 1, n - 1] / n))
    return p[chosen].copy(), in_air, rms
