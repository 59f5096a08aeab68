"""The fit loop in-process: results do not depend on --threads (pipelined update vs sequential); h0_source."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from trainer.fit import TrainConfig, fit, quick
from trainer.vae import VAEConfig


def synthetic_inputs(k: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    train = rng.random((30, 28, 28), np.float32) * (rng.random((30, 28, 28)) > 0.8)
    labels = np.c_[rng.uniform(5, 23, (5 * k, 2)), rng.uniform(0, 4.5, 5 * k)].reshape(5, k, 3)
    return train.astype(np.float32), labels.astype(np.float32)


def test_threads_do_not_change_the_result(tmp_path):
    base = replace(quick(TrainConfig(digit=2)), particles=30, generations=6, n_train=30, progress=False,
                   vae=VAEConfig(epochs=1))
    inputs = synthetic_inputs(base.k)
    results = []
    for threads in (1, 2):
        out = tmp_path / f"t{threads}"
        fit(replace(base, threads=threads), out, inputs=inputs, plots=False)
        results.append(torch.load(out / "digit_2" / "result.pt", weights_only=False))
        cp = torch.load(out / "digit_2" / "checkpoint.pt", weights_only=False)["state"]["swarm"]
        results[-1]["X"] = cp["X"]
    a, b = results
    assert torch.equal(a["X"], b["X"]) and torch.equal(a["particle"], b["particle"])
    assert a["fitness_validation"] == b["fitness_validation"]


def test_h0_source_sample_draws_h0_from_the_shape_targets_posterior(tmp_path):
    """h0_source="sample": draw r's h0 statistics are the VAE posterior of its shape-target image, and the
    exported model carries that bank for the runtime."""
    from trainer.export import metadata
    from trainer.fit import make_problem
    from trainer.vae import train_vae

    cfg = replace(quick(TrainConfig(digit=2)), particles=8, generations=2, n_train=30, progress=False,
                  h0_source="sample", vae=VAEConfig(epochs=1))
    train, labels = synthetic_inputs(cfg.k)
    _, stats = train_vae(train, cfg.vae, seed=0)
    assert np.asarray(stats.h0_bank_mean).shape == (30, 28) == np.asarray(stats.h0_bank_std).shape
    prob = make_problem(cfg, train, labels, stats.as_dict())
    noise = prob.noise(3)
    mean, std = prob.h0_stats(noise)
    assert mean.shape == (cfg.draws, 28)
    for r, j in enumerate(noise.target_idx.tolist()):
        assert torch.equal(mean[r], torch.tensor(stats.h0_bank_mean[j]))
        assert torch.equal(std[r], torch.tensor(stats.h0_bank_std[j]))
    digit_mean, _ = make_problem(replace(cfg, h0_source="digit"), train, labels, stats.as_dict()).h0_stats(noise)
    assert digit_mean.shape == (28,)

    summary = fit(cfg, tmp_path, inputs=(train, labels), plots=False)
    assert summary["config"]["h0_source"] == "sample"
    res = torch.load(tmp_path / "digit_2" / "result.pt", weights_only=False)
    bank = json.loads(metadata(res)["h0_bank"])
    assert np.allclose(bank["mean"], stats.h0_bank_mean, rtol=1e-4, atol=1e-6)
    assert "h0_bank" not in metadata({**res, "config": {**res["config"], "h0_source": "digit"}})


def test_h0_source_sample_refuses_statistics_without_the_bank():
    from trainer.fit import FitError, make_problem

    cfg = replace(quick(TrainConfig(digit=2)), n_train=30, h0_source="sample")
    train, labels = synthetic_inputs(cfg.k)
    stats = {"h0_mean": [0.0] * 28, "h0_std": [1.0] * 28, "point_std": [0.02] * 3}
    with pytest.raises(FitError, match="per-image VAE posteriors"):
        make_problem(cfg, train, labels, stats)
    with pytest.raises(FitError, match="h0_source must be"):
        TrainConfig(digit=2, h0_source="image")
