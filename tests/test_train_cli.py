"""cal-train fit/export end to end: a --quick fit + export, resume after SIGKILL, export parity, bad arguments."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from trainer.cli import main
from trainer.export import check_parity
from trainer.gru import to_module

REPO = Path(__file__).resolve().parents[1]
DIGIT = 1
# a short quick run with frequent checkpoints, so that a kill lands mid-run
QUICK = ["--quick", "--set", "generations=150", "--set", "checkpoint_every=3", "--no-progress", "--seed", "4"]


def cal_train(*args: str, **kw) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "trainer.cli", *args], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def finish(p: subprocess.Popen, timeout: float = 240) -> tuple[int, str, str]:
    out, err = p.communicate(timeout=timeout)
    return p.returncode, out, err


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory) -> Path:
    runs = tmp_path_factory.mktemp("runs")
    code, out, err = finish(cal_train("fit", "--digit", str(DIGIT), "--out", str(runs), *QUICK))
    assert code == 0, err
    assert f"digit {DIGIT}: fitness" in out
    return runs


def load_result(runs: Path) -> dict:
    return torch.load(runs / f"digit_{DIGIT}" / "result.pt", weights_only=False)


@pytest.mark.hil
@pytest.mark.slow
def test_quick_fit_writes_run_and_figures(quick_run):
    rd = quick_run / f"digit_{DIGIT}"
    for name in ("checkpoint.pt", "result.pt", "history.json", "fitness_curve.png", "writing_process.png"):
        assert (rd / name).stat().st_size > 0, name
    hist = json.loads((rd / "history.json").read_text())
    assert len(hist["best"]) == 151 and hist["summary"]["config"]["preset"] == "quick"
    assert all(b2 <= b1 for b1, b2 in zip(hist["best"], hist["best"][1:], strict=False))  # best-ever never rises
    assert hist["best"][-1] < hist["best"][0]  # the swarm improved


@pytest.mark.hil
@pytest.mark.slow
def test_resume_after_sigkill_reproduces_the_uninterrupted_run(quick_run, tmp_path):
    p = cal_train("fit", "--digit", str(DIGIT), "--out", str(tmp_path), *QUICK)
    cp = tmp_path / f"digit_{DIGIT}" / "checkpoint.pt"
    deadline = time.monotonic() + 200
    while not cp.exists() and p.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert cp.exists(), "no checkpoint appeared"
    time.sleep(0.2)
    p.send_signal(signal.SIGKILL)
    p.communicate(timeout=30)
    assert p.returncode == -signal.SIGKILL
    assert not (tmp_path / f"digit_{DIGIT}" / "result.pt").exists(), "the run finished before it was killed"
    code, out, err = finish(cal_train("fit", "--digit", str(DIGIT), "--out", str(tmp_path), *QUICK, "--resume"))
    assert code == 0, err
    a, b = load_result(quick_run), load_result(tmp_path)
    assert torch.equal(a["particle"], b["particle"])
    assert a["fitness_validation"] == b["fitness_validation"]
    ha = json.loads((quick_run / f"digit_{DIGIT}" / "history.json").read_text())
    hb = json.loads((tmp_path / f"digit_{DIGIT}" / "history.json").read_text())
    assert ha["best"] == hb["best"] and ha["mean"] == hb["mean"]


@pytest.mark.hil
@pytest.mark.slow
def test_resume_refuses_a_checkpoint_of_another_config(quick_run, capsys):
    code = main(["fit", "--digit", str(DIGIT), "--out", str(quick_run), *QUICK, "--resume", "--set", "phi=0.3"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.startswith("error: ") and "\n" not in err
    assert "another config" in err and "phi" in err


@pytest.mark.hil
@pytest.mark.slow
def test_export_parity_and_metadata(quick_run, tmp_path):
    code = main(["export", "--onnx", "--digit", str(DIGIT), "--runs", str(quick_run), "--out", str(tmp_path)])
    assert code == 0
    path = tmp_path / f"digit_{DIGIT}.onnx"
    model = onnx.load(str(path))
    assert not list(tmp_path.glob("*.tmp")) and len(list(tmp_path.iterdir())) == 1  # one file, no external data
    assert {o.domain: o.version for o in model.opset_import}[""] == 17
    meta = {p.key: p.value for p in model.metadata_props}
    for key in ("format_version", "digit", "k", "T", "h0_mean", "h0_std", "point_std", "pen", "writer", "fitness",
                "train_config", "versions"):
        assert key in meta, key
    assert meta["format_version"] == "2" and meta["digit"] == str(DIGIT) and meta["k"] == "3"
    assert json.loads(meta["curve"])["kind"] == "polyline" and "style" not in meta
    assert len(json.loads(meta["h0_mean"])) == 28 and len(json.loads(meta["point_std"])) == 3
    assert json.loads(meta["train_config"])["preset"] == "quick"
    assert set(json.loads(meta["pen"])) == {"contact_z", "width_at_contact_px", "width_at_zero_px"}
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["image", "h"]
    assert [o.name for o in sess.get_outputs()] == ["mean", "h_out"]
    torch_model = to_module(load_result(quick_run)["particle"])
    assert check_parity(torch_model, path.read_bytes(), trials=4, seed=9) < 1e-5
    rng = np.random.default_rng(0)
    img, h = rng.random((1, 784), np.float32), rng.standard_normal((1, 28)).astype(np.float32)
    mean, h_out = sess.run(None, {"image": img, "h": h})
    with torch.no_grad():
        m_t, h_t = torch_model(torch.from_numpy(img), torch.from_numpy(h))
    assert np.abs(mean - m_t.numpy()).max() < 1e-5 and np.abs(h_out - h_t.numpy()).max() < 1e-5
    assert mean.min() > 0 and mean.max() < 1


@pytest.mark.parametrize("argv, needle", [
    (["fit", "--digit", "12"], "--digit: 12 is outside 0..9"),
    (["fit", "--digit", "3", "--all"], "not allowed with"),
    (["fit"], "one of the arguments"),
    (["fit", "--digit", "3", "--set", "particles=many"], "particles must be int, got 'many'"),
    (["fit", "--digit", "3", "--set", "phi=nan"], "phi must be a finite number"),
    (["fit", "--digit", "3", "--set", "particles=1"], "particles must be >= 2"),
    (["fit", "--digit", "3", "--set", "generations=-5"], "generations must be >= 0"),
    (["fit", "--digit", "3", "--set", "fitness.name=eq99"], "fitness.name must be one of eq14, eq20"),
    (["fit", "--digit", "3", "--set", "randomisation.width_jitter=1.5"], "randomisation.width_jitter must be < 1"),
    (["fit", "--digit", "3", "--set", "fitness.alpah=0.3"], "unknown key 'fitness.alpah'"),
    (["fit", "--digit", "3", "--set", "alpha"], "--set takes KEY=VALUE"),
    (["fit", "--digit", "3", "--recipe", "nosuch"], "recipe 'nosuch' not found"),
    (["fit", "--digit", "3", "--quick", "--data-dir", "/nonexistent/data"], "does not exist"),
    (["fit", "--digit", "3", "--resume", "--out", "/nonexistent/runs"], "no checkpoint"),
    (["fit", "--digit", "3", "--set", "h0_source=sample"], "unknown key 'h0_source'"),
    (["fit", "--digit", "3", "--set", "init=styles"], "init must be one of uniform, labels"),
    (["export", "--digit", "3"], "--onnx"),
    (["export", "--onnx", "--digit", "3", "--runs", "/nonexistent/runs"], "no finished run for digit 3"),
])
def test_bad_arguments_give_one_line_errors(argv, needle, capsys):
    try:
        code = main(argv)
    except SystemExit as e:
        code = e.code
    err = capsys.readouterr().err.strip()
    assert code != 0
    assert err.startswith("error: ") and "\n" not in err, err
    assert needle in err, err
