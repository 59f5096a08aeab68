"""Writing order against real people: the pen-digits training writers (UCI id 81, writers 1-30).

Both a written sample and every human sample of the same digit become one *pen path*: the inked
strokes in the order drawn, joined by the pen-up moves between them, from the first pen-down to
the last pen-up. Each path is centred on the bounding box of its ink and scaled so the longer side
is 1 (so position and size do not matter, only shape and order), then resampled to ``RESAMPLE``
points evenly along its arc length.

- human direction: F = mean of the ``NEAREST`` smallest DTW distances from the sample to the human
  paths, R = the same for the sample reversed. The sample is in human direction iff F < R, i.e. the
  people whose writing it resembles most drew it the way it was drawn.
- start error: distance from the sample's first pen-down point to the mean first pen-down point of
  its ``NEAREST`` nearest human paths (forward DTW), in units of the digit's size (longer side = 1).
- stroke count: number of pen-down runs; agreement = share of samples whose count equals the most
  common count among the humans for that digit.
- dtw: the forward F itself (how far the sample's path is from its nearest people's).
A written sample's strokes follow its model's curve (runtime/curve.py), as the arm draws them.
trainer/evaluate/human.py scores the people the same way (leave one writer out) for comparison.
"""

from __future__ import annotations

import os
from functools import lru_cache

import numpy as np

from runtime.curve import POLYLINE, Curve, trajectory_paths

RESAMPLE = 32
NEAREST = 5
PRESELECT = 40  # humans per sample and direction that get a full DTW


def strokes_from_trajectory(traj: np.ndarray, contact_z: float, curve: Curve = POLYLINE) -> list[np.ndarray]:
    """Pen-down polylines of one trajectory [k,3] (contract: segment i inks iff z_i < contact_z), along
    ``curve``."""
    traj = np.asarray(traj, np.float64)
    if curve.kind != "polyline":
        return _curved_strokes(traj, contact_z, curve)
    strokes: list[np.ndarray] = []
    cur: list[np.ndarray] = []
    for i in range(1, len(traj)):
        if traj[i, 2] < contact_z:
            if not cur:
                cur = [traj[i - 1, :2]]
            cur.append(traj[i, :2])
        elif cur:
            strokes.append(np.asarray(cur))
            cur = []
    if cur:
        strokes.append(np.asarray(cur))
    return strokes


def _curved_strokes(traj: np.ndarray, contact_z: float, curve: Curve) -> list[np.ndarray]:
    strokes: list[np.ndarray] = []
    last = -2
    for i, path in trajectory_paths(traj, contact_z, curve):
        if i == last + 1:
            strokes[-1] = np.vstack([strokes[-1], path[1:]])
        else:
            strokes.append(np.asarray(path))
        last = i
    return strokes


def pen_path(strokes: list[np.ndarray], n: int = RESAMPLE) -> np.ndarray | None:
    """Normalised, arc-length resampled [n,2] pen path of ``strokes``; None if it has no extent."""
    if not strokes:
        return None
    pts = np.vstack([np.asarray(s, np.float64).reshape(-1, 2) for s in strokes])
    lo, hi = pts.min(0), pts.max(0)
    size = float((hi - lo).max())
    if size <= 1e-9:
        return None
    pts = (pts - (lo + hi) / 2) / size
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 1e-9:
        return None
    t = np.linspace(0, s[-1], n)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], 1)


