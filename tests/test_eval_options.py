"""Options issue 7 added to the trainer (init=labels/styles, seq_metric, shape_blur, points); --set overrides."""

from __future__ import annotations

import pytest
import torch

from trainer.fit import FitError, TrainConfig
from trainer.fitness import FitnessConfig, fitness, similarities
from trainer.gru import PARAM_COUNT
from trainer.seed_labels import (
    _in_cell,
    affine_spread,
    fit_seed,
    shape_moments,
    style_of,
    teacher_canvases,
    transformed,
)
from trainer.writer import WriterConfig

torch.set_num_threads(1)
LABELS = torch.tensor([[[6.0, 6.0, 4.5], [21.0, 6.0, 1.0], [12.0, 23.0, 1.0]],
                       [[7.0, 7.0, 4.5], [20.0, 7.0, 1.0], [13.0, 22.0, 1.0]]])


def test_teacher_canvases_follow_the_segment_semantics():
    c = teacher_canvases(LABELS, WriterConfig())
    assert c.shape == (2, 3, 784)
    assert c[:, 0].sum() == 0 and c[:, 1].sum() == 0  # Q_1 only places the brush
    assert (c[:, 2].sum(-1) > 10).all()  # step 3 sees the bar Q_1 -> Q_2


def test_fit_seed_learns_the_labels_and_respects_bounds():
    lo, hi = -torch.full((PARAM_COUNT,), 0.5), torch.full((PARAM_COUNT,), 0.5)
    h0m, h0s, T = torch.zeros(28), torch.full((28,), 0.1), torch.tensor([28.0, 28.0, 5.0])

    def err(x: torch.Tensor) -> float:
        from trainer.gru import to_module

        m = to_module(x)
        canv = teacher_canvases(LABELS, WriterConfig())
        h = h0m.expand(2, 28)
        e = 0.0
        with torch.no_grad():
            for i in range(3):
                mean, h = m(canv[:, i], h)
                e += float(((mean - LABELS[:, i] / T) ** 2).mean())
        return e

    x0 = fit_seed(LABELS, h0m, h0s, T, WriterConfig(), lo, hi, seed=0, steps=0)
    x = fit_seed(LABELS, h0m, h0s, T, WriterConfig(), lo, hi, seed=0, steps=30, draws=2)
    assert x.shape == (PARAM_COUNT,) and bool((x >= lo).all() and (x <= hi).all())
    assert err(x) < 0.3 * err(x0)


def test_distance_sequence_similarity_is_one_on_the_label_and_falls_with_offset():
    cfg = FitnessConfig(seq_metric="distance", seq_sigma_px=4.0)
    img = torch.rand(1, 784)
    s0 = similarities(img, img, LABELS[:1], LABELS[:1], cfg)
    assert float(s0.sequence) == pytest.approx(1.0) and float(s0.centred) == pytest.approx(1.0)
    near = similarities(img, img, LABELS[:1] + torch.tensor([1.0, 0, 0]), LABELS[:1], cfg).sequence
    far = similarities(img, img, LABELS[:1] + torch.tensor([6.0, 0, 0]), LABELS[:1], cfg).sequence
    assert 1.0 > float(near) > float(far) > 0.0
    # the paper's cosine barely notices a shift of the same size (the saturation the option fixes)
    cos_far = similarities(img, img, LABELS[:1] + torch.tensor([6.0, 0, 0]), LABELS[:1], FitnessConfig()).sequence
    assert float(cos_far) > 0.95


def test_shape_blur_gives_signal_before_strokes_overlap():
    a = torch.zeros(1, 28, 28)
    b = torch.zeros(1, 28, 28)
    a[0, 5:20, 10] = 1
    b[0, 5:20, 13] = 1  # parallel stroke 3 px away: no overlap
    plain = similarities(a.reshape(1, 784), b.reshape(1, 784), LABELS[:1], LABELS[:1], FitnessConfig()).shape
    blurred = similarities(a.reshape(1, 784), b.reshape(1, 784), LABELS[:1], LABELS[:1],
                           FitnessConfig(shape_blur_px=1.5)).shape
    assert float(plain) == pytest.approx(0.0, abs=1e-6) and float(blurred) > 0.2


