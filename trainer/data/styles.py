"""Writing styles of a digit: the pen-digits TRAIN writers' samples clustered into the few ways people write it
(an open or a closed 4, a 7 with or without a cross bar, a 1 with or without a flag), each with its share,
its own five labels and the MNIST training images nearest to it (issue 15, lever 3; docs/labels.md).

1. A seeded pool of at most ``POOL`` samples of the digit (taps dropped, normalised into the MNIST frame),
   as the labels' DTW features (arc-length resampled, stroke index as a feature: a pen lift is a style).
2. k-medoids on the DTW matrix for k = 2 .. ``K_MAX``; the number of styles is the k of the largest mean
   silhouette if that silhouette is >= ``SILHOUETTE_MIN`` and every cluster holds >= ``MIN_SHARE`` of the
   pool, else 1 (one style: the present design). The share of a style is its fraction of the pool.
3. A style's labels: the labels' derivation (trainer/data/labels.py) run on that style's samples only.
4. A style's images: each of the digit's training images goes to the style whose prototype (the mean
   rendering of its 40 most central samples, blurred) it is most similar to (cosine); a style left with
   fewer than ``MIN_IMAGES`` takes its ``MIN_IMAGES`` most similar images.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .cluster import dtw_matrix, k_medoids

ALGO_VERSION = 1  # bump when the clustering changes (cache key)
POOL = 240
K_MAX = 3
SILHOUETTE_MIN = 0.25  # Kaufman & Rousseeuw: below 0.25 "no substantial structure"
MIN_SHARE = 0.12
MIN_IMAGES = 24
PROTOTYPE_MEMBERS = 40
BLUR_SIGMA_PX = 1.0


@dataclass(frozen=True)
class Styles:
    """The styles of one digit: ``k`` clusters of the pool of pen-digits sample indices."""

    digit: int
    k: int
    shares: tuple[float, ...]  # fraction of the pool per style, largest first
    members: tuple[tuple[int, ...], ...]  # PenSample.index of each style's samples (pool members)
    medoids: tuple[int, ...]  # PenSample.index of each style's medoid
    silhouettes: dict  # {k: mean silhouette} for every k tried (k=1 has none)
    pool: int


def silhouette(dist: np.ndarray, assign: np.ndarray) -> float:
    """Mean silhouette of an assignment on a distance matrix (a point alone in its cluster scores 0)."""
    k = int(assign.max()) + 1
    n = len(dist)
    mean_to = np.stack([dist[:, assign == c].sum(1) for c in range(k)], 1)  # [n, k] summed distance
    sizes = np.bincount(assign, minlength=k).astype(float)
    own = sizes[assign]
    a = mean_to[np.arange(n), assign] / np.maximum(own - 1, 1)
    other = mean_to / np.maximum(sizes, 1)
    other[np.arange(n), assign] = np.inf
    b = other.min(1)
    s = np.where(own > 1, (b - a) / np.maximum(np.maximum(a, b), 1e-12), 0.0)
    return float(s.mean())


def _pool_features(digit: int, data_dir, seed: int):
    from .labels import _dtw_features, _prepare, _real_strokes
    from .pendigits import load_pendigits

    samples = [s for s in load_pendigits("tra", data_dir) if s.label == digit]
    rng = np.random.default_rng([int(seed), digit, 15])
    pick = np.sort(rng.choice(len(samples), size=min(POOL, len(samples)), replace=False))
    pool = [samples[int(i)] for i in pick]
    prepared = [_prepare(_real_strokes(s)) for s in pool]
    return pool, prepared, np.stack([_dtw_features(p) for p in prepared])


def derive_styles(digit: int, data_dir: str | os.PathLike[str] | None = None, seed: int = 0,
                  force_k: int = 0) -> Styles:
    """Steps 1-2 of the module docstring (no cache); ``force_k`` > 0 takes that many styles instead of the rule's
    choice (to measure a mixture the rule would not make)."""
    from .labels import DTW_BAND

    pool, _, feats = _pool_features(digit, data_dir, seed)
    dist = dtw_matrix(feats, band=DTW_BAND)
    rng = np.random.default_rng([int(seed), digit, 16])
    tried, best = {}, (1, None, None)
    for k in range(2, max(K_MAX, force_k) + 1):
        med, assign = k_medoids(dist, k, rng)
        s = silhouette(dist, assign)
        tried[k] = round(s, 4)
        share = np.bincount(assign, minlength=k) / len(pool)
        chosen = k == force_k if force_k else (s >= SILHOUETTE_MIN and share.min() >= MIN_SHARE and
                                               (best[1] is None or s > tried[best[0]]))
        if chosen:
            best = (k, med, assign)
    k, med, assign = best
    if k == 1:
        med, assign = np.array([int(np.argmin(dist.sum(1)))]), np.zeros(len(pool), int)
    members = tuple(tuple(pool[int(i)].index for i in np.flatnonzero(assign == c)) for c in range(k))
    return Styles(digit, k, tuple(round(len(m) / len(pool), 4) for m in members), members,
                  tuple(pool[int(i)].index for i in med), tried, len(pool))


@lru_cache(maxsize=16)
def _styles_cached(digit: int, data_dir: str | None, seed: int, force_k: int) -> Styles:
    from .paths import atomic_write_bytes, cache_dir
    from .pendigits import find_pendigits

    st = find_pendigits("tra", data_dir).stat()
    key = hashlib.sha256(json.dumps([ALGO_VERSION, POOL, K_MAX, SILHOUETTE_MIN, MIN_SHARE, digit, seed, force_k,
                                     st.st_size, st.st_mtime_ns]).encode()).hexdigest()[:16]
    path = cache_dir(data_dir) / f"styles-d{digit}-s{seed}-k{force_k}-{key}.json"
    if path.is_file():
        with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
            d = json.loads(path.read_text())
            return Styles(d["digit"], d["k"], tuple(d["shares"]), tuple(tuple(m) for m in d["members"]),
                          tuple(d["medoids"]), {int(a): b for a, b in d["silhouettes"].items()}, d["pool"])
    s = derive_styles(digit, data_dir, seed, force_k)
    blob = {"digit": s.digit, "k": s.k, "shares": s.shares, "members": s.members, "medoids": s.medoids,
            "silhouettes": s.silhouettes, "pool": s.pool}
    with contextlib.suppress(OSError):  # an unwritable cache only costs time
        atomic_write_bytes(path, json.dumps(blob).encode())
    return s


def styles(digit: int, data_dir: str | os.PathLike[str] | None = None, seed: int = 0, force_k: int = 0) -> Styles:
    """The cached styles of ``digit`` (deterministic for a seed); ``force_k``: see derive_styles."""
    if not isinstance(digit, int | np.integer) or not 0 <= int(digit) <= 9:
        raise ValueError(f"digit must be an integer 0..9, got {digit!r}")
    if not 0 <= force_k <= 6:
        raise ValueError(f"the number of styles must be 0 (the silhouette rule) or 1..6, got {force_k}")
    return _styles_cached(int(digit), None if data_dir is None else str(data_dir), int(seed), int(force_k))


def _blur(images: np.ndarray) -> np.ndarray:
    import cv2

    return np.stack([cv2.GaussianBlur(im.astype(np.float32), (0, 0), BLUR_SIGMA_PX) for im in images])


def _render(strokes: list[np.ndarray]) -> np.ndarray:
    from .normalize import MNIST_STROKE_WIDTH_PX
    from .render import render_points

    pts = np.concatenate([np.column_stack([s, np.r_[1.0, np.zeros(len(s) - 1)]]) for s in strokes])
    return render_points(pts, lambda z: 0.0 if z > 0.5 else MNIST_STROKE_WIDTH_PX)


def prototypes(st: Styles, data_dir=None, seed: int = 0) -> np.ndarray:
    """[k, 784] blurred, unit-norm mean renderings of each style's most central samples."""
    from .labels import DTW_BAND

    pool, prepared, feats = _pool_features(st.digit, data_dir, seed)
    where = {s.index: i for i, s in enumerate(pool)}
    out = []
    for members in st.members:
        idx = np.array([where[m] for m in members])
        d = dtw_matrix(feats[idx], band=DTW_BAND)
        central = idx[np.argsort(d.sum(1), kind="stable")[:PROTOTYPE_MEMBERS]]
        img = _blur(np.stack([_render(prepared[int(i)]) for i in central])).mean(0).ravel()
        out.append(img / max(np.linalg.norm(img), 1e-12))
    return np.stack(out)


