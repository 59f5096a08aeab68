"""The paper's "five human-labelled sequences per digit", derived from UCI pen-digits train writers.

Algorithm (docs/labels.md has the full description and the reasons):

1. Every pen-digits training sample of the digit: drop dot strokes, normalise into the MNIST frame
   (``normalize.normalize_strokes``), densify gaps longer than ``MAX_STEP_PX``.
2. Group by stroke count; a group is feasible if k >= 2 * strokes (every stroke needs its own
   first and last vertex). Pick the feasible group with the most samples that a k-vertex polyline
   represents well (rms <= ``GOOD_RMS_PX``, estimated on a seeded subsample).
3. In that group (seeded subsample of at most ``POOL``), DTW distances on arc-length resampled
   paths; keep the ``CORE_FRACTION`` nearest to the group medoid (the dominant way of writing it:
   direction, start point), then k-medoids with 5 clusters. From each cluster's most central
   members take the one whose k-vertex polyline is closest (mean DTW) to the cluster, among those
   that lift the pen at the vertices most clusters can (so the five labels' lifts line up).
4. Reduce each to exactly k vertices (``polyline.reduce_to_k``, pen lifts forced), re-centre the
   rendered label on the MNIST centre of mass, and encode z: the first point and every point reached
   by an air move get ``z_up`` (>= contact_z, so that move leaves no ink), the others ``z_down``.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from firmware_proto.profile import Pen, load_profile
from runtime.digits import K_PER_DIGIT, LABELS_PER_DIGIT, T_SCALE

from .cluster import dtw_matrix, dtw_pairs, k_medoids
from .normalize import MNIST_COM, MNIST_STROKE_WIDTH_PX, normalize_strokes
from .paths import atomic_write_bytes, cache_dir
from .pendigits import PenSample, find_pendigits, load_pendigits
from .polyline import arc_length, densify, reduce_to_k, resample_path
from .render import centre_of_mass, render_points

ALGO_VERSION = 3  # bump when the derivation changes, so stale caches are not reused
MAX_STEP_PX = 1.5
DOT_FRACTION = 0.05  # strokes shorter than this fraction of the sample's size are taps, not strokes
GOOD_RMS_PX = 0.8
POOL = 120
GROUP_PROBE = 16
MIN_GROUP_FRACTION = 0.1  # stroke-count groups rarer than this are not candidates
CORE_FRACTION = 0.5
DTW_POINTS = 24
DTW_BAND = 4
STROKE_GAP_PX = 8.0  # extra feature distance between points of different strokes in DTW
CANDIDATES_PER_CLUSTER = 6


@dataclass(frozen=True)
class LabelSet:
    """Five labels of one digit plus where they came from."""

    digit: int
    k: int
    points: np.ndarray  # float32 [5, k, 3] paper units
    writers: tuple[int, ...]  # pen-digits writer id of each label
    sample_indices: tuple[int, ...]  # PenSample.index of each label
    rms_px: tuple[float, ...]  # k-vertex approximation error of each label
    strokes: int  # stroke count of the chosen group
    group_size: int  # samples in the chosen group


def default_z(pen: Pen) -> tuple[float, float]:
    """(z_down, z_up): z_down gives the measured MNIST stroke width, z_up is halfway from contact to 5."""
    span = pen.width_at_zero_px - pen.width_at_contact_px
    press = (MNIST_STROKE_WIDTH_PX - pen.width_at_contact_px) / span if span > 0 else 0.5
    z_down = float(np.clip(pen.contact_z * (1.0 - press), 0.0, pen.contact_z * 0.95))
    z_up = float((pen.contact_z + T_SCALE[2]) / 2.0)
    return z_down, z_up


def _real_strokes(sample: PenSample) -> list[np.ndarray]:
    """The sample's strokes without taps (dots), in tablet units."""
    pts = np.vstack(sample.strokes)
    size = float((pts.max(axis=0) - pts.min(axis=0)).max())
    return [s for s in sample.strokes if arc_length(s) >= DOT_FRACTION * size] or [max(
        sample.strokes, key=arc_length)]


def _prepare(strokes: list[np.ndarray]) -> list[np.ndarray]:
    # The arc-length centroid is enough here: the final label is re-centred on its own rendered ink.
    return [densify(s, MAX_STEP_PX) for s in normalize_strokes(strokes, rendered_com=False)]


