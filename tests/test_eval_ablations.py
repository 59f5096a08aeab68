"""Option/ablation sections of the report: tables from cal-eval results, and the diversity trade-off figure."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import pytest

from trainer.evaluate.ablations import from_index


def fake_result(recog: float, variance: float) -> dict:
    d = {"recognisability": recog, "gan_test": recog, "order": {"human_direction": 1.0, "stroke_agreement": 1.0},
         "quality": {"fid": 300.0, "ssim": {"pairwise": 0.4}, "mae": {"pairwise": 0.12}},
         "diversity": {"variance": variance, "entropy": 0.2}}
    real = {"diversity": {"variance": 0.055}}  # what cal-eval stores for the real training images
    return {"digits": {"3": d, "8": {**d, "recognisability": recog - 0.1}}, "gan_train": {"accuracy": 0.6},
            "baseline": {"3": real, "8": real},
            "training": {"digits": {"3": {"ok": True, "generations": 300}, "8": {"ok": True, "generations": 300}}}}


def test_section_with_tradeoff_writes_the_figure_and_the_tables(tmp_path: Path) -> None:
    (tmp_path / "report").mkdir()
    index = tmp_path / "report" / "ablations.json"
    variants = {name: {"committed_in": "abc1234", "reproduce_at": "some-tag", "digits": ["3", "8"], "sets": [],
                       "train": f"python -m tools.make_models --digits 3 8 --runs runs/{name}",
                       "evaluate": f"cal-eval --models runs/{name}/models", "results": fake_result(rec, var)}
                for name, (rec, var) in {"a": (0.95, 0.02), "b": (0.80, 0.04)}.items()}
    sections = [{"title": "Diversity levers", "note": "why", "tradeoff": "tradeoff.png",
                 "variants": [["baseline", "a"], ["noisier", "b"]]}]
    index.write_text(json.dumps({"sections": sections, "variants": variants}))
    abl = index
    text = from_index(abl)
    img = cv2.imread(str(tmp_path / "report" / "tradeoff.png"))
    assert img is not None and img.shape[0] > 100 and img.shape[1] > 100
    assert "![tradeoff](tradeoff.png)" in text and "## Diversity levers" in text and "why" in text
    lines = text.splitlines()
    base = next(ln for ln in lines if ln.startswith("| baseline |"))  # the first table: means over the digits
    noisy = next(ln for ln in lines if ln.startswith("| noisier |"))
    assert "| 90.0% |" in base and "| 0.020 |" in base  # mean of 95% and 85%
    assert "| 75.0% |" in noisy and "| 0.040 |" in noisy
    assert "| noisier | abc1234 (tag some-tag) | `python -m tools.make_models --digits 3 8 --runs runs/b` |" in text


def test_an_index_naming_a_variant_it_does_not_list_is_refused(tmp_path: Path) -> None:
    index = tmp_path / "ablations.json"
    index.write_text(json.dumps({"sections": [{"title": "T", "variants": [["x", "missing"]]}], "variants": {}}))
    with pytest.raises(ValueError, match="names variant 'missing'"):
        from_index(index)


def test_the_committed_index_names_every_variant_it_uses() -> None:
    from trainer.evaluate.ablations import load_index

    index = Path(__file__).resolve().parents[1] / "report" / "ablations.json"
    doc = load_index(index)
    # a hand-run row names its cal-eval command; a sweep's row (trainer/sweep/index.py) its spec, which evaluates
    assert len(doc["variants"]) >= 60 and all(v["evaluate"].startswith("cal-eval ") or
                                              (v.get("sweep") and v["train"].startswith("cal-train sweep "))
                                              for v in doc["variants"].values())