def assign_images(st: Styles, images: np.ndarray, data_dir=None, seed: int = 0) -> list[np.ndarray]:
    """Per style, the indices of ``images`` [n, 28, 28] nearest to it (step 4 of the module docstring)."""
    proto = prototypes(st, data_dir, seed)
    x = _blur(images).reshape(len(images), -1)
    x = x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
    sim = x @ proto.T  # [n, k]
    best = sim.argmax(1)
    out = []
    for c in range(st.k):
        mine = np.flatnonzero(best == c)
        if len(mine) < MIN_IMAGES:
            mine = np.sort(np.argsort(-sim[:, c], kind="stable")[:MIN_IMAGES])
        out.append(mine)
    return out


def style_inputs(digit: int, cluster: int, k_points: int, n_train: int, data_seed: int, label_seed: int,
                 data_dir=None, force_k: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(the style's training images, its labels [5, k, 3], all the digit's training images) for one style."""
    from .labels import label_set_among
    from .mnist import training_split

    st = styles(digit, data_dir, force_k=force_k)
    if not 0 <= cluster < st.k:
        raise ValueError(f"digit {digit} has {st.k} writing style(s) (trainer/data/styles.py), so cluster must be "
                         f"0..{st.k - 1} or -1 (all writers), got {cluster}")
    train, _ = training_split(digit, n=n_train, seed=data_seed, data_dir=data_dir)
    mine = assign_images(st, train, data_dir)[cluster]
    labels = label_set_among(digit, k_points, st.members[cluster], data_dir, label_seed).points.copy()
    return train[mine], labels, train
