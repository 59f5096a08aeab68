"""GRU generator as a flat vector; the batched rollout against a per-particle torch.nn.GRUCell."""

from __future__ import annotations

import pytest
import torch

from trainer import native
from trainer.gru import PARAM_COUNT, GRUGenerator, from_module, to_module, views
from trainer.rollout import dense_rollout_reference, make_noise, rollout
from trainer.writer import Randomisation, WriterConfig

torch.set_num_threads(1)
T = torch.tensor([28.0, 28.0, 5.0])


def test_param_count_is_the_paper_architecture():
    m = GRUGenerator()
    assert sum(p.numel() for p in m.parameters()) == PARAM_COUNT == 68463


def test_flat_vector_module_round_trip():
    torch.manual_seed(0)
    m = GRUGenerator()
    flat = from_module(m)
    m2 = to_module(flat)
    for a, b in zip(m.parameters(), m2.parameters(), strict=True):
        assert torch.equal(a, b)
    assert torch.equal(from_module(m2), flat)
    img, h = torch.rand(3, 784), torch.randn(3, 28)
    v = views(flat)
    # the view layout really is W_ih^T: one pixel's 84 gate weights are contiguous
    assert torch.equal(v.w_ih[0, 5], m.cell.weight_ih[:, 5])
    out1, out2 = m(img, h), m2(img, h)
    assert torch.equal(out1[0], out2[0]) and torch.equal(out1[1], out2[1])
    with pytest.raises(ValueError, match="68463"):
        to_module(torch.zeros(10))


def _swarm(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(n, PARAM_COUNT, generator=g) * 2 - 1) * 0.5


@pytest.mark.parametrize("path", ["torch", "native"])
@pytest.mark.parametrize("rnd", [Randomisation(), Randomisation(width_jitter=0.3, point_jitter_px=0.5)])
def test_batched_rollout_matches_grucell_reference(path, rnd):
    if path == "native" and not native.available():
        pytest.skip("no C compiler: native kernels unavailable")
    X = _swarm(6)
    k = 7
    writer = WriterConfig(randomisation=rnd)
    noise = make_noise(torch.Generator().manual_seed(1), 3, k, 10, writer)
    stats = (torch.zeros(28), torch.ones(28), torch.full((3,), 0.02), T, k, writer)
    idx = torch.tensor([4, 1, 2])
    ro = rollout(X, idx, noise, *stats, use_native=path == "native")
    assert ro.traj.shape == (3, 3, k, 3) and ro.image.shape == (3, 3, 784)
    for j, p in enumerate(idx.tolist()):
        ref = dense_rollout_reference(X[p], noise, *stats)
        assert torch.allclose(ro.traj[j], ref.traj[0], atol=2e-3), (ro.traj[j] - ref.traj[0]).abs().max()
        assert torch.allclose(ro.image[j], ref.image[0], atol=2e-3)
    assert float(ro.image.sum()) > 10  # something was written


def test_blur_and_pixel_noise_use_the_torch_path_consistently():
    X = _swarm(2)
    k = 5
    writer = WriterConfig(randomisation=Randomisation(blur_sigma_px=0.7, pixel_noise=0.05))
    noise = make_noise(torch.Generator().manual_seed(2), 2, k, 10, writer)
    stats = (torch.zeros(28), torch.ones(28), torch.full((3,), 0.02), T, k, writer)
    ro = rollout(X, None, noise, *stats)
    ref = dense_rollout_reference(X[1], noise, *stats)
    assert torch.allclose(ro.traj[1], ref.traj[0], atol=2e-3)
    assert torch.allclose(ro.image[1], ref.image[0], atol=2e-3)
