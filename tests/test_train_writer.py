"""The simulated writer against a slow per-pixel reference, and the pen/segment semantics of the contract."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from firmware_proto.profile import load_profile
from trainer.writer import reference_render, render_batch, render_trajectory, width_px

torch.set_num_threads(1)
PEN = load_profile().pen


def random_trajectory(rng: np.random.Generator, k: int) -> np.ndarray:
    return np.c_[rng.uniform(1, 27, (k, 2)), rng.uniform(0, 5, k)].astype(np.float32)


def test_fast_writer_matches_the_slow_reference_on_random_trajectories():
    rng = np.random.default_rng(7)
    worst_mean, worst_max = 0.0, 0.0
    for _ in range(4):
        pts = random_trajectory(rng, 6)
        fast = render_trajectory(pts)
        slow = reference_render(pts, samples=24)
        assert fast.shape == (28, 28) and fast.dtype == np.float32
        worst_mean = max(worst_mean, float(np.abs(fast - slow).mean()))
        worst_max = max(worst_max, float(np.abs(fast - slow).max()))
        assert fast.sum() == pytest.approx(slow.sum(), rel=0.05)
    assert worst_mean < 0.005 and worst_max < 0.2


def test_first_point_only_places_the_brush_and_pen_up_leaves_no_ink():
    assert render_trajectory(np.array([[14, 14, 0.0]])).sum() == 0
    up = np.array([[5, 5, 0.0], [20, 20, PEN.contact_z], [20, 5, PEN.contact_z + 0.5]])
    assert render_trajectory(up).sum() == 0
    # one inked segment; the air move before it leaves nothing
    pts = np.array([[3, 3, 1.0], [10, 3, 4.5], [10, 20, 1.0]], np.float32)
    img = render_trajectory(pts)
    assert img[2:5, 2:8].max() == 0  # the air move (the stroke's round cap reaches only ~1.5 px)
    assert img[5:19, 10].min() > 0.9  # the stroke down column 10
    assert img.sum() == pytest.approx(reference_render(pts, samples=16).sum(), rel=0.03)


def test_width_grows_as_the_brush_presses():
    z = torch.tensor([0.0, 1.0, 3.9, 4.0, 5.0])
    w = width_px(z, PEN)
    assert [float(v) for v in w] == pytest.approx([PEN.width_px(float(v)) for v in z])
    ink = [render_trajectory(np.array([[4, 14, 1], [24, 14, zz]], np.float32)).sum() for zz in (0.0, 2.0, 3.5)]
    assert ink[0] > ink[1] > ink[2] > 0


def test_batch_and_bad_shapes():
    rng = np.random.default_rng(3)
    pts = np.stack([random_trajectory(rng, 5) for _ in range(3)])
    batch = render_batch(torch.from_numpy(pts)).numpy()
    for i in range(3):
        assert np.allclose(batch[i], render_trajectory(pts[i]))
    with pytest.raises(ValueError, match=r"\[k, 3\]"):
        render_trajectory(np.zeros((4, 2)))


def test_agrees_with_the_runtime_renderer_that_matches_the_camera():
    """runtime.render samples the 10x10-per-pixel grid the vision pipeline rectifies to (contracts)."""
    from runtime.render import render_trajectory as runtime_render

    rng = np.random.default_rng(11)
    for _ in range(4):
        pts = random_trajectory(rng, 7)
        ours, theirs = render_trajectory(pts), runtime_render(pts, PEN)
        assert np.abs(ours - theirs).mean() < 0.005 and np.abs(ours - theirs).max() < 0.2
