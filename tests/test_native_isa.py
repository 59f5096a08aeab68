"""trainer/native.py builds its kernels for the ISA of the CPU it runs on (issue 21): every ISA variant gives
bit-identical results, so a model trained on an AVX-512 machine is the one an AVX2 machine trains."""

from __future__ import annotations

import pytest
import torch

from trainer import native
from trainer.gru import PARAM_COUNT
from trainer.rollout import make_noise
from trainer.writer import WriterConfig

pytestmark = pytest.mark.skipif(not native.available(), reason="no C compiler: the torch kernels are used")


def _variants() -> list[str]:
    """The x86-64 ISAs this CPU runs, narrowest and widest (or just the one build elsewhere)."""
    if native.variant() == "native":
        return ["native"]
    flags = native._cpu_flags()
    fits = [n for n, need, _ in native.ISAS if all(f in flags for f in need)]
    return sorted({fits[0], fits[-1]}, key=fits.index)


def _run(lib, monkeypatch) -> tuple[torch.Tensor, ...]:
    """An update and a curved rollout through the kernel library `lib`: (X, V, mean, traj, img)."""
    assert lib is not None
    monkeypatch.setattr(native, "load", lambda isa_=None: lib)
    g = torch.Generator().manual_seed(5)
    N, D = 10, PARAM_COUNT
    X = (torch.rand(N, D, generator=g) - 0.5) * 0.4
    V = torch.randn(N, D, generator=g) * 0.01
    mean = X.mean(0)
    perm = torch.randperm(N, generator=g)
    lo, hi = torch.full((D,), -0.3), torch.full((D,), 0.3)
    native.cso_update(X, V, mean, perm[:5], perm[5:], 0.1, lo, hi, native.generation_keys(3, 7), threads=2)
    wr = WriterConfig()
    noise = make_noise(torch.Generator().manual_seed(1), 4, 7, 1, wr)
    h0 = noise.h0_eps * 0.5
    out = [X, V, mean]
    for m in (0, 4):  # straight segments, then the Catmull-Rom path
        traj, img, _ = native.rollout_fused(X, torch.arange(N), h0, noise.point_eps, torch.full((3,), 0.05),
                                            torch.tensor([28.0, 28.0, 5.0]), None, None, wr.pen, wr.supersample,
                                            False, threads=2, curve_samples=m)
        out += [traj, img]
    return tuple(out)


def test_every_isa_variant_gives_the_same_bits(monkeypatch) -> None:
    runs = {isa: _run(native.load(isa), monkeypatch) for isa in _variants()}
    ref = next(iter(runs.values()))
    assert float(ref[4].sum()) > 0 and float(ref[6].sum()) > 0  # the rollouts inked something
    for isa, got in runs.items():
        for a, b in zip(ref, got, strict=True):
            assert torch.equal(a, b), isa


def test_isa_override_is_checked(monkeypatch) -> None:
    native.variant.cache_clear()
    try:
        monkeypatch.setenv("CAL_TRAIN_ISA", "avx9000")
        if native._cpu_flags():
            with pytest.raises(ValueError, match="CAL_TRAIN_ISA"):
                native.variant()
    finally:
        monkeypatch.delenv("CAL_TRAIN_ISA")
        native.variant.cache_clear()
    assert native.variant() in [n for n, _, _ in native.ISAS] + ["native"]
