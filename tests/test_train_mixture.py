"""Several writers per digit (issue 15, lever 3): the writing styles of the pen-digits writers, a mixture fit (one
GRU per style), its format-3 model (one graph, a style per sample by its share), refused by an old runtime."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from runtime import policy as P
from trainer.data.cluster import dtw_matrix
from trainer.data.styles import silhouette, style_inputs, styles
from trainer.fit import FitError, TrainConfig, fit
from trainer.recipe import load_recipe

TINY = ["particles=8", "generations=2", "draws=2", "validation_draws=4", "checkpoint_every=1", "n_train=60",
        "vae.epochs=1", "progress=false"]


def test_silhouette_of_two_separated_groups_and_of_noise():
    pts = np.r_[np.zeros(10), np.full(10, 10.0)] + np.linspace(0, 1, 20)
    dist = np.abs(pts[:, None] - pts[None])
    assert silhouette(dist, np.r_[np.zeros(10, int), np.ones(10, int)]) > 0.85
    assert silhouette(dist, np.arange(20) % 2) < 0.05  # a split that ignores the groups
    seqs = np.random.default_rng(0).normal(size=(12, 6, 2))
    assert silhouette(dtw_matrix(seqs), np.arange(12) % 2) < 0.25


def test_styles_of_4_are_the_two_stroke_and_the_one_stroke_writers():
    from trainer.data.labels import _real_strokes
    from trainer.data.pendigits import load_pendigits

    st = styles(4)
    assert st.k == 2 and abs(sum(st.shares) - 1) < 1e-3 and st.shares[0] >= st.shares[1] >= 0.12
    assert st.silhouettes[2] >= 0.25
    by_index = {s.index: s for s in load_pendigits("tra") if s.label == 4}
    strokes = [np.mean([len(_real_strokes(by_index[i])) for i in m]) for m in st.members]
    assert strokes[0] > 1.9 and strokes[1] < 1.1  # the larger style lifts the pen, the other does not
    assert styles(7).k == 1 and styles(7, force_k=3).k == 3  # the rule finds no styles of 7; k can be forced
    mine, labels, train = style_inputs(4, 1, 5, 200, 0, 0)
    assert labels.shape == (5, 5, 3) and len(mine) >= 24 and train.shape == (200, 28, 28)
    assert not (labels[:, 1:, 2] >= 4).any()  # the one-stroke style's labels never lift the pen after the start
    with pytest.raises(ValueError, match="2 writing style"):
        style_inputs(4, 2, 5, 200, 0, 0)


def test_mixture_and_cluster_settings_are_checked():
    with pytest.raises(FitError, match="cluster must be -1"):
        TrainConfig(digit=4, mixture=True, cluster=0)
    with pytest.raises(FitError, match="styles must be 0"):
        TrainConfig(digit=4, styles=9)


@pytest.fixture(scope="module")
def mixture_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("mix")
    cfg = load_recipe("shipped", 4, [*TINY, "mixture=true"])
    summary = fit(cfg, out, plots=False)
    return cfg, out, summary


def test_mixture_fit_trains_one_gru_per_style_and_resumes_without_retraining(mixture_run):
    from trainer.mixture import MIXTURE, style_dir

    cfg, out, summary = mixture_run
    rec = json.loads((out / "digit_4" / MIXTURE).read_text())
    assert rec["styles"] == 2 and [c["cluster"] for c in rec["components"]] == [0, 1]
    assert summary["fitness_validation"] == pytest.approx(
        sum(c["share"] * c["fitness_validation"] for c in rec["components"]) / sum(rec["shares"]))
    stats = [json.loads((style_dir(out, 4, c) / "digit_4" / "history.json").read_text()) for c in (0, 1)]
    assert all(h["summary"]["generations_done"] == 2 for h in stats)
    with pytest.raises(FitError, match="already holds a mixture run"):
        fit(cfg, out, plots=False)
    stamp = (style_dir(out, 4, 0) / "digit_4" / "result.pt").stat().st_mtime_ns
    again = fit(cfg, out, resume=True, plots=False)
    assert again["fitness_validation"] == summary["fitness_validation"]
    assert (style_dir(out, 4, 0) / "digit_4" / "result.pt").stat().st_mtime_ns == stamp


def test_format_3_model_draws_a_style_by_its_share_and_steps_as_that_styles_gru(mixture_run, tmp_path):
    from trainer.export import export_digit
    from trainer.mixture import style_dir

    _, out, _ = mixture_run
    pol = P.Policy(export_digit(out, 4, tmp_path / "mix"), expect_digit=4)
    assert pol.info.raw["format_version"] == "3" and len(pol.info.mixture) == 2
    rng = np.random.default_rng(1)
    drawn = [pol.style_of(pol.initial_hidden(rng)) for _ in range(4000)]
    share0 = pol.info.mixture[0]
    assert abs(np.mean(np.array(drawn) == 0) - share0) < 4 * np.sqrt(share0 * (1 - share0) / 4000)
    img = np.random.default_rng(2).random((28, 28)).astype(np.float32)
    for c in (0, 1):  # each style's slice of the graph is the style's own GRU (its format-2 export)
        alone = P.Policy(export_digit(style_dir(out, 4, c), 4, tmp_path / f"c{c}"), expect_digit=4)
        assert alone.info.raw["format_version"] == "2" and alone.info.mixture is None
        h = np.random.default_rng(3).standard_normal((1, 28)).astype(np.float32)
        m_mix, (c_out, h_mix) = pol.step(img, (np.array([c], np.int64), h))
        m_one, h_one = alone.step(img, h)
        assert int(c_out[0]) == c and np.abs(m_mix - m_one).max() < 1e-5 and np.abs(h_mix - h_one).max() < 1e-5
        np.testing.assert_array_equal(pol.info.point_std, alone.info.point_std)  # one noise model for both
    from trainer.evaluate.sampling import write_sim

    w = write_sim(pol, 12, seed=0)
    assert w.images.shape == (12, 28, 28) and np.isfinite(w.traj).all()


def test_an_old_runtime_refuses_format_3_clearly_and_a_broken_mixture_is_refused(mixture_run, tmp_path, monkeypatch):
    import onnx

    from trainer.export import export_digit

    _, out, _ = mixture_run
    path = export_digit(out, 4, tmp_path)
    monkeypatch.setattr(P, "FORMAT_VERSIONS", ("1", "2"))  # what a runtime before the mixture lists
    with pytest.raises(P.ModelError, match=r"format_version '3', this runtime reads '1' and '2'.*update cal-runtime"):
        P.Policy(path, expect_digit=4)
    monkeypatch.undo()
    model = onnx.load(str(path))
    for entry in model.metadata_props:
        if entry.key == "mixture":
            entry.value = json.dumps([{"share": 0.0}])
    bad = tmp_path / "bad" / "digit_4.onnx"
    bad.parent.mkdir()
    onnx.save(model, str(bad))
    with pytest.raises(P.ModelError, match="'mixture' must list each writing style with a share > 0"):
        P.Policy(bad, expect_digit=4)


def test_a_one_gru_model_with_a_component_input_is_refused(tmp_path):
    """The contract both ways: format 1/2 graphs take image, h; format 3 also component."""
    import onnx

    shipped = Path(P.DEFAULT_MODELS_DIR) / "digit_4.onnx"
    model = onnx.load(str(shipped))
    for entry in model.metadata_props:
        if entry.key == "format_version":
            entry.value = "3"
    entry = model.metadata_props.add()
    entry.key, entry.value = "mixture", json.dumps([{"share": 1.0}])
    onnx.save(model, str(tmp_path / "digit_4.onnx"))
    with pytest.raises(P.ModelError, match="expected inputs component,h,image"):
        P.Policy(tmp_path / "digit_4.onnx", expect_digit=4)