def _try_reduce(strokes: list[np.ndarray], k: int) -> tuple[np.ndarray, np.ndarray, float] | None:
    try:
        return reduce_to_k(strokes, k)
    except ValueError:
        return None


def _dtw_features(strokes: list[np.ndarray]) -> np.ndarray:
    pts, ids = resample_path(strokes, DTW_POINTS)
    return np.column_stack([pts, ids * STROKE_GAP_PX])


def _split_at_lifts(vertices: np.ndarray, in_air: np.ndarray) -> list[np.ndarray]:
    """k vertices -> the pen-down polylines they draw (a new one starts at each air move)."""
    starts = list(np.flatnonzero(in_air)) + [len(vertices)]
    return [vertices[a:b] for a, b in zip(starts[:-1], starts[1:], strict=True)]


def _encode(vertices: np.ndarray, in_air: np.ndarray, z_down: float, z_up: float, pen: Pen) -> np.ndarray:
    q = np.zeros((len(vertices), 3))
    q[:, :2] = vertices
    q[:, 2] = np.where(in_air, z_up, z_down)
    # Re-centre what the label itself inks, so it sits where MNIST puts its mass.
    img = render_points(q, pen.width_px)
    if img.sum() > 0:
        cx, cy = centre_of_mass(img)
        q[:, 0] += MNIST_COM[0] - cx
        q[:, 1] += MNIST_COM[1] - cy
    q[:, 0] = np.clip(q[:, 0], 0.0, T_SCALE[0])
    q[:, 1] = np.clip(q[:, 1], 0.0, T_SCALE[1])
    return q.astype(np.float32)


def _common_lift_pattern(per_cluster: list[list[tuple[int, ...]]]) -> tuple[int, ...]:
    """The lift pattern (vertex indices reached by air moves) available in the most clusters; ties go
    to the pattern of the better-ranked candidates (earlier clusters are larger, earlier candidates
    score better)."""
    order: dict[tuple[int, ...], tuple[int, int]] = {}
    for c, pats in enumerate(per_cluster):
        for rank, p in enumerate(pats):
            if p not in order:
                order[p] = (c, rank)
    return max(order, key=lambda p: (sum(p in pats for pats in per_cluster), -order[p][0], -order[p][1]))


def _best_group(counts: dict[int, list[int]], n_samples: int, k: int, digit: int, rng: np.random.Generator,
                prep) -> int:
    """Step 2: the feasible stroke-count group with the most well-represented samples."""
    groups = [n for n, m in sorted(counts.items()) if 2 * n <= k and len(m) >= MIN_GROUP_FRACTION * n_samples]
    best_group, best_score = (groups[0] if len(groups) == 1 else None), -1.0
    for n_strokes in groups if len(groups) > 1 else []:
        members = counts[n_strokes]
        probe = rng.choice(members, size=min(GROUP_PROBE, len(members)), replace=False)
        good = [r is not None and r[2] <= GOOD_RMS_PX for r in (_try_reduce(prep(int(i)), k) for i in probe)]
        score = len(members) * (float(np.mean(good)) + 1e-3)  # the tiny term breaks ties by size
        if score > best_score:
            best_group, best_score = n_strokes, score
    if best_group is None:  # k too small for every common group: use the single-stroke writers anyway
        best_group = min(counts)
        if 2 * best_group > k:
            raise ValueError(f"k={k} is too small for digit {digit}: its samples have >= {best_group} strokes")
    return best_group


def _candidates(c: int, assign: np.ndarray, core: np.ndarray, core_dist: np.ndarray, pool: np.ndarray,
                feats: np.ndarray, prep, k: int, digit: int) -> list:
    """Cluster c's candidates, best first: (score, reduction, sample) for its most central members."""
    members_c = np.flatnonzero(assign == c)
    centrality = core_dist[np.ix_(members_c, members_c)].sum(axis=1)
    ranked = members_c[np.argsort(centrality, kind="stable")][:CANDIDATES_PER_CLUSTER]
    # The label is the k-point version of a central member; keep the one whose k-point polyline
    # is closest (mean DTW) to the whole cluster, so a good reduction beats a slightly more central
    # sample that k points cannot represent.
    member_feats = feats[core[members_c]]
    cands = []
    for local in ranked:
        sample_i = int(pool[core[local]])
        red = _try_reduce(prep(sample_i), k)
        if red is None:
            continue
        path = _dtw_features(_split_at_lifts(red[0], red[1]))
        score = float(dtw_pairs(np.repeat(path[None], len(member_feats), 0), member_feats, DTW_BAND).mean())
        cands.append((score, red, sample_i))
    if not cands:
        raise ValueError(f"no sample of cluster {c} of digit {digit} reduces to k={k} points")
    return sorted(cands, key=lambda t: t[0])


