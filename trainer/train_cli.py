"""The `fit` and `export` subcommands of cal-train (registered by trainer/cli.py)."""

from __future__ import annotations

import argparse
import math
import sys
import types
from dataclasses import replace
from pathlib import Path

from .data.paths import DATA_DIR_HELP

# No torch at import: `cal-train --help` and `cal-train data` build this parser too (tests/test_train_cli.py).

DEFAULT_RUNS = "runs"
DEFAULT_MODELS = str(Path(__file__).resolve().parents[1] / "runtime" / "models")


def _one_line_error(self: argparse.ArgumentParser, message: str) -> None:
    print(f"error: {self.prog}: {message}", file=sys.stderr)
    sys.exit(2)


def _finite(kind):
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a {kind.__name__}, got {text!r}") from None
        if isinstance(v, float) and not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
        return v
    parse.__name__ = kind.__name__
    return parse


class _FitnessNames:
    """argparse choices of --fitness, read from trainer.fitness (which imports torch) only when checked or shown."""

    def _names(self) -> tuple[str, ...]:
        from .fitness import FITNESS_NAMES

        return FITNESS_NAMES

    def __contains__(self, name: object) -> bool:
        return name in self._names()

    def __iter__(self):
        return iter(self._names())


def _digit(text: str) -> int:
    try:
        d = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"digit must be 0..9, got {text!r}") from None
    if not 0 <= d <= 9:
        raise argparse.ArgumentTypeError(f"digit must be 0..9, got {text!r}")
    return d


