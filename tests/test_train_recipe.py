"""Training recipes (trainer/recipe.py): the shipped recipe is what the shipped models were trained with,
the paper recipe is the defaults, layering order, and one-line errors that name the key."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import onnx
import pytest

from trainer.fit import TrainConfig
from trainer.recipe import RecipeError, differences, load_recipe, recipe_names

REPO = Path(__file__).resolve().parents[1]
# What export adds to the training config in the model's train_config metadata (trainer/export.py).
EXPORT_EXTRAS = {"chosen", "fitness_best_ever_train", "generations_done", "elapsed_s", "kernels", "fitness_is"}
# Options that came or went while the shipped models were trained, at their "off" value: a model trained
# before an option existed does not record it, one trained while it existed records it off.
OFF = {"h0_source": "digit", "init_affine": 0.0, "init_closed_loop": 0, "fitness.diversity": 0.0,
       "fitness.draw_combine": "mean", "fitness.shape_blur_px": 0.0, "fitness.seq_metric": "cosine",
       "fitness.seq_sigma_px": 4.0, "curve": "polyline", "curve_samples": 4, "style_scale": 0.0,
       "mixture": False, "cluster": -1, "styles": 0}


def without_off(cfg: dict) -> dict:
    out = {k: (without_off({f"{k}.{n}": x for n, x in v.items()}) if isinstance(v, dict) else v)
           for k, v in cfg.items() if not (k in OFF and v == OFF[k])}
    return {k.rpartition(".")[2]: v for k, v in out.items()}


def shipped_config(digit: int) -> dict:
    model = onnx.load(str(REPO / "runtime" / "models" / f"digit_{digit}.onnx"), load_external_data=False)
    meta = {p.key: p.value for p in model.metadata_props}
    return {k: v for k, v in json.loads(meta["train_config"]).items() if k not in EXPORT_EXTRAS}


@pytest.mark.parametrize("digit", range(10))
def test_shipped_recipe_is_the_config_each_shipped_model_was_trained_with(digit):
    # `make models` sweeps each digit with one thread and no progress bar (trainer/sweeps/shipped.toml)
    cfg = load_recipe("shipped", digit, ["threads=1", "progress=false"])
    assert without_off(cfg.as_dict()) == without_off(shipped_config(digit))


def test_paper_recipe_is_the_trainer_defaults():
    assert "paper" in recipe_names() and "shipped" in recipe_names()
    for d in range(10):
        assert load_recipe("paper", d) == TrainConfig(digit=d)
        assert differences(load_recipe("paper", d)) == {}


def test_layers_apply_in_order_common_then_digit_then_sets(tmp_path):
    r = tmp_path / "mine.toml"
    r.write_text('draws = 4\ninit = "labels"\n[fitness]\nalpha = 0.3\n[vae]\nepochs = 7\n'
                 '[digit.2]\ndraws = 6\nfitness.alpha = 0.5\n')
    c = load_recipe(r, 2)
    assert (c.draws, c.init, c.fitness.alpha, c.vae.epochs) == (6, "labels", 0.5, 7)
    c = load_recipe(r, 3, ["draws=9", "fitness.alpha=1", "progress=no", "init=uniform"])
    assert (c.draws, c.fitness.alpha, c.progress, c.init, c.vae.epochs) == (9, 1.0, False, "uniform", 7)
    assert differences(c) == {"draws": 9, "fitness.alpha": 1.0, "vae.epochs": 7}
    assert load_recipe(r, 3) == replace(TrainConfig(digit=3), draws=4, init="labels",
                                        fitness=replace(TrainConfig(digit=3).fitness, alpha=0.3),
                                        vae=replace(TrainConfig(digit=3).vae, epochs=7))


@pytest.mark.parametrize("text, sets, needle", [
    ("partcles = 3\n", [], "recipe bad.toml: unknown key 'partcles'"),
    ("[fitness]\nalpah = 0.3\n", [], "unknown key 'fitness.alpah'"),
    ("[digit.4]\nfitness.bogus = 1\n", [], "recipe bad.toml [digit.4]: unknown key 'fitness.bogus'"),
    ("draws = 2.5\n", [], "draws must be int, got 2.5"),
    ("draws = true\n", [], "draws must be int, got True"),
    ("init = 3\n", [], "init must be str, got 3"),
    ("[fitness]\nlam = 2.0\n", [], "recipe bad.toml, digit 4: fitness.lam must be in [0, 1]"),
    ("particles = 1\n", [], "particles must be >= 2"),
    ("digit = 3\n", [], "digit is not a recipe key"),
    ("[digit.12]\ndraws = 2\n", [], "[digit.0] .. [digit.9] only"),
    ("[cso]\nphi = 1\n", [], "cso is a table, but only fitness, vae, randomisation"),
    ("fitness = 1\n", [], "fitness is a table"),
    ("draws = \n", [], "recipe bad.toml: not valid TOML"),
    ("", ["vae.epochs=lots"], "--set: vae.epochs must be int, got 'lots'"),
    ("", ["fitness.alpha=inf"], "fitness.alpha must be a finite number"),
    ("", ["cso.phi=1"], "--set: unknown key 'cso.phi'"),
    ("", ["progress=maybe"], "progress must be bool"),
    ("", ["=3"], "--set takes KEY=VALUE"),
])
def test_bad_recipes_and_sets_give_one_line_errors_naming_the_key(tmp_path, text, sets, needle):
    (tmp_path / "bad.toml").write_text(text)
    with pytest.raises(RecipeError) as e:
        load_recipe(tmp_path / "bad.toml", 4, sets)
    msg = str(e.value)
    assert needle in msg and "\n" not in msg, msg


def test_unknown_recipe_name_lists_the_known_ones():
    with pytest.raises(RecipeError, match="use one of paper, shipped"):
        load_recipe("shiped", 3)
    with pytest.raises(RecipeError, match="digit must be 0..9"):
        load_recipe("paper", 10)


def test_make_models_ships_nothing_from_a_sweep_that_has_not_run(tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text(f'storage = "{tmp_path / "store"}"\nrecipes = ["shipped"]\ndigits = [3]\nseeds = [0]\n')
    p = subprocess.run([sys.executable, "-m", "tools.make_models", "--spec", str(spec), "--models",
                        str(tmp_path / "models")], cwd=REPO, capture_output=True, text=True, timeout=120)
    err = p.stderr.strip()
    assert p.returncode == 2 and err.startswith("error: ") and "\n" not in err, err
    assert "has not finished" in err and "cal-train sweep" in err and not (tmp_path / "models").exists()
