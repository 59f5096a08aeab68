"""`make models`: train every digit with a recipe (default: the shipped one) and export runtime/models/digit_D.onnx.

    python -m tools.make_models [--recipe shipped] [--digits 0 1 ...] [--set KEY=VALUE ...] [--jobs J]
                                [--runs DIR] [--models DIR] [--resume] [--renote]

Each digit is `trainer.recipe.load_recipe` + `trainer.fit.fit` + `trainer.export.export_digit`, the same
as `cal-train fit --recipe R --digit D` then `cal-train export --onnx --digit D`. The recipe
(trainer/recipes/shipped.toml) holds every choice; `--set` overrides a key for all digits (e.g.
`--set generations=300` for a shorter run, `--recipe paper` for the paper's setting). Wall time per
digit is measured here and written, with the recipe and the scale actually run, to
<models>/training.json after every digit, so a partial rebuild is recorded.
With --jobs 2 two digits train at once, one torch thread each (the machine has two cores).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from firmware_proto.atomic import atomic_write_text

REPO = Path(__file__).resolve().parents[1]
PAPER = {"particles": 300, "generations": 2400}
PAPER_HOURS_DIGIT5 = 4.1


def train_digit(d: int, recipe: str, sets: list[str], threads: int, runs: Path, models: Path, resume: bool) -> dict:
    """Train + export one digit in this process; returns its record."""
    import torch

    from trainer.export import export_digit
    from trainer.fit import fit
    from trainer.recipe import differences, load_recipe

    torch.set_num_threads(threads)
    cfg = load_recipe(recipe, d, [f"threads={threads}", "progress=false", *sets])
    t0 = time.time()
    summ = fit(cfg, runs, resume=resume and (runs / f"digit_{d}" / "checkpoint.pt").exists())
    wall = time.time() - t0
    path = export_digit(runs, d, models)
    # the fitness history travels with the models, so the report's Fig. 11 needs no run directory
    hist = (runs / f"digit_{d}" / "history.json").read_text()
    atomic_write_text(models / "history" / f"digit_{d}.history.json", hist)
    return {"digit": d, "ok": True, "wall_s": round(wall, 1), "particles": cfg.particles,
            "generations": summ.get("generations_done", cfg.generations), "threads": threads,
            "fitness_validation": summ.get("fitness_validation"), "trainer_elapsed_s": summ.get("elapsed_s"),
            "recipe": recipe, "sets": sets, "options": {k: str(v) for k, v in differences(cfg).items()
                                                          if k not in PAPER},
            "model": path.name}


def run_in_subprocess(d: int, args: argparse.Namespace, threads: int) -> dict:
    cmd = [sys.executable, "-m", "tools.make_models", "--one", str(d), "--recipe", args.recipe, "--threads",
           str(threads), "--runs", str(args.runs), "--models", str(args.models)] + (["--resume"] if args.resume else [])
    for item in args.sets:
        cmd += ["--set", item]
    t0 = time.time()
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    if r.returncode != 0:
        tail = (r.stderr or r.stdout).strip().splitlines()[-1:] or ["?"]
        return {"digit": d, "ok": False, "error": tail[0], "wall_s": round(time.time() - t0, 1)}
    return json.loads(r.stdout.strip().splitlines()[-1])


def note(rec: dict) -> str:
    done = [v for v in rec["digits"].values() if v.get("ok")]
    if not done:
        return "no digit trained yet"
    scales = sorted({(v["particles"], v["generations"]) for v in done})
    paper = all(s == (PAPER["particles"], PAPER["generations"]) for s in scales)
    # the trainer's own elapsed time accumulates over --resume; make_models' wall_s covers one invocation
    walls = ", ".join(f"{v['digit']}: {(v.get('trainer_elapsed_s') or v['wall_s']) / 60:.1f} min"
                      for v in sorted(done, key=lambda v: v["digit"]))
    scale = "; ".join(f"N={p}, g={g}" for p, g in scales)
    all_opts = [v.get("options") or {} for v in done]
    opts = {k: v for k, v in all_opts[0].items() if all(o.get(k) == v for o in all_opts)}
    extra = "; ".join(f"digit {v['digit']}: " + ", ".join(f"{k}={x}" for k, x in (v.get("options") or {}).items()
                                                           if k not in opts)
                      for v in sorted(done, key=lambda v: v["digit"]) if set(v.get("options") or {}) - set(opts))
    return (f"{len(done)} digit(s) trained by `python -m tools.make_models` at {scale} "
            f"({'the paper scale' if paper else 'NOT the paper scale of N=300, g=2400'}), "
            f"{done[0]['threads']} torch thread(s) per digit, beside other training runs on a 2-core machine "
            f"shared with other jobs; wall time per digit (trainer-measured: VAE + seed + CSO + validation): "
            f"{walls} (paper: {PAPER_HOURS_DIGIT5} h for digit 5 on an i7-6850K + GTX 1080 Ti). Options beyond "
            f"the trainer defaults: {', '.join(f'{k}={v}' for k, v in opts.items()) or 'none'}"
            f"{'; per digit: ' + extra if extra else ''}.")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="make_models", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recipe", default="shipped", help="recipe name in trainer/recipes/ or a .toml (default shipped)")
    ap.add_argument("--digits", type=int, nargs="+", default=list(range(10)))
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="override a recipe key for every digit (cal-train fit --set)")
    ap.add_argument("--jobs", type=int, default=1, help="digits trained at once (default 1)")
    ap.add_argument("--threads", type=int, default=None, help="torch threads per digit (default 2, 1 with --jobs>1)")
    ap.add_argument("--runs", type=Path, default=REPO / "runs" / "models")
    ap.add_argument("--models", type=Path, default=REPO / "runtime" / "models")
    ap.add_argument("--resume", action="store_true", help="continue digits that have a checkpoint in --runs")
    ap.add_argument("--renote", action="store_true", help="rewrite the note of <models>/training.json and exit")
    ap.add_argument("--one", type=int, default=None, help=argparse.SUPPRESS)  # worker mode: one digit, JSON out
    args = ap.parse_args(argv)
    try:
        from trainer.recipe import load_recipe

        if any(not 0 <= d <= 9 for d in args.digits) or args.jobs < 1:
            raise ValueError("--digits must be 0..9 and --jobs >= 1")
        for d in args.digits:  # a bad recipe or --set fails here, before any digit trains
            load_recipe(args.recipe, d, args.sets)
        args.runs, args.models = args.runs.resolve(), args.models.resolve()
        threads = args.threads or (1 if args.jobs > 1 else 2)
        if args.one is not None:
            res = train_digit(args.one, args.recipe, args.sets, threads, args.runs, args.models, args.resume)
            print(json.dumps(res))
            return 0
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    rec_path = args.models / "training.json"
    if args.renote:
        rec = json.loads(rec_path.read_text())
        rec["note"] = note(rec)
        atomic_write_text(rec_path, json.dumps(rec, indent=1) + "\n")
        print(rec["note"])
        return 0
    rec = json.loads(rec_path.read_text()) if rec_path.is_file() else {"digits": {}}
    failed = 0
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        for res in pool.map(lambda d: run_in_subprocess(d, args, threads), args.digits):
            rec["digits"][str(res["digit"])] = res
            rec["note"] = note(rec)
            atomic_write_text(rec_path, json.dumps(rec, indent=1) + "\n")
            status = "ok" if res["ok"] else f"FAILED: {res.get('error')}"
            print(f"digit {res['digit']}: {status}, {res['wall_s'] / 60:.1f} min", flush=True)
            failed += not res["ok"]
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