def _which_digits(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--digit", type=_digit, help="the digit 0..9")
    g.add_argument("--all", action="store_true", help="all ten digits, one after another")


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Register `fit` and `export` on cal-train's subcommand table."""
    i, f = _finite(int), _finite(float)
    p = sub.add_parser("fit", help="train the GRU generator of a digit with CSO (paper settings by default)")
    p.error = types.MethodType(_one_line_error, p)
    _which_digits(p)
    p.add_argument("--particles", type=i, help="swarm size N (paper: 300)")
    p.add_argument("--generations", type=i, help="CSO generations g (paper: 2400)")
    p.add_argument("--phi", type=f, help="CSO mean-attraction phi (paper: 0.25)")
    p.add_argument("--seed", type=i, help="seed of the whole run (default 0)")
    p.add_argument("--out", default=DEFAULT_RUNS, help="runs directory; the run goes to OUT/digit_D (default runs)")
    p.add_argument("--quick", action="store_true", help="tiny smoke-test preset (seconds); explicit flags override")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in OUT/digit_D from its checkpoint (with --all: digits without one start)")
    p.add_argument("--data-dir", help=DATA_DIR_HELP)
    p.add_argument("--draws", type=i, help="noise draws per evaluation, shared by a generation (default 8)")
    p.add_argument("--bound", type=f, help="position bound of the GRU weights, +-B (default 0.5)")
    p.add_argument("--bound-fc", type=f, help="position bound of the output layer, +-B (default 0.5)")
    p.add_argument("--reevaluate", choices=("losers", "all"), help="who is evaluated each generation (default losers)")
    p.add_argument("--threads", type=i, help="CPU threads (default 1; results do not depend on it)")
    p.add_argument("--checkpoint-every", type=i, help="generations between checkpoints (default 200)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--fitness", choices=_FitnessNames(), metavar="NAME",
                   help="eq14 (paper) or eq20 (ablation without the centre term)")
    p.add_argument("--center-sign", choices=("reward", "printed"),
                   help="centre term: reward similarity (default) or the sign as printed in Eq. 14")
    p.add_argument("--label-combine", choices=("mean", "max"), help="how the five labels combine (default mean)")
    p.add_argument("--shape-target", choices=("sample", "mean", "nearest"), help="shape target image (default sample)")
    for name in ("alpha", "beta", "gamma", "lam", "eta"):
        p.add_argument(f"--{name}", type=f, help=f"fitness weight {name}")
    p.add_argument("--vae-epochs", type=i, help="VAE pretraining epochs (default 100)")
    p.add_argument("--h0-mode", choices=("aggregate", "mean-posterior"), help="h0 statistics (default aggregate)")
    p.add_argument("--h0-std-scale", type=f, help="multiplier of h0's std (default 1)")
    p.add_argument("--point-std-mode", choices=("vae-scaled", "fixed"), help="point sampling std (default vae-scaled)")
    p.add_argument("--point-std-scale", type=f, help="point std scale (default 0.02)")
    p.add_argument("--width-jitter", type=f, help="domain randomisation: stroke width x U(1-a, 1+a)")
    p.add_argument("--point-jitter", type=f, help="domain randomisation: ink position error std, px")
    p.add_argument("--blur", type=f, help="domain randomisation: Gaussian blur sigma of the image, px")
    p.add_argument("--pixel-noise", type=f, help="domain randomisation: image noise std")
    p.add_argument("--supersample", type=i, help="writer sub-pixels per pixel side (default 2)")
    p.add_argument("--points", type=i, help="trajectory points k (default 0 = the paper's k for the digit)")
    p.add_argument("--init", choices=("uniform", "labels", "styles"),
                   help="swarm start: the paper's uniform, near a GRU cloned to the labels' average, or to the "
                        "five labels picked by the h0 noise (default uniform)")
    p.add_argument("--init-affine", type=f, help="with --init labels: the seed slants/widens the labels by h0, "
                   "this times the spread the training images have beyond the labels (default 0 = off)")
    p.add_argument("--init-closed-loop", type=i, help="with --init labels: extra seed steps on the GRU's own canvas "
                   "(default 0)")
    p.add_argument("--diversity", type=f, help="weight of a reward for the spread of a particle's noise draws "
                   "(default 0)")
    p.add_argument("--h0-source", choices=("digit", "sample"),
                   help="h0 statistics: one Gaussian per digit, or the VAE posterior of the draw's shape-target "
                        "image (default digit)")
    p.set_defaults(func=cmd_fit)

    e = sub.add_parser("export", help="export trained runs to ONNX models for the runtime")
    e.error = types.MethodType(_one_line_error, e)
    e.add_argument("--onnx", action="store_true", required=True, help="write ONNX (the only format)")
    _which_digits(e)
    e.add_argument("--runs", default=DEFAULT_RUNS, help="runs directory written by `fit` (default runs)")
    e.add_argument("--out", default=DEFAULT_MODELS, help="models directory (default runtime/models)")
    e.set_defaults(func=cmd_export)


def build_config(args: argparse.Namespace, digit: int):
    from .fit import TrainConfig, quick
    from .fitness import FitnessConfig
    from .vae import VAEConfig
    from .writer import Randomisation

    cfg = TrainConfig(digit=digit)
    if args.quick:
        cfg = quick(cfg)
    direct = {"particles": args.particles, "generations": args.generations, "phi": args.phi, "seed": args.seed,
              "draws": args.draws, "bound": args.bound, "bound_fc": args.bound_fc, "reevaluate": args.reevaluate,
              "threads": args.threads, "checkpoint_every": args.checkpoint_every, "supersample": args.supersample,
              "points": args.points, "init": args.init, "h0_source": args.h0_source,
              "init_affine": args.init_affine, "init_closed_loop": args.init_closed_loop}
    cfg = replace(cfg, **{k: v for k, v in direct.items() if v is not None})
    fit_kw = {"name": args.fitness, "label_combine": args.label_combine, "shape_target": args.shape_target,
              "alpha": args.alpha, "beta": args.beta, "gamma": args.gamma, "lam": args.lam, "eta": args.eta,
              "diversity": args.diversity}
    if args.center_sign is not None:
        fit_kw["center_sign"] = -1.0 if args.center_sign == "reward" else 1.0
    vae_kw = {"epochs": args.vae_epochs, "h0_mode": args.h0_mode, "h0_std_scale": args.h0_std_scale,
              "point_std_mode": args.point_std_mode, "point_std_scale": args.point_std_scale}
    rnd_kw = {"width_jitter": args.width_jitter, "point_jitter_px": args.point_jitter, "blur_sigma_px": args.blur,
              "pixel_noise": args.pixel_noise}
    return replace(
        cfg,
        progress=not args.no_progress,
        fitness=FitnessConfig(**{**cfg.fitness.as_dict(), **{k: v for k, v in fit_kw.items() if v is not None}}),
        vae=VAEConfig(**{**cfg.vae.__dict__, **{k: v for k, v in vae_kw.items() if v is not None}}),
        randomisation=Randomisation(**{**cfg.randomisation.__dict__,
                                       **{k: v for k, v in rnd_kw.items() if v is not None}}),
    )


def cmd_fit(args: argparse.Namespace) -> int:
    from .data.paths import DataError
    from .fit import FitError, fit, run_dir

    digits = range(10) if args.all else [args.digit]
    try:
        for d in digits:
            cfg = build_config(args, d)
            resume = args.resume
            if resume and args.all and not (run_dir(Path(args.out), d) / "checkpoint.pt").exists():
                resume = False  # --all --resume: continue the digits that have a checkpoint, start the others
            s = fit(cfg, Path(args.out), resume=resume, data_dir=args.data_dir)
            print(f"digit {d}: fitness {s['fitness_validation']:.4f} (validation), {s['generations_done']} generations "
                  f"in {s['elapsed_s']:.1f} s -> {Path(args.out) / f'digit_{d}'}")
    except (FitError, DataError, ValueError, OSError) as e:
        print(f"error: {_one_line(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted; continue with the same command plus --resume", file=sys.stderr)
        return 130
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from .export import ExportError, export_digit

    digits = range(10) if args.all else [args.digit]
    try:
        for d in digits:
            path = export_digit(Path(args.runs), d, Path(args.out))
            print(f"digit {d}: wrote {path}")
    except (ExportError, ValueError, OSError) as e:
        print(f"error: {_one_line(e)}", file=sys.stderr)
        return 2
    return 0


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__
