"""Ablation / option comparison tables from several cal-eval result directories.

    python -m tools.make_report --variant NAME=EVAL_DIR [--variant ...] [--out report/ablations.md]
                                [--append report/README.md]

Each EVAL_DIR holds a results.json written by cal-eval. One table row per variant (means over its
digits), then per-digit recognisability and human direction, so every choice is judged by numbers.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from trainer.evaluate.report import atomic_write_text, f, pct


def load(path: Path) -> dict:
    p = path / "results.json"
    if not p.is_file():
        raise FileNotFoundError(f"{p} missing; run cal-eval --out {path} first")
    return json.loads(p.read_text())


def _mean(vals):
    vals = [v for v in vals if v is not None and np.isfinite(v)]
    return float(np.mean(vals)) if vals else float("nan")


def row(name: str, res: dict) -> str:
    ds = res["digits"].values()
    trained = res.get("training", {}).get("digits", {})
    gens = sorted({v.get("generations") for v in trained.values() if v.get("ok")}) if trained else []
    return (f"| {name} | {','.join(sorted(res['digits']))} | {'/'.join(map(str, gens)) or '?'} | "
            f"{pct(_mean([d['recognisability'] for d in ds]))} | {pct(_mean([d['gan_test'] for d in ds]))} | "
            f"{pct(_mean([d.get('order', {}).get('human_direction') for d in ds]))} | "
            f"{f(_mean([d['quality']['fid'] for d in ds]), 1)} | "
            f"{f(_mean([d['quality']['ssim']['pairwise'] for d in ds]))} | "
            f"{f(_mean([d['quality']['mae']['pairwise'] for d in ds]))} | "
            f"{f(_mean([d['diversity']['variance'] for d in ds]))} | "
            f"{f(_mean([d['diversity']['entropy'] for d in ds]))} | {pct(res.get('gan_train', {}).get('accuracy'))} |")


def per_digit(variants: list[tuple[str, dict]], key) -> list[str]:
    digits = sorted({int(d) for _, r in variants for d in r["digits"]})
    out = ["| variant | " + " | ".join(str(d) for d in digits) + " |", "|---|" + "---:|" * len(digits)]
    for name, r in variants:
        cells = [pct(key(r["digits"][str(d)])) if str(d) in r["digits"] else "" for d in digits]
        out.append(f"| {name} | " + " | ".join(cells) + " |")
    return out


def render(variants: list[tuple[str, dict]], title: str) -> str:
    lines = [f"## {title}", "",
             "Means over the digits each variant was run on (recognisability, GAN-test and human direction in %; "
             "FID in LeNet features; SSIM/MAE pairwise; diversity as Table I).", "",
             "| variant | digits | generations | recognisability | GAN-test | human direction | FID | SSIM | MAE | "
             "variance | entropy | GAN-train |", "|---|---|---|" + "---:|" * 9]
    lines += [row(n, r) for n, r in variants]
    lines += ["", "Recognisability per digit:", ""] + per_digit(variants, lambda d: d["recognisability"])
    lines += ["", "Human direction per digit:", ""] + per_digit(variants,
                                                                lambda d: d.get("order", {}).get("human_direction"))
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="make_report", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variant", action="append", required=True, metavar="NAME=DIR")
    ap.add_argument("--title", default="Options and ablations")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--append", type=Path, default=None, help="append the section to this markdown file")
    args = ap.parse_args(argv)
    try:
        variants = []
        for v in args.variant:
            if "=" not in v:
                raise ValueError(f"--variant takes NAME=DIR, got {v!r}")
            name, d = v.rsplit("=", 1)
            variants.append((name, load(Path(d))))
    except (ValueError, FileNotFoundError, json.JSONDecodeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    text = render(variants, args.title)
    if args.out:
        atomic_write_text(args.out, text)
    if args.append:
        old = args.append.read_text() if args.append.is_file() else ""
        atomic_write_text(args.append, old.rstrip("\n") + "\n\n" + text)
    if not args.out and not args.append:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
