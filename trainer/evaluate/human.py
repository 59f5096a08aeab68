"""How round, and how human in order, the writing is, measured the same way on the people.

Only the pen-digits TRAINING writers (pendigits-orig.tra, writers 1-30) are used; the test writers never.

- Curvature (``turning``): every pen-down stroke, in a frame where the digit's longer side is 1, is
  resampled evenly every ``STEP`` of arc length; the turning angle at a resampled point is the angle
  between the chords ``WINDOW`` steps before and after it. A sample's statistic is the RMS of those
  angles (degrees): a polygon (all its turning in a few corners) scores high, a round curve of the
  same shape low. A written sample's strokes are its path along the model's curve (runtime/curve.py).
- Writers' own order figures (``writer_figures``): each of ``WRITER_SAMPLES`` evenly spaced human samples
  scored against the other writers' paths exactly as cal-eval scores a written sample against all of
  them (order.nearest: start error and forward DTW of the nearest five), i.e. leave one writer out. A
  robot's figure is comparable to these.
"""

from __future__ import annotations

import hashlib
import json
from functools import lru_cache

import numpy as np

from runtime.curve import POLYLINE, Curve

from .order import human_paths, human_writers, nearest, strokes_from_trajectory

STEP = 1.0 / 32  # resampling step, in units of the digit's longer side
WRITER_SAMPLES = 240  # human samples per digit scored leave-one-writer-out (evenly spaced: a mean, not all ~750)
WINDOW = 2  # chord length (in steps) on each side of a turning point


def turning_angles(strokes: list[np.ndarray]) -> np.ndarray:
    """Turning angles (degrees) of a sample's strokes (any units), see the module docstring."""
    pts = np.vstack([np.asarray(s, np.float64).reshape(-1, 2) for s in strokes]) if strokes else np.zeros((0, 2))
    if len(pts) < 2:
        return np.zeros(0)
    size = float((pts.max(0) - pts.min(0)).max())
    if size <= 1e-9:
        return np.zeros(0)
    out = []
    for s in strokes:
        p = np.asarray(s, np.float64).reshape(-1, 2) / size
        seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(seg)])
        if arc[-1] < 2 * WINDOW * STEP:
            continue
        t = np.arange(0.0, arc[-1] + 1e-12, STEP)
        r = np.stack([np.interp(t, arc, p[:, 0]), np.interp(t, arc, p[:, 1])], 1)
        a, b = r[WINDOW:-WINDOW] - r[:-2 * WINDOW], r[2 * WINDOW:] - r[WINDOW:-WINDOW]
        ang = np.arctan2(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0], (a * b).sum(1))
        out.append(np.degrees(np.abs(ang)))
    return np.concatenate(out) if out else np.zeros(0)


def turning_rms(strokes: list[np.ndarray]) -> float:
    a = turning_angles(strokes)
    return float(np.sqrt(np.mean(a * a))) if a.size else float("nan")


def written_turning(trajs: np.ndarray, contact_z: float, curve: Curve = POLYLINE) -> dict:
    """Curvature of written trajectories [n, k, 3]: per-sample RMS turning (median over samples) and the
    pooled angles' histogram (for the figure)."""
    per, pooled = [], []
    for t in trajs:
        st = strokes_from_trajectory(t, contact_z, curve)
        a = turning_angles(st)
        if a.size:
            per.append(float(np.sqrt(np.mean(a * a))))
            pooled.append(a)
    return _summary(per, pooled)


def _summary(per: list[float], pooled: list[np.ndarray]) -> dict:
    allv = np.concatenate(pooled) if pooled else np.zeros(0)
    hist, _ = np.histogram(allv, bins=HIST_BINS)
    return {"turning_rms_median": float(np.median(per)) if per else float("nan"),
            "turning_rms_mean": float(np.mean(per)) if per else float("nan"),
            "samples": len(per), "hist": (hist / max(1, hist.sum())).round(5).tolist()}


HIST_BINS = np.arange(0.0, 181.0, 7.5)


@lru_cache(maxsize=10)
def human_turning(digit: int, data_dir: str | None = None) -> dict:
    """The same curvature figures for the pen-digits training writers' samples of ``digit``."""
    from trainer.data.pendigits import load_pendigits

    per, pooled = [], []
    for s in load_pendigits("tra", data_dir):
        if s.label == digit:
            a = turning_angles(s.strokes)
            if a.size:
                per.append(float(np.sqrt(np.mean(a * a))))
                pooled.append(a)
    return _summary(per, pooled)


def writer_figures(digit: int, data_dir: str | None = None) -> dict:
    """Leave-one-writer-out start error and DTW of the training writers (means over their samples).
    Cached in the data cache (keyed by the scoring constants)."""
    from trainer.data.paths import atomic_write_bytes, cache_dir

    from . import order

    key = [order.RESAMPLE, order.NEAREST, order.PRESELECT, WRITER_SAMPLES, digit]
    tag = hashlib.sha256(json.dumps(key).encode()).hexdigest()
    cache = cache_dir(data_dir) / f"eval_writer_figures_v2_{tag[:16]}.json"
    if cache.is_file():
        return json.loads(cache.read_text())
    hp, _ = human_paths(int(digit), data_dir)
    paths, writers = hp, human_writers(int(digit), data_dir)
    pick = np.unique(np.linspace(0, len(paths) - 1, min(WRITER_SAMPLES, len(paths))).round().astype(int))
    exclude = writers[pick, None] == writers[None, :]
    fwd, _, start = nearest(paths[pick], hp, exclude=exclude)
    out = {"digit": digit, "samples": int(len(pick)), "of": int(len(paths)), "writers": int(len(set(writers.tolist()))),
           "start_error": float(start.mean()), "dtw": float(fwd.mean())}
    atomic_write_bytes(cache, json.dumps(out).encode())
    return out
