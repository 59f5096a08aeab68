"""`make models`: train all ten digits with the chosen defaults and export runtime/models/digit_D.onnx.

    python -m tools.make_models [--digits 0 1 ...] [--generations G] [--particles N] [--jobs J]
                                [--runs DIR] [--models DIR] [--resume] [--set KEY=VALUE ...] [--paper]

Each digit is `trainer.fit.fit` + `trainer.export.export_digit` (the trainer's API). CHOSEN holds the
non-paper options that the evaluation numbers support (docs/evaluation.md, report/README.md);
`--paper` drops them (the paper's setting), `--set` adds or overrides any (fitness.*, vae.*,
randomisation.* or a TrainConfig field); `--set D:KEY=VALUE` applies to digit D only. Wall time per
digit is measured here and written, with the scale actually run, to <models>/training.json after every
digit, so a partial rebuild is recorded.
With --jobs 2 two digits train at once, one torch thread each (the machine has two cores).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import fields, replace
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PAPER = {"particles": 300, "generations": 2400}
PAPER_HOURS_DIGIT5 = 4.1
# The options beyond the paper that the numbers support (the option tables at the end of report/README.md).
# The two-stroke digits 4 and 7 need k = 5 to hold a pen lift; 5 and 7 keep the paper's alpha (a heavier
# shape term drops 7's cross bar, which MNIST's 7s mostly lack, and is less readable for 5); 9 needs a heavier
# one to close its loop; 8 and 9 are trained on 16 noise draws per evaluation, which keeps them readable through
# the HIL loop (report/README.md, docs/evaluation.md).
CHOSEN: dict[str, str] = {"init": "labels", "fitness.shape_target": "nearest", "fitness.alpha": "0.4",
                          "4:points": "5", "5:fitness.alpha": "0.2", "7:points": "5", "7:fitness.alpha": "0.2",
                          "8:draws": "16", "9:fitness.alpha": "0.6", "9:draws": "16"}


def atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def _coerce(old, text: str):
    if isinstance(old, bool):
        return text.lower() in ("1", "true", "yes")
    if isinstance(old, int):
        return int(text)
    if isinstance(old, float):
        return float(text)
    return text


def apply_sets(cfg, sets: dict[str, str]):
    """TrainConfig with dotted overrides applied: {"fitness.seq_metric": "distance", "draws": "8"}."""
    top: dict = {}
    nested: dict[str, dict] = {}
    for key, text in sets.items():
        if "." in key:
            part, name = key.split(".", 1)
            sub = getattr(cfg, part)
            if name not in {f.name for f in fields(sub)}:
                raise ValueError(f"unknown option {key}")
            nested.setdefault(part, {})[name] = _coerce(getattr(sub, name), text)
        else:
            if key not in {f.name for f in fields(cfg)}:
                raise ValueError(f"unknown option {key}")
            top[key] = _coerce(getattr(cfg, key), text)
    for part, kw in nested.items():
        top[part] = replace(getattr(cfg, part), **kw)
    return replace(cfg, **top)


def train_digit(d: int, particles: int, generations: int, threads: int, sets: dict[str, str], runs: Path,
                models: Path, resume: bool) -> dict:
    """Train + export one digit in this process; returns its record."""
    import numpy as np
    import torch

    from trainer.export import export_digit
    from trainer.fit import TrainConfig, fit

    torch.set_num_threads(threads)
    sets = sets_for_digit(sets, d)
    pen_lift = sets.pop("labels.pen_lift", "1") not in ("0", "false", "no")
    cfg = TrainConfig(digit=d, particles=particles, generations=generations, threads=threads, progress=False)
    cfg = apply_sets(cfg, sets)
    inputs = None
    if not pen_lift:  # ablation: the labels' air moves become inked moves (no pen lift anywhere after Q_1)
        from firmware_proto.profile import load_profile
        from trainer.data.labels import default_z
        from trainer.fit import load_inputs

        train, labels = load_inputs(cfg, None)
        labels = np.array(labels, np.float32)
        labels[:, 1:, 2] = default_z(load_profile().pen)[0]
        inputs = (train, labels)
        sets["labels.pen_lift"] = "0"
    t0 = time.time()
    summ = fit(cfg, runs, resume=resume and (runs / f"digit_{d}" / "checkpoint.pt").exists(), inputs=inputs)
    wall = time.time() - t0
    path = export_digit(runs, d, models)
    # the fitness history travels with the models, so the report's Fig. 11 needs no run directory
    hist = (runs / f"digit_{d}" / "history.json").read_text()
    atomic_write(models / "history" / f"digit_{d}.history.json", hist)
    return {"digit": d, "ok": True, "wall_s": round(wall, 1), "particles": particles,
            "generations": summ.get("generations_done", generations), "threads": threads,
            "fitness_validation": summ.get("fitness_validation"), "trainer_elapsed_s": summ.get("elapsed_s"),
            "options": sets, "model": str(path)}


def run_in_subprocess(d: int, args: argparse.Namespace, threads: int) -> dict:
    cmd = [sys.executable, "-m", "tools.make_models", "--one", str(d), "--particles", str(args.particles),
           "--generations", str(args.generations), "--threads", str(threads), "--runs", str(args.runs),
           "--models", str(args.models)] + (["--resume"] if args.resume else [])
    if args.paper:
        cmd.append("--paper")
    for k, v in args.sets.items():
        cmd += ["--set", f"{k}={v}"]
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


def sets_for_digit(sets: dict[str, str], d: int) -> dict[str, str]:
    """The options that apply to digit d: plain keys, and "D:key" keys for this digit (prefix dropped)."""
    out = {k: v for k, v in sets.items() if ":" not in k}
    for k, v in sets.items():
        if ":" in k:
            digit, _, name = k.partition(":")
            if not digit.isdigit() or not 0 <= int(digit) <= 9:
                raise ValueError(f"--set {k}: a per-digit option is D:KEY with D in 0..9")
            if int(digit) == d:
                out[name] = v
    return out


def parse_sets(items: list[str], paper: bool) -> dict[str, str]:
    sets = {} if paper else dict(CHOSEN)
    for it in items:
        if "=" not in it:
            raise ValueError(f"--set takes KEY=VALUE, got {it!r}")
        k, v = it.split("=", 1)
        sets[k.strip()] = v.strip()
    return sets


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="make_models", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--digits", type=int, nargs="+", default=list(range(10)))
    ap.add_argument("--particles", type=int, default=PAPER["particles"])
    ap.add_argument("--generations", type=int, default=PAPER["generations"])
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--threads", type=int, default=None, help="torch threads per digit (default 2, 1 with --jobs>1)")
    ap.add_argument("--runs", type=Path, default=REPO / "runs" / "models")
    ap.add_argument("--models", type=Path, default=REPO / "runtime" / "models")
    ap.add_argument("--resume", action="store_true", help="continue digits that have a checkpoint in --runs")
    ap.add_argument("--set", dest="set_items", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--paper", action="store_true", help="the paper's setting: drop the CHOSEN options")
    ap.add_argument("--renote", action="store_true", help="rewrite the note of <models>/training.json and exit")
    ap.add_argument("--one", type=int, default=None, help=argparse.SUPPRESS)  # worker mode: one digit, JSON out
    args = ap.parse_args(argv)
    try:
        args.sets = parse_sets(args.set_items, args.paper)
        if any(not 0 <= d <= 9 for d in args.digits) or args.jobs < 1:
            raise ValueError("--digits must be 0..9 and --jobs >= 1")
        args.runs, args.models = args.runs.resolve(), args.models.resolve()
        threads = args.threads or (1 if args.jobs > 1 else 2)
        if args.one is not None:
            res = train_digit(args.one, args.particles, args.generations, threads, args.sets, args.runs,
                              args.models, args.resume)
            print(json.dumps(res))
            return 0
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    rec_path = args.models / "training.json"
    if args.renote:
        rec = json.loads(rec_path.read_text())
        rec["note"] = note(rec)
        atomic_write(rec_path, json.dumps(rec, indent=1) + "\n")
        print(rec["note"])
        return 0
    rec = json.loads(rec_path.read_text()) if rec_path.is_file() else {"digits": {}}
    failed = 0
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        for res in pool.map(lambda d: run_in_subprocess(d, args, threads), args.digits):
            rec["digits"][str(res["digit"])] = res
            rec["note"] = note(rec)
            atomic_write(rec_path, json.dumps(rec, indent=1) + "\n")
            status = "ok" if res["ok"] else f"FAILED: {res.get('error')}"
            print(f"digit {res['digit']}: {status}, {res['wall_s'] / 60:.1f} min", flush=True)
            failed += not res["ok"]
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
