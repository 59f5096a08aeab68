"""Dynamic time warping between resampled trajectories, and seeded k-medoids on a distance matrix."""

from __future__ import annotations

import numpy as np


def _band_cells(m: int, band: int) -> tuple[list[tuple[int, int]], np.ndarray, np.ndarray]:
    # Only cells inside the band are ever used; row-major order respects the DP's dependencies.
    cells = [(a, b) for a in range(m) for b in range(max(0, a - band), min(m, a + band + 1))]
    return cells, np.array([c[0] for c in cells]), np.array([c[1] for c in cells])


def dtw_pairs(x: np.ndarray, y: np.ndarray, band: int = 4) -> np.ndarray:
    """DTW distance of each pair (x[p], y[p]), sequences [p, m, f]; accumulated cost / m (a mean distance)."""
    x = np.asarray(x, np.float32)
    y = np.asarray(y, np.float32)
    p, m, _ = x.shape
    cells, ca, cb = _band_cells(m, band)
    diff = x[:, ca, :] - y[:, cb, :]
    cost = np.sqrt((diff * diff).sum(-1))  # [p, cells]
    acc = np.full((p, m + 1, m + 1), np.inf, np.float32)
    acc[:, 0, 0] = 0.0
    for c, (a, b) in enumerate(cells):
        best = np.minimum(np.minimum(acc[:, a, b + 1], acc[:, a + 1, b]), acc[:, a, b])
        acc[:, a + 1, b + 1] = cost[:, c] + best
    return acc[:, m, m].astype(np.float64) / m


def dtw_matrix(seqs: np.ndarray, band: int = 4, chunk: int = 8192) -> np.ndarray:
    """Symmetric [n,n] DTW distances between sequences ``seqs`` [n, m, f] (Euclidean point cost).

    Sakoe-Chiba band of half-width ``band``; see ``dtw_pairs``. All pairs are warped at once, in chunks.
    """
    seqs = np.asarray(seqs, np.float32)
    n = len(seqs)
    ii, jj = np.triu_indices(n, 1)
    out = np.zeros((n, n), np.float64)
    for c0 in range(0, len(ii), chunk):
        i, j = ii[c0:c0 + chunk], jj[c0:c0 + chunk]
        out[i, j] = out[j, i] = dtw_pairs(seqs[i], seqs[j], band)
    return out


def k_medoids(dist: np.ndarray, k: int, rng: np.random.Generator, restarts: int = 4,
              iters: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """Medoid indices [k] and assignment [n] minimising the summed distance to the medoids.

    k-medoids++ seeding (seeded by ``rng``), then alternate assignment / medoid update until stable;
    the best of ``restarts`` runs is kept. Medoids are returned ordered by cluster size, largest first.
    """
    n = len(dist)
    if not 1 <= k <= n:
        raise ValueError(f"k-medoids needs 1 <= k <= n, got k={k}, n={n}")
    best = (np.inf, None, None)
    for _ in range(restarts):
        med = [int(rng.integers(n))]
        while len(med) < k:
            d = dist[:, med].min(axis=1) ** 2
            if d.sum() == 0:
                med.append(int(np.setdiff1d(np.arange(n), med)[0]))
            else:
                med.append(int(rng.choice(n, p=d / d.sum())))
        med = np.array(med)
        for _ in range(iters):
            assign = np.argmin(dist[:, med], axis=1)
            new = med.copy()
            for c in range(k):
                members = np.flatnonzero(assign == c)
                if members.size:
                    new[c] = members[np.argmin(dist[np.ix_(members, members)].sum(axis=1))]
            if np.array_equal(new, med):
                break
            med = new
        assign = np.argmin(dist[:, med], axis=1)
        total = dist[np.arange(n), med[assign]].sum()
        if total < best[0]:
            best = (total, med, assign)
    _, med, assign = best
    order = np.argsort(-np.bincount(assign, minlength=k), kind="stable")
    remap = np.empty(k, int)
    remap[order] = np.arange(k)
    return med[order], remap[assign]