def dtw_many(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """DTW distances [P] between paths a[P,L,2] and b[P,L,2] (Euclidean step cost, path-length normalised)."""
    cost = np.linalg.norm(a[:, :, None, :] - b[:, None, :, :], axis=-1).astype(np.float32)  # [P, L, L]
    P, L, _ = cost.shape
    D = np.full((P, L + 1, L + 1), np.inf, np.float32)
    D[:, 0, 0] = 0.0
    # Sweep anti-diagonals i + j = d: every cell on one depends only on the two previous ones.
    for d in range(2, 2 * L + 1):
        i = np.arange(max(1, d - L), min(L, d - 1) + 1)
        j = d - i
        best = np.minimum(np.minimum(D[:, i - 1, j - 1], D[:, i - 1, j]), D[:, i, j - 1])
        D[:, i, j] = cost[:, i - 1, j - 1] + best
    return D[:, L, L] / (2 * L)


@lru_cache(maxsize=10)
def _human_samples(digit: int, data_dir: str | None) -> tuple[tuple[np.ndarray, object], ...]:
    """(resampled path, sample) of each pen-digits training sample of ``digit`` whose path resamples."""
    from trainer.data.pendigits import load_pendigits

    return tuple((p, s) for s in load_pendigits("tra", data_dir)
                 if s.label == digit and (p := pen_path(s.strokes)) is not None)


def human_paths(digit: int, data_dir: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(paths [m,RESAMPLE,2], stroke counts [m]) of the pen-digits training writers for ``digit``."""
    pairs = _human_samples(digit, data_dir)
    return np.asarray([p for p, _ in pairs]), np.asarray([len(s.strokes) for _, s in pairs])


def human_writers(digit: int, data_dir: str | None = None) -> np.ndarray:
    """Writer id [m] of each path of ``human_paths(digit)``, row for row."""
    return np.asarray([s.writer for _, s in _human_samples(digit, data_dir)])


def nearest(paths: np.ndarray, hp: np.ndarray, exclude: np.ndarray | None = None,
            chunk: int = 32) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per path [n, L, 2] against the humans hp [m, L, 2]: (forward F, reversed R, start error), each [n].
    ``exclude`` [n, m] bool removes humans from a path's candidates (leave one writer out)."""
    n = len(paths)
    fwd, rev, start = np.zeros(n), np.zeros(n), np.zeros(n)
    for c in range(0, n, chunk):
        s = paths[c:c + chunk]
        both = np.concatenate([s, s[:, ::-1]])  # forward then reversed, [2c, L, 2]
        # Pre-select by the (unwarped) mean point distance, then DTW only the PRESELECT closest humans.
        lock = np.linalg.norm(both[:, None] - hp[None], axis=-1).mean(-1)  # [2c, m]
        if exclude is not None:
            lock[np.concatenate([exclude[c:c + chunk]] * 2)] = np.inf
        cand = np.argsort(lock, axis=1)[:, :PRESELECT]  # [2c, P]
        d = dtw_many(np.repeat(both, cand.shape[1], axis=0), hp[cand.ravel()]).reshape(cand.shape)
        d[~np.isfinite(np.take_along_axis(lock, cand, 1))] = np.inf  # fewer candidates than PRESELECT
        order_ = np.argsort(d, axis=1)
        near = np.take_along_axis(d, order_[:, :NEAREST], 1).mean(1).reshape(2, len(s))
        fwd[c:c + chunk], rev[c:c + chunk] = near
        for j in range(len(s)):
            nn = cand[j, order_[j, :NEAREST]]
            start[c + j] = float(np.linalg.norm(s[j, 0] - hp[nn, 0].mean(0)))
    return fwd, rev, start


def writing_order(trajs: np.ndarray, digit: int, contact_z: float,
                  data_dir: str | os.PathLike[str] | None = None, chunk: int = 32, curve: Curve = POLYLINE) -> dict:
    """Order metrics of written trajectories [n,k,3] (paper units) of ``digit`` against the humans."""
    hp, hc = human_paths(int(digit), None if data_dir is None else str(data_dir))
    m = len(hp)
    values, counts = np.unique(hc, return_counts=True)
    mode = int(values[counts.argmax()])
    n = len(trajs)
    n_strokes = np.zeros(n, int)
    paths: list[np.ndarray | None] = []
    for i, t in enumerate(trajs):
        st = strokes_from_trajectory(t, contact_z, curve)
        n_strokes[i] = len(st)
        paths.append(pen_path(st))
    valid = [i for i, p in enumerate(paths) if p is not None]
    fwd_ok = np.zeros(n, bool)
    start_err = np.full(n, np.nan)
    dtw = np.full(n, np.nan)
    if valid:
        f, r, st_err = nearest(np.stack([paths[i] for i in valid]), hp, chunk=chunk)
        fwd_ok[valid], start_err[valid], dtw[valid] = f < r, st_err, f
    ok_err = start_err[np.isfinite(start_err)]
    return {
        "samples": n, "humans": int(m), "human_writers": 30,
        "human_direction": float(fwd_ok.mean()) if n else float("nan"),
        "start_error": float(ok_err.mean()) if ok_err.size else float("nan"),
        "start_error_median": float(np.median(ok_err)) if ok_err.size else float("nan"),
        "dtw": float(np.nanmean(dtw)) if ok_err.size else float("nan"),
        "strokes_mean": float(n_strokes.mean()) if n else float("nan"),
        "strokes_hist": {int(v): int(c) for v, c in zip(*np.unique(n_strokes, return_counts=True), strict=True)},
        "human_strokes_mode": mode, "human_strokes_mode_share": float(counts.max() / counts.sum()),
        "stroke_agreement": float((n_strokes == mode).mean()) if n else float("nan"),
        "no_ink": int(n - len(valid)),
    }
