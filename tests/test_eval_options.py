"""Options beyond the paper that the shipped models use (init=labels, points); --set overrides."""

from __future__ import annotations

import pytest
import torch

from trainer.fit import FitError, TrainConfig
from trainer.fitness import FitnessConfig, fitness
from trainer.gru import PARAM_COUNT
from trainer.seed_labels import fit_seed, teacher_canvases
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


def test_paper_defaults_are_unchanged():
    cfg = FitnessConfig()
    assert (cfg.name, cfg.alpha, cfg.beta, cfg.gamma, cfg.shape_target) == ("eq14", 0.2, 0.5, 0.3, "sample")
    assert TrainConfig(digit=3).init == "uniform"
    with pytest.raises(FitError, match="init"):
        TrainConfig(digit=3, init="zeros")
    img = torch.rand(2, 784)
    f = fitness(img, img, LABELS, LABELS, cfg)
    assert f.shape == (2,)


def test_set_overrides_apply_and_reject_unknown_keys():
    from trainer.recipe import RecipeError, apply_sets

    cfg = apply_sets(TrainConfig(digit=2), ["init=labels", "fitness.label_combine=max", "draws=4",
                                            "fitness.center_sign=1.0"])
    assert cfg.init == "labels" and cfg.fitness.label_combine == "max" and cfg.draws == 4
    assert cfg.fitness.center_sign == 1.0
    with pytest.raises(RecipeError, match="unknown key 'fitness.nope'"):
        apply_sets(TrainConfig(digit=2), ["fitness.nope=1"])


def test_points_option_sets_k_and_is_validated():
    assert TrainConfig(digit=4).k == 4 and TrainConfig(digit=4, points=5).k == 5
    with pytest.raises(FitError, match="points"):
        TrainConfig(digit=4, points=1)
