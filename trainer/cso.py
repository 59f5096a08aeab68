"""The Competitive Swarm Optimizer (Cheng & Jin 2015) as the paper uses it (Sec. III.E), vectorised.

Each generation: the N particles are paired at random (N // 2 pairs; an odd one out sits the round
out), the one with the lower fitness of each pair wins (ties: the first), and each loser learns:
    v_l <- r1 * v_l + r2 * (x_w - x_l) + phi * r3 * (mean - x_l);   x_l <- clamp(x_l + v_l, lo, hi)
with r1, r2, r3 per-dimension uniforms in [0, 1) and `mean` the swarm's mean position before the
update. Only losers are re-evaluated (the caller's job). Velocities start at 0, positions uniform
in the bounds (Eq. 16).

Randomness is stateless: the pairing of generation t comes from a generator seeded by (seed, t, 1),
the update's uniforms from a counter-based hash keyed by (seed, t) (trainer/native.py), so a run is
deterministic for a seed, independent of thread count, and resumable from any generation.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch

from . import native


def stream_generator(seed: int, generation: int, stream: int) -> torch.Generator:
    """A torch.Generator determined by (seed, generation, stream) only."""
    state = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(seed) >> 32, int(generation), int(stream)])
    return torch.Generator().manual_seed(int(state.generate_state(1, np.uint64)[0] >> np.uint64(1)))


@dataclass
class SwarmState:
    X: torch.Tensor  # [N, D] positions
    V: torch.Tensor  # [N, D] velocities
    fit: torch.Tensor  # [N] float64 fitness of each particle's current position (lower is better)
    mean: torch.Tensor  # [D] running mean of X
    best_x: torch.Tensor  # [D] best position ever evaluated
    best_f: float
    generation: int  # generations completed

    def as_dict(self) -> dict:
        return dict(X=self.X, V=self.V, fit=self.fit, mean=self.mean, best_x=self.best_x, best_f=self.best_f,
                    generation=self.generation)

    @staticmethod
    def from_dict(d: dict) -> SwarmState:
        return SwarmState(**d)


Evaluate = Callable[[torch.Tensor, torch.Tensor, int], torch.Tensor]  # (X, idx, generation) -> fitness [len(idx)]


class CSO:
    """CSO over positions in [lo, hi] (per-parameter bounds); ``evaluate`` returns fitness of X[idx]."""

    MEAN_REFRESH = 100  # recompute the running mean exactly every this many generations (float drift)

    def __init__(self, lo: torch.Tensor, hi: torch.Tensor, particles: int, phi: float, seed: int,
                 evaluate: Evaluate, reevaluate: str = "losers", threads: int = 1) -> None:
        if particles < 2:
            raise ValueError(f"particles must be >= 2, got {particles}")
        if reevaluate not in ("losers", "all"):
            raise ValueError(f"reevaluate must be 'losers' or 'all', got {reevaluate!r}")
        if not bool((lo <= hi).all()):
            raise ValueError("every lower bound must be <= its upper bound")
        self.lo, self.hi = lo.float().contiguous(), hi.float().contiguous()
        self.n, self.phi, self.seed = particles, float(phi), int(seed)
        self.evaluate, self.reevaluate, self.threads = evaluate, reevaluate, threads

    def init(self) -> SwarmState:
        g = stream_generator(self.seed, 0, 0)
        D = self.lo.numel()
        X = torch.rand(self.n, D, generator=g)
        X.mul_(self.hi - self.lo).add_(self.lo)
        fit = self.evaluate(X, torch.arange(self.n), 0).double()
        b = int(torch.argmin(fit))
        return SwarmState(X=X, V=torch.zeros_like(X), fit=fit, mean=X.mean(0), best_x=X[b].clone(),
                          best_f=float(fit[b]), generation=0)

    def pairs(self, generation: int, fit: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(winners, losers) of generation ``generation``."""
        perm = torch.randperm(self.n, generator=stream_generator(self.seed, generation, 1))
        half = self.n // 2
        a, b = perm[:half], perm[half:2 * half]
        a_wins = fit[a] <= fit[b]
        return torch.where(a_wins, a, b), torch.where(a_wins, b, a)

    PIPELINE_CHUNKS = 6

    def step(self, s: SwarmState) -> torch.Tensor:
        """One generation in place; returns the indices that were re-evaluated.

        With threads >= 2 (and only losers re-evaluated) the loser update of slice c+1 of the losers runs
        in a second thread while slice c is evaluated: the update is memory-bound and the rollout
        compute-bound, so they overlap well. Both orders give bit-identical results (the update only reads
        the mean; the moves are accumulated in slot order and applied to the mean at the end).
        """
        t = s.generation + 1
        winners, losers = self.pairs(t, s.fit)
        keys = native.generation_keys(self.seed, t)
        moved = torch.zeros_like(s.mean)

        def update(lo_: int, hi_: int) -> None:
            native.cso_update(s.X, s.V, s.mean, losers[lo_:hi_], winners[lo_:hi_], self.phi, self.lo, self.hi, keys,
                              threads=1 if self.threads >= 2 else self.threads, slot0=lo_, moved=moved)

        if self.threads >= 2 and self.reevaluate == "losers" and losers.numel() >= 2 * self.PIPELINE_CHUNKS:
            idx = losers
            f = torch.empty(losers.numel(), dtype=torch.float64)
            bounds_ = torch.linspace(0, losers.numel(), self.PIPELINE_CHUNKS + 1).round().long().tolist()
            pool = self._pool()
            fut = pool.submit(update, bounds_[0], bounds_[1])
            for c in range(self.PIPELINE_CHUNKS):
                fut.result()
                if c + 1 < self.PIPELINE_CHUNKS:
                    fut = pool.submit(update, bounds_[c + 1], bounds_[c + 2])
                a, b = bounds_[c], bounds_[c + 1]
                f[a:b] = self.evaluate(s.X, losers[a:b], t).double()
            native.apply_mean(s.mean, moved, self.n)
        else:
            update(0, losers.numel())
            native.apply_mean(s.mean, moved, self.n)
            idx = losers if self.reevaluate == "losers" else torch.arange(self.n)
            f = self.evaluate(s.X, idx, t).double()
        if t % self.MEAN_REFRESH == 0:
            s.mean.copy_(s.X.mean(0))
        s.fit[idx] = f
        j = int(torch.argmin(f))
        if float(f[j]) < s.best_f:
            s.best_f = float(f[j])
            s.best_x = s.X[idx[j]].clone()
        s.generation = t
        return idx

    def _pool(self) -> ThreadPoolExecutor:
        if getattr(self, "_executor", None) is None:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="cso-update")
        return self._executor

    def close(self) -> None:
        if getattr(self, "_executor", None) is not None:
            self._executor.shutdown()
            self._executor = None