def test_in_cell_moves_the_noise_into_the_asked_cell_by_a_swap():
    g = torch.Generator().manual_seed(0)
    eps = torch.randn(500, 28, generator=g)
    cell = torch.randint(0, 5, (500,), generator=g)
    out = _in_cell(eps, cell, 5)
    assert torch.equal(style_of(out, 5), cell)
    assert torch.equal(out.sort(-1).values, eps.sort(-1).values)  # the same numbers, two swapped
    assert torch.equal(out[:, 5:], eps[:, 5:])


def test_styles_seed_writes_the_label_of_its_h0_cell():
    """init="styles": h0 noise in cell l makes the seed write label l, not the labels' average."""
    lo, hi = -torch.full((PARAM_COUNT,), 0.5), torch.full((PARAM_COUNT,), 0.5)
    h0m, h0s, T = torch.zeros(28), torch.ones(28), torch.tensor([28.0, 28.0, 5.0])
    labels = torch.tensor([[[5.0, 5.0, 4.5], [22.0, 5.0, 1.0], [5.0, 22.0, 1.0]],
                           [[22.0, 22.0, 4.5], [5.0, 22.0, 1.0], [22.0, 5.0, 1.0]]])
    x = fit_seed(labels, h0m, h0s, T, WriterConfig(), lo, hi, seed=0, steps=150, draws=8, styles=True)
    from trainer.gru import to_module

    m = to_module(x)
    g = torch.Generator().manual_seed(1)
    canv = teacher_canvases(labels, WriterConfig())
    with torch.no_grad():
        for lab in range(2):
            eps = _in_cell(torch.randn(64, 28, generator=g), torch.full((64,), lab), 2)
            mean, _ = m(canv[lab, 0].expand(64, 784), h0m + h0s * eps)
            first = mean.mean(0) * T
            assert float((first[:2] - labels[lab, 0, :2]).norm()) < float((first[:2] - labels[1 - lab, 0, :2]).norm())
    with pytest.raises(ValueError, match="styles"):
        fit_seed(labels, h0m[None].expand(3, 28), h0s[None].expand(3, 28), T, WriterConfig(), lo, hi, seed=0,
                 steps=1, styles=True)


def test_affine_transform_slants_and_widens_by_the_noise_and_spread_is_measured():
    from trainer.writer import render_batch

    T = torch.tensor([28.0, 28.0, 5.0])
    lab = torch.tensor([[[14.0, 6.0, 4.5], [14.0, 22.0, 1.0], [10.0, 22.0, 1.0]]])  # a stem and a foot
    eps = torch.zeros(3, 28)
    eps[1, 0], eps[2, 1] = 1.0, 1.0
    out = transformed(lab.expand(3, 3, 3), eps, 0.25, 0.2, T)
    assert torch.allclose(out[0], lab[0])  # zero noise: unchanged
    assert torch.equal(out[:, :, 1:], lab.expand(3, 3, 3)[:, :, 1:])  # y and z never move
    c = lab[0, :, :2].mean(0)
    assert torch.allclose(out[1, 0, 0] - out[1, 1, 0], torch.tensor(0.25 * (6.0 - 22.0)))  # sheared top
    assert torch.allclose(out[2, :, 0] - c[0], (lab[0, :, 0] - c[0]) * torch.exp(torch.tensor(0.2)))
    sh, _ = shape_moments(render_batch(out[:2], WriterConfig()).numpy())
    assert sh[1] > sh[0] + 0.1  # the measured shear follows
    # the spread the labels lack: none when the "training images" are the labels themselves
    noise = torch.randn(50, 28, generator=torch.Generator().manual_seed(0))
    imgs = render_batch(transformed(lab.expand(50, 3, 3), noise, 0.3, 0.2, T), WriterConfig()).numpy()
    one = render_batch(lab, WriterConfig()).numpy()
    s_std, w_std = affine_spread(imgs, one)
    assert 0.15 < s_std < 0.5 and 0.1 < w_std < 0.4
    assert affine_spread(one.repeat(5, 0), one) == pytest.approx((0.0, 0.0), abs=1e-6)


