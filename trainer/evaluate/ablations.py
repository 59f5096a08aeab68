"""Option / ablation comparison tables from several cal-eval results (used by cal-eval and tools/make_report)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .numbers import f, pct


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
    lines += ["", "Stroke-count agreement with the humans' most common count, per digit:", ""]
    lines += per_digit(variants, lambda d: d.get("order", {}).get("stroke_agreement"))
    return "\n".join(lines) + "\n"


def hil_rows(variants: list[tuple[str, dict]]) -> str:
    lines = ["Through the HIL loop (means over digits):", "",
             "| variant | HIL samples/digit | recognisability sim | recognisability HIL | drop (points) | SSIM sim | "
             "SSIM HIL |", "|---|---:|---:|---:|---:|---:|---:|"]
    for name, r in variants:
        h = r.get("hil")
        if not h:
            lines.append(f"| {name} | n/a | | | | | |")
            continue
        ds = sorted(h)
        rs = _mean([r["digits"][d]["recognisability"] for d in ds])
        rh = _mean([h[d]["recognisability"] for d in ds])
        lines.append(f"| {name} | {r['config'].get('hil_samples')} | {pct(rs)} | {pct(rh)} | {100 * (rs - rh):.1f} | "
                     f"{f(_mean([r['digits'][d]['quality']['ssim']['pairwise'] for d in ds]))} | "
                     f"{f(_mean([h[d]['quality']['ssim']['pairwise'] for d in ds]))} |")
    return "\n".join(lines) + "\n"


def tradeoff_figure(variants: list[tuple[str, dict]], path: Path, title: str) -> str:
    """Plot each variant's mean variance against its mean recognisability; returns the markdown link."""
    from .figures import tradeoff

    pts = [(name, _mean([d["diversity"]["variance"] for d in r["digits"].values()]),
            100 * _mean([d["recognisability"] for d in r["digits"].values()])) for name, r in variants]
    first = variants[0][1]
    real = [first.get("baseline", {}).get(d, {}).get("diversity", {}).get("variance") for d in first["digits"]]
    ref = ("real MNIST (the 200 training images)", _mean(real)) if all(v is not None for v in real) else None
    tradeoff(pts, path, title, ref)
    return f"Diversity against recognisability (one dot per variant): ![tradeoff]({path.name})\n"


def people_rows(variants: list[tuple[str, dict]]) -> str:
    """Per digit: curvature (RMS turning, ours / the pen-digits writers') and start error / DTW against the
    writers' own leave-one-writer-out figures (trainer/evaluate/human.py); n/a where a run predates them."""
    def ratio(d, a, b):
        try:
            return f"{a(d) / b(d):.2f}x"
        except (KeyError, TypeError, ZeroDivisionError):
            return "n/a"

    digits = sorted({int(d) for _, r in variants for d in r["digits"]})
    out = []
    for title, a, b in (
            ("Curvature, ours / writers' (RMS turning angle; 1.00x = as round as people, goal within 0.75-1.25x)",
             lambda d: d["curvature"]["turning_rms_median"], lambda d: d["curvature"]["humans"]["turning_rms_median"]),
            ("Start error, ours / writers' (goal <= 1.25x)",
             lambda d: d["order"]["start_error"], lambda d: d["order"]["writers"]["start_error"]),
            ("DTW to the writers, ours / writers' (goal <= 1.25x)",
             lambda d: d["order"]["dtw"], lambda d: d["order"]["writers"]["dtw"])):
        out += ["", f"{title}:", "", "| variant | " + " | ".join(map(str, digits)) + " |",
                "|---|" + "---:|" * len(digits)]
        for name, r in variants:
            cells = [ratio(r["digits"][str(d)], a, b) if str(d) in r["digits"] else "" for d in digits]
            out.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


INDEX = "ablations.json"


def load_index(path: Path) -> dict:
    """``report/ablations.json``: {"sections": [...], "variants": {key: {...}}} (see from_index)."""
    if not path.is_file():
        raise FileNotFoundError(f"{path} missing; it lists the option/ablation runs the report renders")
    doc = json.loads(path.read_text())
    for sec in doc["sections"]:
        for _, key in sec["variants"]:
            if key not in doc["variants"]:
                raise ValueError(f"{path}: section {sec['title']!r} names variant {key!r}, which it does not list")
    return doc


def rerun_rows(doc: dict, keys: list[tuple[str, str]]) -> str:
    """How to reproduce each row: the commit its numbers were committed in and the commands at the tag."""
    lines = ["How to rerun a row (check out the tag, run the training, then the evaluation):", "",
             "| variant | numbers from | training at the tag | evaluation |", "|---|---|---|---|"]
    for name, key in keys:
        v = doc["variants"][key]
        train = f"`{v['train']}`" if v.get("train") else v.get("prepare", "n/a")
        if v.get("sweep"):  # a row of a committed sweep spec (trainer/sweep/index.py): one command does both
            lines.append(f"| {name} | sweep {v['sweep']}, run at {v['run_at']} | {train} | {v['evaluate']} |")
            continue
        lines.append(f"| {name} | {v['committed_in']} (tag {v['reproduce_at']}) | {train} | `{v['evaluate']}` |")
    return "\n".join(lines) + "\n"


def from_index(index: Path) -> str:
    """Sections for the index file (``report/ablations.json``), rendered beside it.

    ``sections``: [{"title", "note", "variants": [[row name, variant key], ...]}, ...], optional
    ``"hil": true`` (the HIL rows), ``"people": true`` (curvature and order ratios) and
    ``"tradeoff": "NAME.png"`` (variance against recognisability,
    drawn into the index's directory). ``variants``: {key: {"committed_in", "reproduce_at", "digits",
    "sets", "train", "evaluate", "results"}}, where ``results`` holds the part of cal-eval's results.json
    the tables read."""
    doc = load_index(index)
    parts = []
    for sec in doc["sections"]:
        variants = [(name, doc["variants"][key]["results"]) for name, key in sec["variants"]]
        text = render(variants, sec["title"])
        if sec.get("hil"):
            text += "\n" + hil_rows(variants)
        if sec.get("people"):
            text += people_rows(variants)
        if sec.get("tradeoff"):  # a figure of diversity against recognisability, written beside the report
            text += "\n" + tradeoff_figure(variants, index.parent / sec["tradeoff"], sec["title"])
        text += "\n" + rerun_rows(doc, sec["variants"])
        if sec.get("note"):
            text = text.replace("\n\n", f"\n\n{sec['note']}\n\n", 1)
        parts.append(text)
    return "\n".join(parts)
