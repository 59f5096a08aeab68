"""The ONNX policy loader: metadata validation with clear errors, seeded sampling, one GRU step in onnxruntime."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from runtime import policy as P
from runtime.digits import K_PER_DIGIT

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402


def write_step_model(path: Path, digit: int, seed: int = 0, meta_over: dict | None = None) -> Path:
    """A real ONNX graph with the artifact's signature: mean = sigmoid(xW + hU + b), h_out = tanh(xA + hB)."""
    rng = np.random.default_rng(seed)
    inits = [numpy_helper.from_array(a.astype(np.float32), n) for n, a in (
        ("W", rng.normal(0, 0.05, (784, 3))), ("U", rng.normal(0, 0.3, (28, 3))), ("b", rng.normal(0, 0.5, (3,))),
        ("A", rng.normal(0, 0.05, (784, 28))), ("B", rng.normal(0, 0.3, (28, 28))))]
    nodes = [helper.make_node("MatMul", ["image", "W"], ["xw"]), helper.make_node("MatMul", ["h", "U"], ["hu"]),
             helper.make_node("Add", ["xw", "hu"], ["s0"]), helper.make_node("Add", ["s0", "b"], ["s1"]),
             helper.make_node("Sigmoid", ["s1"], ["mean"]),
             helper.make_node("MatMul", ["image", "A"], ["xa"]), helper.make_node("MatMul", ["h", "B"], ["hb"]),
             helper.make_node("Add", ["xa", "hb"], ["s2"]), helper.make_node("Tanh", ["s2"], ["h_out"])]
    g = helper.make_graph(nodes, "gru_step",
                          [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 784]),
                           helper.make_tensor_value_info("h", TensorProto.FLOAT, [1, 28])],
                          [helper.make_tensor_value_info("mean", TensorProto.FLOAT, [1, 3]),
                           helper.make_tensor_value_info("h_out", TensorProto.FLOAT, [1, 28])], inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    meta = {"format_version": "1", "digit": str(digit), "k": str(K_PER_DIGIT[digit]), "T": json.dumps([28, 28, 5]),
            "h0_mean": json.dumps([0.0] * 28), "h0_std": json.dumps([0.1] * 28),
            "point_std": json.dumps([0.02, 0.02, 0.05]),
            "pen": json.dumps({"contact_z": 4.0, "width_at_contact_px": 1.0, "width_at_zero_px": 3.2}),
            "fitness": "-0.5", "versions": json.dumps({"cal-robot": "test"})}
    meta.update(meta_over or {})
    for k, v in meta.items():
        if v is not None:
            helper.set_model_props(m, {**{p.key: p.value for p in m.metadata_props}, k: v})
    onnx.checker.check_model(m)
    onnx.save(m, str(path))
    return path


def test_loads_and_steps_and_samples_reproducibly(tmp_path: Path) -> None:
    write_step_model(tmp_path / "digit_3.onnx", 3)
    pol = P.load_policy(tmp_path, 3)
    assert pol.k == 7 and pol.digit == 3
    runs = []
    for _ in range(2):
        rng = np.random.default_rng(123)
        h = pol.initial_hidden(rng)
        img = np.zeros((28, 28), np.float32)
        pts = []
        for _ in range(pol.k):
            mean, h = pol.step(img, h)
            assert mean.shape == (3,) and ((mean >= 0) & (mean <= 1)).all()
            pts.append(pol.sample_point(mean, rng))
        runs.append(np.array(pts))
    assert np.array_equal(runs[0], runs[1])
    q = runs[0]
    assert (q[:, :2] >= 0).all() and (q[:, :2] <= 28).all() and (q[:, 2] >= 0).all() and (q[:, 2] <= 5).all()
    other = np.random.default_rng(124)
    assert not np.array_equal(pol.sample_point(mean, other), pol.sample_point(mean, np.random.default_rng(123)))


def test_missing_model_names_the_digit_and_file(tmp_path: Path) -> None:
    with pytest.raises(P.ModelError, match=r"no model for digit 4: .*digit_4.onnx"):
        P.load_policy(tmp_path, 4)


@pytest.mark.parametrize("over, msg", [
    ({"format_version": "4"}, "format_version '4'"),
    ({"format_version": "2"}, "no 'curve'"),
    ({"k": "1"}, "k must be 2..32 trajectory points, got 1"),
    ({"k": "x"}, "must be integers"),
    ({"digit": "5"}, "file is for digit 3 but the model says digit 5"),
    ({"h0_mean": json.dumps([0.0] * 5)}, "'h0_mean' must be 28"),
    ({"point_std": None}, "no 'point_std'"),
])
def test_bad_metadata_is_refused_with_file_and_field(tmp_path: Path, over, msg) -> None:
    write_step_model(tmp_path / "digit_3.onnx", 3, meta_over=over)
    with pytest.raises(P.ModelError, match=msg) as ei:
        P.load_policy(tmp_path, 3)
    assert "digit_3.onnx" in str(ei.value)


def test_corrupt_file_is_a_model_error(tmp_path: Path) -> None:
    (tmp_path / "digit_1.onnx").write_bytes(b"not an onnx file")
    with pytest.raises(P.ModelError, match="cannot load"):
        P.load_policy(tmp_path, 1)