def test_affine_seed_slants_with_the_h0_noise():
    lo, hi = -torch.full((PARAM_COUNT,), 0.5), torch.full((PARAM_COUNT,), 0.5)
    h0m, h0s, T = torch.zeros(28), torch.ones(28), torch.tensor([28.0, 28.0, 5.0])
    lab = torch.tensor([[[14.0, 5.0, 4.5], [14.0, 23.0, 1.0], [20.0, 23.0, 1.0]]])
    x = fit_seed(lab, h0m, h0s, T, WriterConfig(), lo, hi, seed=0, steps=150, draws=32, affine=(0.4, 0.0))
    from trainer.gru import to_module

    m = to_module(x)
    eps = torch.zeros(2, 28)
    eps[0, 0], eps[1, 0] = -1.5, 1.5
    with torch.no_grad():
        first, _ = m(torch.zeros(2, 784), h0m + h0s * eps)
    # a positive shear moves the top (first point, above the centre) to the left: x' = x + s (y - cy), y < cy
    assert float(first[0, 0] - first[1, 0]) * 28 > 2.0
    with pytest.raises(FitError, match="init_affine"):
        TrainConfig(digit=3, init="uniform", init_affine=1.0)


def test_closed_loop_seed_steps_train_on_the_grus_own_canvas():
    lo, hi = -torch.full((PARAM_COUNT,), 0.5), torch.full((PARAM_COUNT,), 0.5)
    h0m, h0s, T = torch.zeros(28), torch.full((28,), 0.1), torch.tensor([28.0, 28.0, 5.0])
    base = fit_seed(LABELS, h0m, h0s, T, WriterConfig(), lo, hi, seed=0, steps=20, draws=2)
    again = fit_seed(LABELS, h0m, h0s, T, WriterConfig(), lo, hi, seed=0, steps=20, draws=2)
    more = fit_seed(LABELS, h0m, h0s, T, WriterConfig(), lo, hi, seed=0, steps=20, draws=2, closed_loop_steps=10)
    assert torch.equal(base, again)  # seeded
    assert bool((more >= lo).all() and (more <= hi).all())

    def own_canvas_error(x: torch.Tensor) -> float:  # the GRU writing on its own canvas, against the labels
        from trainer.gru import to_module
        from trainer.writer import BatchCanvas

        m, canvas = to_module(x), BatchCanvas(2, WriterConfig())
        img, prev, h, e = torch.zeros(2, 784), None, h0m.expand(2, 28), 0.0
        with torch.no_grad():
            for i in range(3):
                mean, h = m(img, h)
                e += float(((mean - LABELS[:, i] / T) ** 2).mean())
                if prev is not None:
                    img = canvas.draw(prev, mean * T).reshape(2, 784)
                prev = mean * T
        return e

    assert own_canvas_error(more) < own_canvas_error(base)


def test_paper_defaults_are_unchanged():
    cfg = FitnessConfig()
    assert (cfg.seq_metric, cfg.shape_blur_px, cfg.name, cfg.alpha, cfg.beta, cfg.gamma) == (
        "cosine", 0.0, "eq14", 0.2, 0.5, 0.3)
    assert TrainConfig(digit=3).init == "uniform"
    with pytest.raises(FitError, match="init"):
        TrainConfig(digit=3, init="zeros")
    with pytest.raises(ValueError, match="seq_metric"):
        FitnessConfig(seq_metric="l7")
    img = torch.rand(2, 784)
    f = fitness(img, img, LABELS, LABELS, cfg)
    assert f.shape == (2,)


def test_set_overrides_apply_and_reject_unknown_keys():
    from trainer.recipe import RecipeError, apply_sets

    cfg = apply_sets(TrainConfig(digit=2), ["init=labels", "fitness.seq_metric=distance", "draws=4",
                                            "fitness.center_sign=1.0"])
    assert cfg.init == "labels" and cfg.fitness.seq_metric == "distance" and cfg.draws == 4
    assert cfg.fitness.center_sign == 1.0
    with pytest.raises(RecipeError, match="unknown key 'fitness.nope'"):
        apply_sets(TrainConfig(digit=2), ["fitness.nope=1"])


def test_points_option_sets_k_and_is_validated():
    assert TrainConfig(digit=4).k == 4 and TrainConfig(digit=4, points=5).k == 5
    with pytest.raises(FitError, match="points"):
        TrainConfig(digit=4, points=1)
