"""The CSO (Cheng & Jin) on test functions; determinism; native kernel == torch reference, bit for bit."""

from __future__ import annotations

import math

import pytest
import torch

from trainer import native
from trainer.cso import CSO

torch.set_num_threads(1)


def sphere(shift: torch.Tensor):
    return lambda X, idx, t: ((X[idx] - shift) ** 2).sum(1)


def rastrigin(shift: torch.Tensor):
    def f(X, idx, t):
        z = X[idx] - shift
        return 10 * z.shape[1] + (z * z - 10 * torch.cos(2 * math.pi * z)).sum(1)
    return f


def run(evaluate, dim: int, n: int, gens: int, bound: float, seed: int = 0, phi: float = 0.1):
    cso = CSO(torch.full((dim,), -bound), torch.full((dim,), bound), particles=n, phi=phi, seed=seed,
              evaluate=evaluate)
    s = cso.init()
    start = s.best_f
    for _ in range(gens):
        cso.step(s)
    return s, start


def test_finds_the_minimum_of_a_shifted_sphere():
    shift = torch.linspace(-2, 3, 20)
    s, start = run(sphere(shift), 20, 60, 400, bound=5.0)
    assert s.best_f < 1e-3 * start
    assert torch.allclose(s.best_x, shift, atol=0.05)


def test_finds_the_minimum_of_a_shifted_rastrigin():
    shift = torch.linspace(-1.3, 1.7, 8)
    s, start = run(rastrigin(shift), 8, 150, 800, bound=5.12, phi=0.0)
    assert start > 40
    assert s.best_f < 1.0  # the global minimum (0) basin, not one of the local minima at >= 1
    assert torch.allclose(s.best_x, shift, atol=0.1)


def test_deterministic_for_a_seed_and_different_for_another():
    shift = torch.zeros(6)
    a, _ = run(sphere(shift), 6, 10, 30, bound=3.0, seed=5)
    b, _ = run(sphere(shift), 6, 10, 30, bound=3.0, seed=5)
    c, _ = run(sphere(shift), 6, 10, 30, bound=3.0, seed=6)
    assert torch.equal(a.X, b.X) and torch.equal(a.V, b.V) and a.best_f == b.best_f
    assert not torch.equal(a.X, c.X)


def test_only_losers_are_reevaluated_and_positions_stay_in_bounds():
    seen = []

    def ev(X, idx, t):
        seen.append(idx.clone())
        return (X[idx] ** 2).sum(1)

    cso = CSO(torch.full((4,), -1.0), torch.full((4,), 1.0), particles=9, phi=0.25, seed=1, evaluate=ev)
    s = cso.init()
    for _ in range(20):
        winners, losers = cso.pairs(s.generation + 1, s.fit)
        idx = cso.step(s)
        assert torch.equal(idx, losers) and len(set(idx.tolist()) & set(winners.tolist())) == 0
        assert float(s.X.abs().max()) <= 1.0
    assert len(seen[0]) == 9 and all(len(i) == 4 for i in seen[1:])  # 9 // 2 pairs, odd one out sits out
    assert torch.allclose(s.mean, s.X.mean(0), atol=1e-5)  # the running mean tracks the swarm


@pytest.mark.skipif(not native.available(), reason="no C compiler: native kernels unavailable")
def test_native_update_equals_torch_reference():
    g = torch.Generator().manual_seed(0)
    N, D = 12, 3001
    X = torch.rand(N, D, generator=g) - 0.5
    V = torch.randn(N, D, generator=g) * 0.1
    mean = X.mean(0)
    perm = torch.randperm(N, generator=g)
    losers, winners = perm[:6], perm[6:]
    lo, hi = torch.full((D,), -0.4), torch.full((D,), 0.4)
    keys = native.generation_keys(11, 3)
    A = [X.clone(), V.clone(), mean.clone()]
    B = [X.clone(), V.clone(), mean.clone()]
    native.cso_update(*A, losers, winners, 0.25, lo, hi, keys, threads=2, native=True)
    native.cso_update(*B, losers, winners, 0.25, lo, hi, keys, native=False)
    assert torch.equal(A[0], B[0]) and torch.equal(A[1], B[1])
    assert torch.allclose(A[2], B[2], atol=1e-6)
    assert not torch.equal(A[0], X)  # losers moved
    assert torch.equal(A[0][winners], X[winners])  # winners did not
    r1, r2, r3 = native.loser_uniforms_torch(0, 200_000, *keys)
    for r in (r1, r2, r3):  # the uniforms look uniform
        assert float(r.min()) >= 0 and float(r.max()) < 1 and abs(float(r.mean()) - 0.5) < 0.005
    assert abs(float(torch.corrcoef(torch.stack([r1, r2, r3]))[0, 1])) < 0.01