def derive_labels(digit: int, k: int | None = None, data_dir: str | os.PathLike[str] | None = None,
                  seed: int = 0, pen: Pen | None = None, among: frozenset[int] | None = None) -> LabelSet:
    """Run the derivation (no cache). See the module docstring. ``among``: only these samples (PenSample.index),
    e.g. one writing style's (trainer/data/styles.py)."""
    if not isinstance(digit, int | np.integer) or not 0 <= int(digit) <= 9:
        raise ValueError(f"digit must be an integer 0..9, got {digit!r}")
    digit = int(digit)
    k = K_PER_DIGIT[digit] if k is None else int(k)
    if k < 2:
        raise ValueError(f"k must be >= 2, got {k}")
    pen = pen or load_profile().pen
    z_down, z_up = default_z(pen)
    rng = np.random.default_rng([int(seed), digit, k])
    samples = [s for s in load_pendigits("tra", data_dir) if s.label == digit and (among is None or s.index in among)]
    raw = [_real_strokes(s) for s in samples]
    prepared: dict[int, list[np.ndarray]] = {}

    def prep(i: int) -> list[np.ndarray]:
        if i not in prepared:
            prepared[i] = _prepare(raw[i])
        return prepared[i]

    counts: dict[int, list[int]] = {}
    for i, st in enumerate(raw):
        counts.setdefault(len(st), []).append(i)

    best_group = _best_group(counts, len(samples), k, digit, rng, prep)
    members = np.array(counts[best_group])

    # Step 3: the dominant mode of the group, five medoids in it.
    pool = np.sort(rng.choice(members, size=min(POOL, len(members)), replace=False))
    feats = np.stack([_dtw_features(prep(int(i))) for i in pool])
    dist = dtw_matrix(feats, band=DTW_BAND)
    centre = int(np.argmin(dist.sum(axis=1)))
    n_core = max(LABELS_PER_DIGIT, int(round(CORE_FRACTION * len(pool))))
    core = np.argsort(dist[centre], kind="stable")[:n_core]
    core_dist = dist[np.ix_(core, core)]
    _, assign = k_medoids(core_dist, LABELS_PER_DIGIT, rng)

    candidates = [_candidates(c, assign, core, core_dist, pool, feats, prep, k, digit) for c in range(LABELS_PER_DIGIT)]
    # Step 5b: the five labels lift the pen at the same vertices where the candidates allow it. The
    # fitness averages the similarity to the five labels, so labels that lift at different steps ask
    # for a z between up and down (i.e. ink) at each of those steps.
    pattern = _common_lift_pattern([[tuple(np.flatnonzero(red[1])) for _, red, _ in cs] for cs in candidates])

    labels, writers, indices, errors = [], [], [], []
    for cands in candidates:
        same = [t for t in cands if tuple(np.flatnonzero(t[1][1])) == pattern]
        _, red, sample_i = (same or cands)[0]
        labels.append(_encode(red[0], red[1], z_down, z_up, pen))
        writers.append(samples[sample_i].writer)
        indices.append(samples[sample_i].index)
        errors.append(round(red[2], 4))
    return LabelSet(digit, k, np.stack(labels), tuple(writers), tuple(indices), tuple(errors), best_group,
                    len(members))


def _cache_key(digit: int, k: int, seed: int, pen: Pen, data_dir: str | os.PathLike[str] | None) -> str:
    st = find_pendigits("tra", data_dir).stat()
    blob = json.dumps([ALGO_VERSION, digit, k, seed, pen.contact_z, pen.width_at_contact_px,
                       pen.width_at_zero_px, st.st_size, st.st_mtime_ns])
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


