"""cal-eval end to end: hand-built models with known answers, the shipped models, and clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import scripted
import torch

from runtime.policy import load_policy
from trainer.evaluate import cli, sampling

torch.set_num_threads(1)
SHIPPED = Path(__file__).resolve().parents[1] / "runtime" / "models"

SEVEN = np.array([[6.0, 6.0, 5.0], [21.0, 6.0, 1.0], [12.0, 23.0, 1.0]])  # bar left to right, then down


def test_scripted_model_writes_its_points_exactly(tmp_path):
    scripted.export_scripted(SEVEN, 7, tmp_path / "digit_7.onnx")
    w = sampling.write_digit(tmp_path, 7, 2, seed=0)
    assert w.traj[0] == pytest.approx(SEVEN, abs=1e-3)
    assert w.images[0].sum() > 20 and w.frames[0, 0].sum() == 0  # step 1 only places the brush


@pytest.mark.slow
def test_cal_eval_on_scripted_models_gets_the_known_answers(tmp_path, capsys):
    models = tmp_path / "models"
    scripted.export_scripted(SEVEN, 7, models / "digit_7.onnx", point_std=0.01)
    one = np.array([[14.0, 5.0, 5.0], [14.0, 14.0, 1.0], [14.0, 23.0, 1.0]])
    scripted.export_scripted(one, 1, models / "digit_1.onnx", point_std=0.01)
    out = tmp_path / "out"
    rc = cli.main(["--models", str(models), "--out", str(out), "--samples", "6", "--gan-train-epochs", "2"])
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    assert set(res["digits"]) == {"1", "7"}
    seven = res["digits"]["7"]
    assert seven["recognisability"] == 1.0 and seven["order"]["human_direction"] == 1.0
    assert res["digits"]["1"]["recognisability"] == 1.0
    for f in ("README.md", "fig8_grid.png", "fig9_process.png", "samples.npz"):
        assert (out / f).is_file()
    readme = (out / "README.md").read_text()
    assert "Table II" in readme and "22.9400" in readme  # the paper's numbers are beside ours
    # the reversed seven: starts at the bottom, a person never writes it that way
    rev_pts = SEVEN[::-1].copy()
    rev_pts[:, 2] = [5.0, 1.0, 1.0]
    scripted.export_scripted(rev_pts, 7, tmp_path / "rev" / "digit_7.onnx", point_std=0.01)
    rc = cli.main(["--models", str(tmp_path / "rev"), "--out", str(tmp_path / "o2"), "--samples", "4",
                   "--no-figures", "--gan-train-epochs", "1"])
    assert rc == 0
    r2 = json.loads((tmp_path / "o2" / "results.json").read_text())["digits"]["7"]
    assert r2["order"]["human_direction"] == 0.0
    assert r2["order"]["start_error"] > seven["order"]["start_error"]


@pytest.mark.slow
def test_cal_eval_on_the_shipped_models(tmp_path):
    present = [d for d in range(10) if (SHIPPED / f"digit_{d}.onnx").is_file()]
    if not present:
        pytest.skip("no shipped models in runtime/models yet (make models)")
    out = tmp_path / "out"
    rc = cli.main(["--models", str(SHIPPED), "--out", str(out), "--samples", "4", "--no-figures",
                   "--gan-train-epochs", "1", "--no-order"])
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    assert sorted(int(d) for d in res["digits"]) == present
    for d in present:
        r = res["digits"][str(d)]
        assert 0.0 <= r["recognisability"] <= 1.0
        assert np.isfinite(r["quality"]["fid"]) and r["quality"]["ssim"]["pairwise"] <= 1.0
        assert len(np.load(out / "samples.npz")[f"traj_{d}"][0]) == load_policy(SHIPPED, d).k


def test_missing_models_dir_is_a_clear_error(tmp_path, capsys):
    rc = cli.main(["--models", str(tmp_path / "nope"), "--out", str(tmp_path / "o")])
    assert rc == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "does not exist" in err and len(err.strip().splitlines()) == 1


def test_empty_models_dir_and_bad_digits_are_clear_errors(tmp_path, capsys):
    rc = cli.main(["--models", str(tmp_path), "--out", str(tmp_path / "o")])
    assert rc == 1 and "no digit_D.onnx" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:  # refused by the parser (argtypes.integer), before anything is read
        cli.main(["--models", str(tmp_path), "--out", str(tmp_path / "o"), "--digits", "12"])
    assert e.value.code == 2 and "--digits: 12 is outside 0..9" in capsys.readouterr().err
    rc = cli.main(["--models", str(tmp_path), "--out", str(tmp_path / "o"), "--digits", "3"])
    assert rc == 1 and "digit_3.onnx" in capsys.readouterr().err


@pytest.mark.hil
@pytest.mark.slow
def test_cal_eval_through_hil_writes_on_the_emulator(tmp_path):
    models = tmp_path / "models"
    scripted.export_scripted(SEVEN, 7, models / "digit_7.onnx", point_std=0.0)
    out = tmp_path / "out"
    rc = cli.main(["--models", str(models), "--out", str(out), "--samples", "3", "--through", "hil",
                   "--hil-samples", "2", "--no-order", "--gan-train-epochs", "1"])
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    hil = res["hil"]["7"]
    assert hil["samples"] == 2 and (out / "hil_grid.png").is_file()
    # the arm wrote the same commanded points, twice on one emulator wiped between them; both camera
    # images are a 7 the classifier reads (the second is not written over the first)
    for traj in np.load(out / "samples.npz")["traj_7"][:2]:
        assert traj == pytest.approx(SEVEN, abs=0.05)
    assert hil["recognisability"] == 1.0
    assert "HIL loop" in (out / "README.md").read_text()


def test_recognise_tool_reads_the_shipped_models_and_refuses_a_missing_dir(tmp_path, capsys):
    from tools.recognise import main as recognise

    if not (SHIPPED / "digit_1.onnx").is_file():
        pytest.skip("no shipped model for digit 1 (make models)")
    assert recognise([str(SHIPPED), "--digits", "1", "--samples", "6"]) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith(f"digit 1: k={load_policy(SHIPPED, 1).k} recognisability=") and "strokes={" in line
    assert recognise([str(tmp_path), "--digits", "1"]) == 2
    assert "no model for digit 1" in capsys.readouterr().err
