"""cal-train sweep without a cluster: bad specs fail in one line before any task starts; --local runs,
matches the fits run alone, skips finished tasks on a re-run; --eval adds cal-eval's headline numbers."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from trainer.cli import main
from trainer.fit import fit
from trainer.recipe import load_recipe
from trainer.sweep import SweepError, load_spec
from trainer.sweep.backends import LocalBackend
from trainer.sweep.run import run_sweep, table

# a quick-scale fit (seconds): the recipe's settings with a tiny swarm, few generations, a short VAE
SWEEPS = Path(__file__).resolve().parents[1] / "trainer" / "sweeps"
TINY = {"particles": 16, "generations": 12, "draws": 2, "validation_draws": 8, "checkpoint_every": 5, "n_train": 30,
        "vae.epochs": 3}


def write_spec(path: Path, storage: Path | None, digits=(1, 2), seeds=(0,), extra: str = "", sets=TINY) -> Path:
    lines = [f'storage = "{storage}"'] if storage is not None else []
    lines += ['recipes = ["paper"]', f"digits = {list(digits)}", f"seeds = {list(seeds)}", extra, "[set]"]
    lines += [f'"{k}" = {json.dumps(v)}' for k, v in sets.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def alone(task, out: Path, sets: dict = TINY) -> dict:
    """The task's fit run on its own, in this process, from the recipe loader (not from the sweep's config)."""
    cfg = load_recipe("paper", task.digit, [f"{k}={v}" for k, v in sets.items()] + [f"seed={task.seed}"])
    fit(replace(cfg, progress=False), out, plots=False)
    return torch.load(out / f"digit_{task.digit}" / "result.pt", weights_only=False)


def assert_same_run(run_dir: Path, result: dict, history_dir: Path) -> None:
    got = torch.load(run_dir / "result.pt", weights_only=False)
    assert torch.equal(got["particle"], result["particle"])
    assert got["fitness_validation"] == result["fitness_validation"]
    a = json.loads((run_dir / "history.json").read_text())
    b = json.loads((history_dir / "history.json").read_text())
    assert a["best"] == b["best"] and a["mean"] == b["mean"]


@pytest.mark.parametrize("extra, sets, expect", [
    ("", {**TINY, "fitness.alpah": 0.3}, "alpah"),                      # unknown recipe key
    ("", {**TINY, "particels": 20}, "particels"),
    ("[grid]\n\"fitness.alpah\" = [0.2, 0.4]", TINY, "alpah"),          # ... in the grid
    ("digts = [1]", TINY, "digts"),                                      # unknown spec key
])
def test_unknown_key_fails_in_one_line_before_any_task(tmp_path, capsys, extra, sets, expect):
    storage = tmp_path / "store"
    spec = write_spec(tmp_path / "s.toml", storage, extra=extra, sets=sets)
    code = main(["sweep", str(spec)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.startswith("error: ") and "\n" not in err and expect in err, err
    assert not storage.exists() or not any(storage.iterdir())  # nothing ran, nothing was written


@pytest.mark.parametrize("digits, expect", [((1, 11), "11"), ((-1,), "-1"), ((), "non-empty")])
def test_bad_digit_fails_in_one_line(tmp_path, capsys, digits, expect):
    spec = write_spec(tmp_path / "s.toml", tmp_path / "store", digits=digits)
    assert main(["sweep", str(spec)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "digits" in err and expect in err, err
    assert not (tmp_path / "store").exists()


def test_missing_checkpoint_storage_fails_in_one_line(tmp_path, capsys):
    spec = write_spec(tmp_path / "s.toml", None)
    assert main(["sweep", str(spec)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "no checkpoint storage" in err and "storage =" in err
    for where in (tmp_path / "no" / "such" / "mount", "s3://bucket/runs"):  # an unmounted share; no object stores
        with pytest.raises(SweepError, match="does not exist|not supported"):
            load_spec(spec, storage=str(where))
    assert not (tmp_path / "no").exists()


def test_spec_expands_recipes_digits_seeds_and_grid(tmp_path):
    spec = load_spec(write_spec(tmp_path / "s.toml", f"file://{tmp_path}/store", digits=(3, 4), seeds=(0, 5),
                                extra='[grid]\n"fitness.alpha" = [0.2, 0.6]\nphi = [0.25, 0.3]'))
    assert len(spec.tasks) == 2 * 2 * 2 * 2 and spec.storage == tmp_path / "store"
    t = next(t for t in spec.tasks if t.name == "paper/fitness.alpha=0.6_phi=0.3/seed_5/digit_4")
    assert (t.cfg.digit, t.cfg.seed, t.cfg.phi, t.cfg.fitness.alpha, t.cfg.particles) == (4, 5, 0.3, 0.6, 16)
    assert t.run_dir == tmp_path / "store" / t.name and not t.cfg.progress


def test_local_pool_matches_the_fits_alone_and_a_rerun_skips_them(tmp_path, capsys):
    spec = load_spec(write_spec(tmp_path / "s.toml", tmp_path / "store", digits=(1, 2)))
    res = run_sweep(spec, lambda: LocalBackend(2))
    assert [r["status"] for r in res["tasks"]] == ["done", "done"] and res["ran"] == 2
    for t in spec.tasks:
        assert_same_run(t.run_dir, alone(t, tmp_path / "alone" / t.name), tmp_path / "alone" / t.name /
                        f"digit_{t.digit}")
    stamp = {t.name: (t.run_dir / "result.pt").stat().st_mtime_ns for t in spec.tasks}
    again = run_sweep(load_spec(spec.path), lambda: pytest.fail("a re-run of a finished sweep made a backend"))
    assert [r["status"] for r in again["tasks"]] == ["skipped", "skipped"] and again["ran"] == 0
    assert [r["fitness"] for r in again["tasks"]] == [r["fitness"] for r in res["tasks"]]
    assert stamp == {t.name: (t.run_dir / "result.pt").stat().st_mtime_ns for t in spec.tasks}
    text = table(again)
    assert "paper/seed_0/digit_1" in text and "skipped" in text and f"{res['tasks'][0]['fitness']:.4f}" in text
    assert json.loads((tmp_path / "store" / "results.json").read_text())["tasks"] == again["tasks"]


def test_changed_spec_under_a_finished_task_is_refused(tmp_path):
    spec_path = write_spec(tmp_path / "s.toml", tmp_path / "store", digits=(1,))
    run_sweep(load_spec(spec_path), lambda: LocalBackend(1))
    write_spec(spec_path, tmp_path / "store", digits=(1,), sets={**TINY, "phi": 0.3})
    with pytest.raises(SweepError, match="another config.*phi"):
        load_spec(spec_path)


def test_eval_adds_the_headline_numbers(tmp_path, capsys):
    spec = write_spec(tmp_path / "s.toml", tmp_path / "store", digits=(1,))
    assert main(["sweep", str(spec), "--local", "--workers", "1", "--eval", "--eval-samples", "8"]) == 0
    out = capsys.readouterr().out
    assert "recognisability" in out and "human_direction" in out
    rec = json.loads((tmp_path / "store" / "paper" / "seed_0" / "digit_1" / "sweep_task.json").read_text())
    ev = rec["eval"]
    assert ev["samples"] == 8 and 0 <= ev["recognisability"] <= 1 and 0 <= ev["human_direction"] <= 1
    assert (tmp_path / "store" / "paper" / "seed_0" / "digit_1" / "model" / "digit_1.onnx").stat().st_size > 0


def test_committed_specs_load_and_shipped_is_the_shipped_recipe(tmp_path):
    specs = {p.stem: load_spec(p, storage=str(tmp_path / p.stem)) for p in SWEEPS.glob("*.toml")}
    assert {"shipped", "seeds"} <= set(specs)
    assert len(specs["seeds"].tasks) == 50 and {t.seed for t in specs["seeds"].tasks} == set(range(5))
    shipped = specs["shipped"].tasks
    assert [t.digit for t in shipped] == list(range(10))
    for t in shipped:  # the spec trains exactly what `make models` trains: the shipped recipe, seed 0
        assert t.cfg == replace(load_recipe("shipped", t.digit), progress=False)
        assert t.out == tmp_path / "shipped" / "shipped" / "seed_0"
    assert not any((tmp_path / name).exists() for name in specs)  # loading a spec writes nothing


def test_progress_view_shows_a_line_per_running_task(tmp_path, capsys):
    from trainer.sweep.run import ProgressView
    from trainer.sweep.task import write_json

    spec = load_spec(write_spec(tmp_path / "s.toml", tmp_path / "store", digits=(1, 2)))
    a, b = spec.tasks
    view = ProgressView(2, "bars")
    write_json(a.run_dir / "progress.json", {"pid": 1, "host": "h", "generations": 12, "generation": 7, "best": -0.5})
    view.poll([a, b])  # b has not started: no line for it
    assert set(view.bars) == {a.name} and view.bars[a.name].n == 7 and view.bars[a.name].total == 12
    view.finished(a, "done a")
    assert not view.bars and view.overall.n == 1
    view.close()
    err = capsys.readouterr().err
    assert a.name in err and "best -0.5000" in err and "done a" in err
    with pytest.raises(ValueError, match="progress"):
        ProgressView(1, "loud")


def test_without_ray_the_default_backend_says_what_to_install(tmp_path, capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError, as without the extra
    spec = write_spec(tmp_path / "s.toml", tmp_path / "store", digits=(1,))
    assert main(["sweep", str(spec)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: Ray is not installed") and "[cluster]" in err and "--local" in err and "\n" not in err
    assert not (tmp_path / "store" / "paper" / "seed_0" / "digit_1" / "attempts.log").exists()


def test_a_failing_task_is_reported_and_the_others_finish(tmp_path, capsys):
    """A task dir holding an unfinished run of another config (the spec changed under it): that task fails
    with the trainer's one-line reason, the other task finishes, the exit code says a task failed."""
    spec_path = write_spec(tmp_path / "s.toml", tmp_path / "store", digits=(1, 2))
    stale = next(t for t in load_spec(spec_path).tasks if t.digit == 2)
    fit(replace(stale.cfg, phi=0.3), stale.out, plots=False)  # a checkpoint, but no sweep record
    assert main(["sweep", str(spec_path), "--local", "--workers", "2"]) == 1
    res = json.loads((tmp_path / "store" / "results.json").read_text())
    status = {r["digit"]: r["status"] for r in res["tasks"]}
    assert status[1] == "done" and status[2].startswith("FAILED: ") and "another config" in status[2]
    assert "phi" in status[2] and "1 failed" in capsys.readouterr().err
