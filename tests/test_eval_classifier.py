"""The shipped evaluation classifier: accuracy on the held-out evaluation set, ONNX parity, split hygiene."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest
import torch

from trainer.evaluate import classifier as C
from trainer.evaluate import splits

torch.set_num_threads(1)


def test_eval_set_is_disjoint_from_classifier_and_writer_training():
    ev = splits.all_eval_indices()
    assert len(ev) == 10 * splits.EVAL_PER_DIGIT
    assert not set(ev) & set(splits.classifier_train_indices())
    for d in range(10):
        assert not set(splits.eval_indices(d)) & set(splits.writer_train_indices(d))


def test_shipped_classifier_accuracy_on_eval_set():
    x, y = splits.images_at(splits.all_eval_indices())
    assert C.accuracy(C.load_classifier(), x, y) >= 0.97
    assert C.accuracy(C.load_classifier(C.PAPER200_WEIGHTS), x, y) >= 0.95


def test_onnx_export_matches_torch():
    x, _ = splits.images_at(splits.all_eval_indices()[:64])
    sess = ort.InferenceSession(str(C.MAIN_ONNX), providers=["CPUExecutionProvider"])
    got = sess.run(["logits"], {"image": x[:, None].astype(np.float32)})[0]
    want = C.run(C.load_classifier(), x, "logits")
    assert np.abs(got - want).max() < 1e-3
    assert (got.argmax(1) == want.argmax(1)).all()


def test_missing_weights_error_names_the_fix(tmp_path):
    with pytest.raises(C.WeightsMissingError, match="train_classifier"):
        C.load_classifier(tmp_path / "nope.pt")