def test_a_model_with_an_h0_bank_is_refused_not_run_with_the_wrong_h0(tmp_path: Path) -> None:
    """h0_source=sample (removed) exported per-image h0 posteriors; drawing h0 from h0_mean/h0_std instead
    would write something the model was not trained for."""
    bank = {"mean": [[0.0] * 28], "std": [[1.0] * 28]}
    write_step_model(tmp_path / "digit_3.onnx", 3, meta_over={"h0_bank": json.dumps(bank)})
    with pytest.raises(P.ModelError, match="h0 bank .* ablations-2026-12"):
        P.load_policy(tmp_path, 3)


CURVE_META = json.dumps({"kind": "catmull-rom", "samples": 4, "alpha": 0.5})
STYLE_META = json.dumps({"params": ["log_height", "slant", "log_width"], "images": 200, "scale": 1.0,
                         "cov": [[0.01, 0.0, 0.0], [0.0, 0.04, 0.0], [0.0, 0.0, 0.02]], "clip_sigma": 2.5,
                         "pivot": [14.0, 14.0]})


def test_format_2_carries_curve_and_style_and_format_1_still_loads(tmp_path: Path) -> None:
    write_step_model(tmp_path / "digit_3.onnx", 3, meta_over={"format_version": "2", "curve": CURVE_META,
                                                              "style": STYLE_META})
    info = P.load_policy(tmp_path, 3).info
    assert info.curve.kind == "catmull-rom" and info.curve.samples == 4 and info.curve.lag == 1
    assert info.style is not None and info.style.cov[1][1] == pytest.approx(0.04)
    old = tmp_path / "old"
    old.mkdir()
    write_step_model(old / "digit_3.onnx", 3)  # format 1: no curve, no style
    info1 = P.load_policy(old, 3).info
    assert info1.curve.kind == "polyline" and info1.curve.lag == 0 and info1.style is None


def test_an_old_runtime_refuses_the_new_contract_clearly(tmp_path: Path, monkeypatch) -> None:
    write_step_model(tmp_path / "digit_3.onnx", 3, meta_over={"format_version": "2", "curve": CURVE_META})
    monkeypatch.setattr(P, "FORMAT_VERSIONS", ("1",))  # what a format-1 runtime lists
    with pytest.raises(P.ModelError, match=r"format_version '2', this runtime reads '1'; re-export the model or "
                                           r"update cal-runtime"):
        P.load_policy(tmp_path, 3)


def write_shaped_model(path: Path, image: int, hidden: int, out: int) -> Path:
    """A valid ONNX graph with the artifact's names but other widths (issue: a wrong-shape export)."""
    inits = [numpy_helper.from_array(np.zeros((image, out), np.float32), "W"),
             numpy_helper.from_array(np.zeros((hidden, hidden), np.float32), "B")]
    nodes = [helper.make_node("MatMul", ["image", "W"], ["mean"]), helper.make_node("MatMul", ["h", "B"], ["h_out"])]
    g = helper.make_graph(nodes, "wrong",
                          [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, image]),
                           helper.make_tensor_value_info("h", TensorProto.FLOAT, [1, hidden])],
                          [helper.make_tensor_value_info("mean", TensorProto.FLOAT, [1, out]),
                           helper.make_tensor_value_info("h_out", TensorProto.FLOAT, [1, hidden])], inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    good = onnx.load(str(write_step_model(path, 3)))
    helper.set_model_props(m, {p.key: p.value for p in good.metadata_props})
    onnx.save(m, str(path))
    return path


def test_wrong_shape_model_is_refused_at_load(tmp_path: Path) -> None:
    """Reliability item 8: image[1,100], h[1,10], mean[1,2] is caught when loading, not mid-digit."""
    write_shaped_model(tmp_path / "digit_3.onnx", 100, 10, 2)
    with pytest.raises(P.ModelError, match=r"digit_3.onnx: input 'image' has shape \[1, 100\], expected \[1, 784\]"):
        P.load_policy(tmp_path, 3)


@pytest.mark.parametrize("over, msg", [
    ({"curve": json.dumps({"kind": "bezier", "samples": 4, "alpha": 0.5})}, "curve must be one of"),
    ({"curve": json.dumps({"kind": "catmull-rom", "samples": 4, "alpha": 1.0})}, "alpha"),
    ({"style": json.dumps({"params": ["slant"], "cov": [[1.0]]})}, "style metadata must name params"),
])
def test_bad_format_2_metadata_names_the_field(tmp_path: Path, over, msg) -> None:
    write_step_model(tmp_path / "digit_3.onnx", 3, meta_over={"format_version": "2", "curve": CURVE_META, **over})
    with pytest.raises(P.ModelError, match=msg):
        P.load_policy(tmp_path, 3)


@pytest.mark.parametrize("over, msg", [
    ({"T": "null"}, "'T' must be a list of 3 numbers"), ({"T": '"28"'}, "'T' must be a list of 3 numbers"),
    ({"T": '{"x": 28}'}, "'T' must be a list of 3 numbers"), ({"fitness": "good"}, "'fitness' must be a number"),
    ({"fitness": "nan"}, "'fitness' must be a number"), ({"pen": "[1, 2]"}, "'pen' must be a JSON object"),
    ({"versions": "3"}, "'versions' must be a JSON object"),
])
def test_malformed_metadata_values_are_model_errors(tmp_path: Path, over, msg) -> None:
    write_step_model(tmp_path / "digit_3.onnx", 3, meta_over=over)
    with pytest.raises(P.ModelError, match=msg):
        P.load_policy(tmp_path, 3)