@lru_cache(maxsize=64)
def _label_set_cached(digit: int, k: int, seed: int, data_dir: str | None, pen: Pen) -> LabelSet:
    path = cache_dir(data_dir) / f"labels-d{digit}-k{k}-s{seed}-{_cache_key(digit, k, seed, pen, data_dir)}.npz"
    if path.is_file():
        try:
            with np.load(path) as z:
                meta = json.loads(str(z["meta"]))
                return LabelSet(digit, k, z["points"].astype(np.float32), tuple(meta["writers"]),
                                tuple(meta["sample_indices"]), tuple(meta["rms_px"]), meta["strokes"],
                                meta["group_size"])
        except (OSError, ValueError, KeyError):
            pass  # a damaged cache entry is just recomputed
    ls = derive_labels(digit, k, data_dir, seed, pen)
    meta = {"writers": list(ls.writers), "sample_indices": list(ls.sample_indices), "rms_px": list(ls.rms_px),
            "strokes": ls.strokes, "group_size": ls.group_size, "algo_version": ALGO_VERSION}
    buf = io.BytesIO()
    np.savez(buf, points=ls.points, meta=np.array(json.dumps(meta)))
    with contextlib.suppress(OSError):  # an unwritable cache only costs time
        atomic_write_bytes(path, buf.getvalue())
    return ls


@lru_cache(maxsize=32)
def _among_cached(digit: int, k: int, among: tuple[int, ...], data_dir: str | None, seed: int, pen: Pen) -> LabelSet:
    key = _cache_key(digit, k, seed, pen, data_dir) + hashlib.sha256(json.dumps(among).encode()).hexdigest()[:12]
    path = cache_dir(data_dir) / f"labels-d{digit}-k{k}-s{seed}-among-{key}.npz"
    if path.is_file():
        with contextlib.suppress(OSError, ValueError, KeyError), np.load(path) as z:
            meta = json.loads(str(z["meta"]))
            return LabelSet(digit, k, z["points"].astype(np.float32), tuple(meta["writers"]),
                            tuple(meta["sample_indices"]), tuple(meta["rms_px"]), meta["strokes"],
                            meta["group_size"])
    ls = derive_labels(digit, k, data_dir, seed, pen, among=frozenset(among))
    meta = {"writers": list(ls.writers), "sample_indices": list(ls.sample_indices), "rms_px": list(ls.rms_px),
            "strokes": ls.strokes, "group_size": ls.group_size, "algo_version": ALGO_VERSION}
    buf = io.BytesIO()
    np.savez(buf, points=ls.points, meta=np.array(json.dumps(meta)))
    with contextlib.suppress(OSError):
        atomic_write_bytes(path, buf.getvalue())
    return ls


def label_set_among(digit: int, k: int | None, among: tuple[int, ...], data_dir=None, seed: int = 0) -> LabelSet:
    """The cached LabelSet derived from the samples ``among`` only (one writing style's)."""
    k = K_PER_DIGIT[int(digit)] if not k else int(k)
    return _among_cached(int(digit), k, tuple(sorted(among)), None if data_dir is None else str(data_dir), int(seed),
                         load_profile().pen)


def label_set(digit: int, k: int | None = None, data_dir: str | os.PathLike[str] | None = None,
              seed: int = 0) -> LabelSet:
    """The cached LabelSet for (digit, k, seed) with the shipped profile's pen."""
    if not isinstance(digit, int | np.integer) or not 0 <= int(digit) <= 9:
        raise ValueError(f"digit must be an integer 0..9, got {digit!r}")
    k = K_PER_DIGIT[int(digit)] if k is None else int(k)
    if k < 2:
        raise ValueError(f"k must be >= 2, got {k}")
    dd = None if data_dir is None else str(data_dir)
    return _label_set_cached(int(digit), k, int(seed), dd, load_profile().pen)


def load_labels(digit: int, k: int | None = None, data_dir: str | os.PathLike[str] | None = None,
                seed: int = 0) -> np.ndarray:
    """Five labels of ``digit``: float32 [5, k, 3] of (x, y, z) in paper units (x, y in 0..28, z in 0..5).

    k defaults to ``runtime.digits.K_PER_DIGIT[digit]``; any k >= 2 works. Q_1 only places the brush;
    a point with z >= contact_z is reached by an air move (a pen lift). Deterministic for a seed.
    Returns a fresh copy.
    """
    return label_set(digit, k, data_dir, seed).points.copy()
