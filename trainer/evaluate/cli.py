"""cal-eval: measure writing quality (Tables I and II, recognisability, writing order).

    cal-eval --models runtime/models --out report [--samples 100] [--seed 0] [--through sim|hil]
             [--digits 0 1 ...] [--runs DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from firmware_proto.argtypes import Parser, integer
from firmware_proto.atomic import atomic_write_text
from firmware_proto.cli_common import exit_codes_epilog
from runtime.policy import ModelError, model_path


class EvalError(Exception):
    """A bad argument or missing input; the message names it and the remedy."""


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="cal-eval", description=__doc__, formatter_class=argparse.RawTextHelpFormatter,
                epilog=exit_codes_epilog())
    ap.add_argument("--models", type=Path, required=True, help="directory with digit_D.onnx files")
    ap.add_argument("--out", type=Path, required=True, help="output directory (results.json, README.md, figures)")
    ap.add_argument("--samples", type=integer(2, 100_000), default=100,
                    help="samples per digit through the simulated writer (>= 2: FID needs two)")
    ap.add_argument("--seed", type=integer(0, 2**32 - 1), default=0)
    ap.add_argument("--through", choices=("sim", "hil"), default="sim",
                    help="sim: simulated writer only; hil: also --hil-samples per digit on the emulated arm")
    ap.add_argument("--hil-samples", type=integer(1, 10_000), default=9, help="samples per digit through the HIL loop")
    ap.add_argument("--digits", type=integer(0, 9), nargs="+", default=None,
                    help="digits to evaluate (default: all present)")
    ap.add_argument("--runs", type=Path, default=None, help="training run directories (fitness curves, Fig. 11)")
    ap.add_argument("--fig10-digit", type=integer(0, 9), default=2, help="digit of Fig. 10 (the paper uses 2)")
    ap.add_argument("--gan-train-epochs", type=integer(1, 10_000), default=10)
    ap.add_argument("--no-order", action="store_true", help="skip the writing-order metrics")
    ap.add_argument("--no-figures", action="store_true")
    ap.add_argument("--threads", type=integer(1, 1024), default=2, help="torch threads")
    ap.add_argument("--ablations", type=Path, default=None,
                    help="index of option/ablation runs to render (default OUT/ablations.json)")
    ap.add_argument("--render-only", action="store_true",
                    help="rewrite OUT/README.md from OUT/results.json (e.g. after adding ablations); no sampling")
    ap.add_argument("--title", default="", help="title line for README.md (e.g. an ablation name)")
    ap.add_argument("--before", type=Path, default=None,
                    help="samples.npz of an earlier run (images_D arrays): fig8_compare.png puts its first 9 per "
                         "digit beside these and real MNIST")
    return ap


def _digits(args: argparse.Namespace) -> list[int]:
    if not args.models.is_dir():
        raise EvalError(f"models directory {args.models} does not exist; pass --models DIR with digit_D.onnx files "
                        "(make models rebuilds them)")
    if args.digits is not None:
        return sorted(set(args.digits))
    found = [d for d in range(10) if model_path(args.models, d).is_file()]
    if not found:
        raise EvalError(f"no digit_D.onnx in {args.models}; run `make models` or pass another --models")
    return found


def fitness_curves(runs: Path | None, models: Path, digits: list[int]) -> dict[int, np.ndarray]:
    """Mean-fitness curves: <runs>/digit_D/history.json, else <models>/history/digit_D.history.json."""
    out: dict[int, np.ndarray] = {}
    for d in digits:
        cands = [models / "history" / f"digit_{d}.history.json"]
        if runs is not None:
            cands = [runs / f"digit_{d}" / "history.json", *cands]
        for cand in cands:
            if cand.is_file():
                h = json.loads(cand.read_text())
                key = next((k for k in ("mean_fitness", "mean", "fitness_mean") if k in h), None)
                if key:
                    out[d] = np.asarray(h[key], float)
                break
    return out


def run(args: argparse.Namespace) -> dict:
    import torch

    from . import classifier as C
    from . import evaluate as E
    from . import figures, report, sampling

    args.out.mkdir(parents=True, exist_ok=True)

    torch.set_num_threads(args.threads)
    digits = _digits(args)
    t0 = time.time()
    net, net200 = C.load_classifier(C.MAIN_WEIGHTS), C.load_classifier(C.PAPER200_WEIGHTS)
    from .pen_classifier import PEN_WEIGHTS

    net_pen = C.load_classifier(PEN_WEIGHTS) if PEN_WEIGHTS.is_file() else None
    clf_info_path = C.WEIGHTS_DIR / "classifier_training.json"
    clf_info = json.loads(clf_info_path.read_text()) if clf_info_path.is_file() else {}
    written = {d: sampling.write_digit(args.models, d, args.samples, args.seed) for d in digits}
    models = {}
    for d in digits:
        info = sampling.load_policy(args.models, d).info
        raw = info.raw
        models[str(d)] = {"fitness": info.fitness, "train_config": _maybe_json(raw.get("train_config")),
                          "writer": _maybe_json(raw.get("writer"))}
    res: dict = {"config": {
        "command": _portable("cal-eval " + " ".join(sys.argv[1:]) if args.command is None else args.command),
        "models": _portable(str(args.models)), "through": args.through, "samples": args.samples, "seed": args.seed,
        "digits": digits, "eval_per_digit": E.splits.EVAL_PER_DIGIT, "eval_seed": E.splits.EVAL_SEED,
        "classifier": {**clf_info.get("main", {}),
                       "paper200_eval_accuracy": clf_info.get("paper200", {}).get("eval_accuracy")},
        "ssim": dict(E.M.SSIM_PARAMS), "psnr_cap_db": E.M.PSNR_CAP_DB}, "models": models}
    training = args.models / "training.json"
    if training.is_file():
        tj = json.loads(training.read_text())
        res["training"] = tj
        res["config"]["training_note"] = tj.get("note", "")
    res["digits"] = {str(d): E.digit_metrics(written[d], net, net200, with_order=not args.no_order, net_pen=net_pen)
                     for d in digits}
    res["baseline"] = {str(d): E.real_baseline(d, net) for d in digits}
    if args.through == "hil":
        from .hil import write_hil

        hil_w = {d: write_hil(args.models, d, args.hil_samples, args.seed) for d in digits}
        res["hil"] = {str(d): {**E.digit_metrics(hil_w[d], net, net200, with_order=not args.no_order,
                                                 net_pen=net_pen), "retried_after_watchdog": hil_w[d].retried}
                      for d in digits}
        if not args.no_figures:
            figures.grid(hil_w, args.out / "hil_grid.png", title="written through the HIL loop (cal-hil + cal-runtime)")
            res["config"]["hil_grid"] = "hil_grid.png"
        res["config"]["hil_samples"] = args.hil_samples
    res["gan_train"] = E.gan_train({d: written[d].images for d in digits}, epochs=args.gan_train_epochs,
                                   seed=args.seed)
    # the same training on as many real images (the writers' own training images): what "covers real variety" scores
    res["gan_train_real"] = E.gan_train({d: E.splits.writer_train_images(d)[:args.samples] for d in digits},
                                        epochs=args.gan_train_epochs, seed=args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.no_figures:
        from .report_people import curvature_figure

        figures.grid(written, args.out / "fig8_grid.png", title=args.title)
        if args.before is not None:
            with np.load(args.before) as z:
                old = {d: z[f"images_{d}"][:9].astype(np.float32) for d in digits if f"images_{d}" in z}
            new = {d: written[d].images for d in digits}
            real = {d: E.splits.eval_images(d)[:9] for d in digits}
            figures.grid_compare([("before", old), ("now", new), ("real MNIST", real)], args.out / "fig8_compare.png")
            res["config"]["fig8_compare"] = {"before": str(args.before)}
        if not args.no_order:
            curvature_figure(res, args.out / "fig_curvature.png")
        figures.process(written, args.out / "fig9_process.png")
        fd = args.fig10_digit if args.fig10_digit in written else digits[0]
        figures.steps_of_one_digit(written[fd], args.out / f"fig10_steps_{fd}.png")
        res["config"]["fig10"] = [f"fig10_steps_{fd}.png"]
        curves = fitness_curves(args.runs, args.models, digits)
        if curves:
            figures.fitness_curves(curves, args.out / "fig11_fitness.png")
            res["config"]["fig11"] = True
    np.savez_compressed(args.out / "samples.npz", **{f"traj_{d}": written[d].traj for d in digits},
                        **{f"images_{d}": written[d].images.astype(np.float16) for d in digits})
    res["config"]["seconds"] = round(time.time() - t0, 1)
    report.write_json(args.out / "results.json", res)
    write_readme(args, res)
    return res


def write_readme(args: argparse.Namespace, res: dict) -> None:
    from . import report

    extra = []
    from .ablations import INDEX, from_index

    abl = args.ablations if args.ablations is not None else args.out / INDEX
    if abl.is_file():
        extra.append(from_index(abl))
    text = report.render_readme(res, extra)
    if args.title:
        text = text.replace("# Writing quality report", f"# Writing quality report: {args.title}", 1)
    atomic_write_text(args.out / "README.md", text)


def _portable(text: str) -> str:
    """``text`` with the working directory's absolute prefix dropped: results.json is committed, and a
    machine's paths mean nothing in a clone."""
    return text.replace(f"{Path.cwd()}{os.sep}", "")


def _maybe_json(s):
    if not s:
        return None
    try:
        return json.loads(s)
    except (TypeError, json.JSONDecodeError):
        return s


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    args.command = None if argv is None else "cal-eval " + " ".join(argv)
    try:
        if args.render_only:
            p = args.out / "results.json"
            if not p.is_file():
                raise EvalError(f"--render-only needs {p}; run cal-eval without it first")
            res = json.loads(p.read_text())
            write_readme(args, res)
        else:
            res = run(args)
    except (EvalError, ModelError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except (FileNotFoundError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(json.dumps({d: {"recognisability": r["recognisability"],
                          "human_direction": r.get("order", {}).get("human_direction")}
                      for d, r in res["digits"].items()}))
    print(f"wrote {args.out / 'README.md'} and {args.out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
