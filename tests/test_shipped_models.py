"""The shipped models still write what the committed report measured (report/samples.npz)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from runtime.policy import load_policy
from trainer.evaluate.sampling import write_sim

REPO = Path(__file__).resolve().parents[1]
SAMPLES = REPO / "report" / "samples.npz"


@pytest.mark.slow
@pytest.mark.parametrize("digit", range(10))
def test_shipped_model_writes_the_reports_samples(digit):
    ref = np.load(SAMPLES)
    n = ref[f"traj_{digit}"].shape[0]  # the report's --samples, seed 0 (report/results.json)
    w = write_sim(load_policy(REPO / "runtime" / "models", digit), n, seed=0)
    # 1e-4 paper units (28 px across the box): far below a pixel; the h0 arithmetic changed in its last
    # float32 bits after the report was written, nothing else may
    assert np.abs(w.traj - ref[f"traj_{digit}"]).max() < 1e-4
    assert np.abs(w.images - ref[f"images_{digit}"].astype(np.float32)).max() < 2e-3  # stored as float16


def test_fingerprint_compare_names_the_arrays_that_differ(tmp_path, capsys):
    from tools.fingerprint import main

    a = {"traj_3": np.zeros((2, 7, 3)), "weights_paper_3": np.arange(4, dtype=np.float32)}
    np.savez(tmp_path / "a.npz", **a)
    np.savez(tmp_path / "same.npz", **a)
    np.savez(tmp_path / "b.npz", **{**a, "weights_paper_3": np.array([0, 1, 2, 3.0000002], np.float32)})
    assert main(["--compare", str(tmp_path / "a.npz"), str(tmp_path / "same.npz")]) == 0
    assert "bit-identical (2 arrays)" in capsys.readouterr().out
    assert main(["--compare", str(tmp_path / "a.npz"), str(tmp_path / "b.npz")]) == 1
    assert capsys.readouterr().out.strip() == "DIFFERENT: weights_paper_3"
    assert main(["--compare", str(tmp_path / "a.npz"), str(tmp_path / "missing.npz")]) == 2
