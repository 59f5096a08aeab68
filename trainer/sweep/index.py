"""A sweep's rows in the ablation index (report/ablations.json, rendered by cal-eval; trainer/evaluate/ablations.py).

    cal-train sweep trainer/sweeps/ablations/eq20.toml --eval --index report/ablations.json

One section per spec (its ``title`` and ``note``), one row per recipe x variant x seed; a row's numbers are
cal-eval's per-digit entries its tasks' ``--eval`` computed (simulated writer), the real-MNIST baseline of those
digits, and GAN-train over the row's digits from the images the tasks wrote. Re-running the command rewrites the
sweep's rows of the section in place; a variant with ``replaces = "KEY"`` takes the place of that hand-run row,
and the section's other hand-run rows (options whose code was deleted: git tag ablations-2026-12) are kept.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

from .spec import Spec, SweepError, Task, read_record
from .task import WRITTEN

GAN_TRAIN_EPOCHS = 3  # as the hand-run ablations of the index (cal-eval --gan-train-epochs 3)
ABOUT = ("Option and ablation runs of report/README.md: one section per table, one variant per row, with the numbers "
         "the tables are rendered from (trainer/evaluate/ablations.py).")


def _relative(p: Path) -> str:
    try:
        return str(p.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(p)


def _commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             cwd=Path(__file__).parent, timeout=30)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, cwd=Path(__file__).parent, timeout=30).stdout.strip()
        return out.stdout.strip() + (" + uncommitted changes" if dirty else "") if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _rows(spec: Spec) -> dict[str, list[Task]]:
    rows: dict[str, list[Task]] = {}
    for t in spec.tasks:
        rows.setdefault(t.row_key, []).append(t)
    return rows


def row_results(tasks: list[Task]) -> dict:
    """The part of cal-eval's results.json the index's tables read, from the tasks' records."""
    import numpy as np

    from trainer.evaluate import classifier as C
    from trainer.evaluate import evaluate as E

    digits, training, written = {}, {}, {}
    for t in tasks:
        rec = read_record(t.run_dir)
        metrics = ((rec or {}).get("eval") or {}).get("metrics")
        if metrics is None or not (t.run_dir / WRITTEN).is_file():
            raise SweepError(f"task {t.name} has no --eval numbers; run the sweep with --eval (and the same "
                             "--eval-samples) before --index")
        digits[str(t.digit)] = metrics
        training[str(t.digit)] = {"ok": True, "generations": rec["generations_done"], "particles": t.cfg.particles,
                                  "wall_s": rec["elapsed_s"], "fitness_validation": rec["fitness_validation"]}
        with np.load(t.run_dir / WRITTEN) as z:
            written[t.digit] = z["images"].astype(np.float32)
    net = C.load_classifier(C.MAIN_WEIGHTS)
    return {"digits": digits, "baseline": {d: E.real_baseline(int(d), net) for d in digits},
            "gan_train": E.gan_train(written, epochs=GAN_TRAIN_EPOCHS), "training": {"digits": training}}


def section(spec: Spec, index: Path) -> tuple[dict, dict]:
    """(the section, its variants by key) for the finished, evaluated sweep ``spec``."""
    if not spec.title:
        raise SweepError(f"spec {spec.path} has no title; add title = \"...\" (the index section its rows form)")
    rel = _relative(spec.path)
    rows = _rows(spec)
    seeds = {t.seed for t in spec.tasks}
    command = f"cal-train sweep {rel} --eval --eval-samples {{n}} --index {_relative(index)}"
    commit = _commit()
    # "people": the curvature and human-order ratios, which every task's --eval measures
    sec: dict = {"title": spec.title, "note": spec.note, "variants": [], "sweep": rel, "people": True}
    variants = {}
    for row_key, tasks in rows.items():
        key = f"{spec.path.stem}/{row_key}"
        name = tasks[0].label + (f" (seed {tasks[0].seed})" if len(seeds) > 1 else "")
        res = row_results(tasks)
        n = next(iter(res["digits"].values()))["samples"]
        variants[key] = {"sweep": rel, "run_at": commit, "digits": [str(t.digit) for t in tasks],
                         "overrides": dict(tasks[0].overrides), "train": command.format(n=n),
                         "evaluate": f"(in the sweep: --eval, {n} samples per digit, simulated writer)",
                         "results": res}
        sec["variants"].append([name, key])
    return sec, variants


def update_index(index: Path, spec: Spec) -> dict:
    """Write ``spec``'s section into ``index`` (replacing one of the same title); returns the section."""
    from firmware_proto.atomic import atomic_write_text

    if index.is_file():
        try:
            doc = json.loads(index.read_text())
        except json.JSONDecodeError as e:
            raise SweepError(f"index {index} is not valid JSON ({e}); restore it from git") from None
    else:
        if not index.parent.is_dir():
            raise SweepError(f"index {index}: its directory does not exist")
        doc = {"about": ABOUT, "sections": [], "variants": {}}
    sec, variants = section(spec, index)
    old = next((s for s in doc["sections"] if s["title"] == sec["title"]), None)
    if old is not None:  # keep the hand-run rows the sweep does not reproduce, in their places
        prefix = f"{spec.path.stem}/"
        new = dict((k, n) for n, k in sec["variants"])
        by_old = {r: k for t in spec.tasks for r in t.replaces for k in [f"{prefix}{t.row_key}"]}
        rows, placed = [], set()
        for name, key in old["variants"]:
            here = by_old.get(key, key)  # the sweep row that stands in this place, if any
            if here in new and here not in placed:
                rows.append([new[here], here])
                placed.add(here)
            elif here == key and not key.startswith(prefix):
                rows.append([name, key])
        rows += [[n, k] for n, k in sec["variants"] if k not in placed]
        sec = {**old, **sec, "variants": rows, "note": sec["note"] or old.get("note", "")}
    doc["sections"] = [sec if s["title"] == sec["title"] else s for s in doc["sections"]] + ([] if old else [sec])
    used = {k for s in doc["sections"] for _, k in s["variants"]}
    prefix = f"{spec.path.stem}/"
    doc["variants"] = {k: v for k, v in doc["variants"].items() if k in used or not k.startswith(prefix)}
    doc["variants"].update(variants)
    atomic_write_text(index, json.dumps(doc, indent=1) + "\n")
    return sec
