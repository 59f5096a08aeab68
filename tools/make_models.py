"""`make models`, second step: ship the models of a finished sweep (default trainer/sweeps/shipped.toml).

    cal-train sweep trainer/sweeps/shipped.toml --local     # step 1: train (a re-run skips finished digits)
    python -m tools.make_models [--spec SPEC] [--digits D ...] [--storage DIR] [--models DIR] [--renote]

For every task of the spec (one per digit: one seed, no variants) this exports the run to
<models>/digit_D.onnx, copies its fitness history to <models>/history/ (so the report's Fig. 11 needs no
run directory) and records, in <models>/training.json, the recipe, the scale run, the options beyond the
trainer defaults and the trainer's own wall time. A task that has not finished stops it before anything is
written. `--renote` rewrites the record's summary line only.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from firmware_proto.atomic import atomic_write_text

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "trainer" / "sweeps" / "shipped.toml"
PAPER = {"particles": 300, "generations": 2400}
PAPER_HOURS_DIGIT5 = 4.1


def digit_record(task, rec: dict, spec_rel: str) -> dict:
    from trainer.recipe import differences

    return {"digit": task.digit, "ok": True, "wall_s": round(rec["wall_s"], 1), "particles": task.cfg.particles,
            "generations": rec["generations_done"], "threads": task.threads,
            "fitness_validation": rec["fitness_validation"], "trainer_elapsed_s": rec["elapsed_s"],
            "recipe": task.recipe, "sweep": spec_rel, "seed": task.seed, "attempts": rec["attempts"],
            "options": {k: str(v) for k, v in differences(task.cfg).items() if k not in PAPER and k != "seed"},
            "model": f"digit_{task.digit}.onnx"}


def ship(spec_path: Path, storage: str | None, models: Path, digits: list[int] | None = None) -> dict:
    """Export every digit of the finished sweep; returns the training record written beside the models."""
    from trainer.export import export_digit
    from trainer.sweep.spec import SweepError, load_spec, read_record

    spec = load_spec(spec_path, storage=storage, only_digits=digits)
    digits = [t.digit for t in spec.tasks]
    if len(set(digits)) != len(digits):
        raise SweepError(f"spec {spec_path} trains a digit more than once (seeds or variants); shipping needs one "
                         "task per digit")
    recs = {t.digit: read_record(t.run_dir) for t in spec.tasks}
    todo = [t.name for t in spec.tasks if recs[t.digit] is None]
    if todo:
        raise SweepError(f"task {todo[0]} (and {len(todo) - 1} more) has not finished; run "
                         f"`cal-train sweep {spec_path} --local` first (it resumes where it stopped)")
    try:
        rel = str(spec.path.relative_to(REPO))
    except ValueError:
        rel = str(spec.path)
    rec_path = models / "training.json"
    out = json.loads(rec_path.read_text()) if rec_path.is_file() else {"digits": {}}
    for t in spec.tasks:
        export_digit(t.out, t.digit, models)
        atomic_write_text(models / "history" / f"digit_{t.digit}.history.json",
                          (t.run_dir / "history.json").read_text())
        out["digits"][str(t.digit)] = digit_record(t, recs[t.digit], rel)
        print(f"digit {t.digit}: {models / f'digit_{t.digit}.onnx'}", flush=True)
    out["note"] = note(out)
    atomic_write_text(rec_path, json.dumps(out, indent=1) + "\n")
    return out


def note(rec: dict) -> str:
    done = [v for v in rec["digits"].values() if v.get("ok")]
    if not done:
        return "no digit trained yet"
    scales = sorted({(v["particles"], v["generations"]) for v in done})
    paper = all(s == (PAPER["particles"], PAPER["generations"]) for s in scales)
    # the trainer's own elapsed time accumulates over resumes; wall_s covers the last attempt
    walls = ", ".join(f"{v['digit']}: {(v.get('trainer_elapsed_s') or v['wall_s']) / 60:.1f} min"
                      for v in sorted(done, key=lambda v: v["digit"]))
    scale = "; ".join(f"N={p}, g={g}" for p, g in scales)
    all_opts = [v.get("options") or {} for v in done]
    opts = {k: v for k, v in all_opts[0].items() if all(o.get(k) == v for o in all_opts)}
    extra = "; ".join(f"digit {v['digit']}: " + ", ".join(f"{k}={x}" for k, x in (v.get("options") or {}).items()
                                                           if k not in opts)
                      for v in sorted(done, key=lambda v: v["digit"]) if set(v.get("options") or {}) - set(opts))
    how = sorted({f"`cal-train sweep {v['sweep']}`" if v.get("sweep") else "`python -m tools.make_models`"
                  for v in done})
    return (f"{len(done)} digit(s) trained by {' and '.join(how)} at {scale} "
            f"({'the paper scale' if paper else 'NOT the paper scale of N=300, g=2400'}), "
            f"{done[0]['threads']} thread(s) per digit, beside other training runs on a 2-core machine "
            f"shared with other jobs; wall time per digit (trainer-measured: VAE + seed + CSO + validation): "
            f"{walls} (paper: {PAPER_HOURS_DIGIT5} h for digit 5 on an i7-6850K + GTX 1080 Ti). Options beyond "
            f"the trainer defaults: {', '.join(f'{k}={v}' for k, v in opts.items()) or 'none'}"
            f"{'; per digit: ' + extra if extra else ''}.")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="make_models", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--spec", type=Path, default=SHIPPED, help="the sweep spec trained (default the shipped one)")
    ap.add_argument("--digits", type=int, nargs="+", default=None, help="ship only these digits (default all)")
    ap.add_argument("--storage", default=None, help="the sweep's storage, if it was given --storage")
    ap.add_argument("--models", type=Path, default=REPO / "runtime" / "models")
    ap.add_argument("--renote", action="store_true", help="rewrite the note of <models>/training.json and exit")
    args = ap.parse_args(argv)
    from trainer.export import ExportError
    from trainer.sweep.spec import SweepError

    rec_path = args.models / "training.json"
    try:
        if args.renote:
            rec = json.loads(rec_path.read_text())
            rec["note"] = note(rec)
            atomic_write_text(rec_path, json.dumps(rec, indent=1) + "\n")
            print(rec["note"])
            return 0
        ship(args.spec, args.storage, args.models, args.digits)
    except (SweepError, ExportError, OSError, json.JSONDecodeError) as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
