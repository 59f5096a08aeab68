"""The fit loop in-process: results do not depend on threads (pipelined update vs sequential)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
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


def test_style_is_recorded_but_does_not_change_training_and_the_curve_trains(tmp_path):
    """style_scale only adds the measured style to the result (training is in the canonical frame, so the
    shipped weights stand for a run with it); a catmull-rom run trains and records its curve."""
    base = replace(quick(TrainConfig(digit=2)), particles=12, generations=3, n_train=30, progress=False,
                   vae=VAEConfig(epochs=1))
    inputs = synthetic_inputs(base.k)
    res = {}
    for name, cfg in (("plain", base), ("styled", replace(base, style_scale=0.7)),
                      ("curved", replace(base, curve="catmull-rom"))):
        fit(cfg, tmp_path / name, inputs=inputs, plots=False)
        res[name] = torch.load(tmp_path / name / "digit_2" / "result.pt", weights_only=False)
    assert torch.equal(res["plain"]["particle"], res["styled"]["particle"])
    assert res["plain"]["style"] is None and res["styled"]["style"]["scale"] == 0.7
    assert res["curved"]["writer"]["curve"]["kind"] == "catmull-rom"
    assert not torch.equal(res["plain"]["particle"], res["curved"]["particle"])  # the writer changed what it saw
