"""Sweeps that make the shipped models and the report's ablation tables: named variants of a spec, a sweep's
rows written into the ablation index and rendered by cal-eval, `make models`' ship step, the committed specs."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import onnx
import pytest

from trainer.cli import main
from trainer.evaluate.cli import main as eval_main
from trainer.sweep import SweepError, load_spec

REPO = Path(__file__).resolve().parents[1]
TINY = {"particles": 8, "generations": 3, "draws": 2, "validation_draws": 4, "checkpoint_every": 5, "n_train": 30,
        "vae.epochs": 2}


def tiny_spec(path: Path, storage: Path, body: str) -> Path:
    lines = [f'storage = "{storage}"', 'recipes = ["paper"]', "seeds = [0]", body, "[set]"]
    lines += [f'"{k}" = {json.dumps(v)}' for k, v in TINY.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


VARIANTS = '''digits = [1, 7]
title = "Ablation: a tiny test of the sweep index"
note = "Two variants of two digits."
[variants.base]
label = "paper (base)"
[variants.eq20]
label = "Eq. 20"
digits = [7]
"fitness.name" = "eq20"
"7:phi" = 0.3
'''


def test_named_variants_expand_with_their_digits_labels_and_per_digit_keys(tmp_path):
    spec = load_spec(tiny_spec(tmp_path / "s.toml", tmp_path / "store", VARIANTS))
    assert [t.name for t in spec.tasks] == ["paper/base/seed_0/digit_1", "paper/base/seed_0/digit_7",
                                            "paper/eq20/seed_0/digit_7"]
    base7, eq7 = spec.tasks[1], spec.tasks[2]
    assert (base7.cfg.fitness.name, eq7.cfg.fitness.name, base7.cfg.phi, eq7.cfg.phi) == ("eq14", "eq20",
                                                                                           spec.tasks[0].cfg.phi, 0.3)
    assert [t.label for t in spec.tasks] == ["paper (base)", "paper (base)", "Eq. 20"]
    assert spec.title.startswith("Ablation: a tiny") and spec.note == "Two variants of two digits."


@pytest.mark.parametrize("body, needle", [
    ("digits = [1]\n[variants.a]\ndigits = [4]", "not in the spec's digits"),
    ("digits = [1]\n[variants.a]\n\"12:phi\" = 0.3", "D:key with D in 0..9"),
    ("digits = [1]\n[variants.a]\nlabel = 3", "label must be a string"),
    ("digits = [1]\nvariants = 3", "must hold tables"),
    ("digits = [1]\ntitle = 3", "'title' must be a string"),
    ("digits = [1]\n[variants.a]\n\"fitness.alpah\" = 0.3", "alpah"),
])
def test_bad_variants_fail_in_one_line(tmp_path, capsys, body, needle):
    spec = tiny_spec(tmp_path / "s.toml", tmp_path / "store", body)
    assert main(["sweep", str(spec), "--local"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and needle in err, err
    assert not (tmp_path / "store").exists()


def test_a_tiny_sweep_writes_index_rows_that_cal_eval_renders(tmp_path, capsys):
    spec = tiny_spec(tmp_path / "abl_tiny.toml", tmp_path / "store", VARIANTS)
    index = tmp_path / "report" / "ablations.json"
    index.parent.mkdir()
    assert main(["sweep", str(spec), "--index", str(index), "--local"]) == 2  # --index needs --eval
    assert "--index needs --eval" in capsys.readouterr().err and not index.exists()
    assert main(["sweep", str(spec), "--local", "--workers", "2", "--eval", "--eval-samples", "6",
                 "--index", str(index), "--no-progress"]) == 0
    doc = json.loads(index.read_text())
    (sec,) = doc["sections"]
    assert sec["title"] == "Ablation: a tiny test of the sweep index"
    assert [name for name, _ in sec["variants"]] == ["paper (base)", "Eq. 20"]
    base = doc["variants"][sec["variants"][0][1]]["results"]
    assert sorted(base["digits"]) == ["1", "7"] and base["digits"]["7"]["samples"] == 6
    assert base["gan_train"]["accuracy"] is not None and sorted(base["baseline"]) == ["1", "7"]
    eq20 = doc["variants"][sec["variants"][1][1]]["results"]
    assert list(eq20["digits"]) == ["7"] and eq20["gan_train"]["accuracy"] is None  # one digit: no GAN-train
    # cal-eval renders the index beside an existing report
    out = tmp_path / "report"
    shutil.copy(REPO / "report" / "results.json", out / "results.json")
    assert eval_main(["--models", str(REPO / "runtime" / "models"), "--out", str(out), "--render-only",
                      "--ablations", str(index)]) == 0
    text = (out / "README.md").read_text()
    assert "## Ablation: a tiny test of the sweep index" in text and "Two variants of two digits." in text
    rec7 = base["digits"]["7"]["recognisability"]
    row = next(line for line in text.splitlines() if line.startswith("| paper (base) | 1,7 | 3 |"))
    assert f"{100 * (base['digits']['1']['recognisability'] + rec7) / 2:.1f}" in row
    assert f"`cal-train sweep {spec} --eval --eval-samples 6 --index {index}`" in text
    # a re-run with a changed note rewrites the section in place, nothing is retrained
    spec.write_text(spec.read_text().replace("Two variants of two digits.", "Changed."))
    assert main(["sweep", str(spec), "--local", "--eval", "--eval-samples", "6", "--index", str(index)]) == 0
    doc2 = json.loads(index.read_text())
    assert [s["note"] for s in doc2["sections"]] == ["Changed."] and doc2["variants"] == doc["variants"]


def test_ship_step_refuses_an_unfinished_sweep_then_exports_a_finished_one(tmp_path):
    spec = tiny_spec(tmp_path / "ship.toml", tmp_path / "store", "digits = [1, 4]")
    models = tmp_path / "models"
    cmd = [sys.executable, "-m", "tools.make_models", "--spec", str(spec), "--models", str(models)]
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    err = p.stderr.strip()
    assert p.returncode == 2 and err.startswith("error: ") and "\n" not in err and "has not finished" in err, err
    assert not models.exists()
    assert main(["sweep", str(spec), "--local", "--no-progress"]) == 0
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    rec = json.loads((models / "training.json").read_text())
    assert sorted(rec["digits"]) == ["1", "4"] and rec["digits"]["4"]["generations"] == 3
    assert rec["digits"]["1"]["sweep"] == str(spec) and "NOT the paper scale" in rec["note"]
    for d in (1, 4):
        meta = {m.key: m.value for m in onnx.load(str(models / f"digit_{d}.onnx")).metadata_props}
        assert json.loads(meta["train_config"])["particles"] == 8
        assert (models / "history" / f"digit_{d}.history.json").is_file()
    two_seeds = tiny_spec(tmp_path / "two.toml", tmp_path / "store2", "digits = [1]").read_text()
    (tmp_path / "two.toml").write_text(two_seeds.replace("seeds = [0]", "seeds = [0, 1]"))
    p = subprocess.run([*cmd[:4], str(tmp_path / "two.toml"), *cmd[5:]], cwd=REPO, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 2 and "one task per digit" in p.stderr


def test_committed_ablation_specs_load_and_name_index_sections(tmp_path):
    index = json.loads((REPO / "report" / "ablations.json").read_text())
    titles = {s["title"]: s for s in index["sections"]}
    specs = sorted((REPO / "trainer" / "sweeps" / "ablations").glob("*.toml"))
    assert specs
    for p in specs:
        spec = load_spec(p, storage=str(tmp_path / p.stem))
        assert spec.title in titles, f"{p.name}: its title names no section of report/ablations.json"
        assert titles[spec.title].get("sweep") == str(p.relative_to(REPO))
    # every section either comes from a committed spec or says why it cannot (code deleted: the tag)
    for s in index["sections"]:
        assert s.get("sweep") or "ablations-2026-12" in s.get("note", "") or "issue15-levers" in s.get("note", ""), \
            s["title"]
    with pytest.raises(SweepError, match="unknown key"):
        bad = tmp_path / "bad.toml"
        bad.write_text(specs[0].read_text() + '\n[variants.zz]\n"fitness.nope" = 1\n')
        load_spec(bad, storage=str(tmp_path / "x"))
