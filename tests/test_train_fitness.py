"""Fitness of Eq. 14 / Eq. 20 on hand-made cases (lower is better)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trainer.fitness import FitnessConfig, fitness, similarities
from trainer.writer import render_trajectory

LABEL = np.array([[8, 5, 4.5], [8, 12, 1.0], [14, 12, 1.0], [19, 16, 1.0], [14, 23, 1.0]], np.float32)


def score(traj: np.ndarray, labels: np.ndarray, cfg: FitnessConfig, target: np.ndarray | None = None) -> float:
    img = torch.from_numpy(render_trajectory(traj)).reshape(1, -1)
    tgt = img if target is None else torch.from_numpy(target).reshape(1, -1)
    return float(fitness(img, tgt, torch.from_numpy(traj)[None], torch.from_numpy(labels), cfg)[0])


def labels_around(base: np.ndarray, n: int = 5, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([base + np.c_[rng.normal(0, 0.7, (len(base), 2)), np.zeros(len(base))] for _ in range(n)]
                    ).astype(np.float32)


def test_identical_trajectory_scores_best_possible():
    cfg = FitnessConfig()
    labels = np.stack([LABEL] * 5)
    f = score(LABEL, labels, cfg)
    assert f == pytest.approx(-(cfg.alpha + cfg.beta + cfg.gamma), abs=1e-5)  # every cosine is 1


def test_reversed_order_is_clearly_worse():
    labels = labels_around(LABEL)
    target = render_trajectory(LABEL)
    for cfg in (FitnessConfig(), FitnessConfig(name="eq20")):
        same = score(LABEL, labels, cfg, target)
        rev = score(LABEL[::-1].copy(), labels, cfg, target)
        assert rev > same + 0.1, (cfg.name, same, rev)


def test_terms_signs_and_combination():
    labels = labels_around(LABEL)
    traj = torch.from_numpy(LABEL[::-1].copy())[None]
    img = torch.rand(1, 784)
    s = similarities(img, img, traj, torch.from_numpy(labels), FitnessConfig())
    assert float(s.shape[0]) == pytest.approx(1.0, abs=1e-6)
    assert float(s.centred[0]) < 0  # reversed: the centred sequences point the other way
    reward = FitnessConfig()
    printed = FitnessConfig(center_sign=1.0)
    f_r = float(fitness(img, img, traj, torch.from_numpy(labels), reward)[0])
    f_p = float(fitness(img, img, traj, torch.from_numpy(labels), printed)[0])
    assert f_p - f_r == pytest.approx(2 * reward.gamma * float(s.centred[0]), abs=1e-5)
    s_max = similarities(img, img, traj, torch.from_numpy(labels), FitnessConfig(label_combine="max"))
    assert float(s_max.sequence[0]) >= float(s.sequence[0])
    eq20 = FitnessConfig(name="eq20", lam=0.4)
    f20 = float(fitness(img, img, traj, torch.from_numpy(labels), eq20)[0])
    assert f20 == pytest.approx(-0.4 * float(s.shape[0]) - 0.6 * float(s.sequence[0]), abs=1e-6)


@pytest.mark.parametrize("kw", [dict(name="eq99"), dict(center_sign=0.5), dict(label_combine="min"),
                                dict(shape_target="best"), dict(eta=0.0), dict(lam=1.5)])
def test_bad_config_is_refused(kw):
    with pytest.raises(ValueError):
        FitnessConfig(**kw)


def test_nearest_shape_target_rewards_resembling_any_training_image():
    img = torch.from_numpy(render_trajectory(LABEL)).reshape(1, -1)
    other = torch.from_numpy(render_trajectory(LABEL + np.array([6.0, 0, 0], np.float32))).reshape(1, -1)
    blank_far = torch.zeros(1, 784)
    blank_far[0, 0] = 1.0  # one ink pixel far from the stroke: cosine ~0
    targets = torch.cat([other, img, blank_far])  # the written image is one of the "training images"
    traj, labels = torch.from_numpy(LABEL)[None], torch.from_numpy(np.stack([LABEL] * 5))
    top1 = similarities(img, targets, traj, labels, FitnessConfig(shape_target="nearest", shape_topk=1)).shape
    top2 = similarities(img, targets, traj, labels, FitnessConfig(shape_target="nearest", shape_topk=2)).shape
    direct = similarities(img, other, traj, labels, FitnessConfig()).shape
    assert float(top1[0]) == pytest.approx(1.0, abs=1e-5)
    assert float(top2[0]) == pytest.approx((1.0 + float(direct[0])) / 2, abs=1e-5)
    assert float(direct[0]) < 0.9  # the shifted copy really is a worse match


@pytest.mark.parametrize("kw, msg", [({"shape_target": "nope"}, "shape_target"), ({"shape_topk": 0}, "shape_topk")])
def test_new_options_are_validated(kw, msg):
    with pytest.raises(ValueError, match=msg):
        FitnessConfig(**kw)
