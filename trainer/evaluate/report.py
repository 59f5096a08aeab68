"""report/README.md from a results JSON: the paper's tables with its numbers beside ours."""

from __future__ import annotations

import json
from pathlib import Path

from firmware_proto.atomic import atomic_write_text

from . import metrics as M
from . import paper, splits
from .numbers import f, pct

METRIC_TITLES = {"fid": "FID (LeNet features; lower better)", "mae": "MAE (lower better)",
                 "psnr": "PSNR dB (higher better)", "ssim": "SSIM (higher better)",
                 "perloss": "PerLoss (LeNet conv-2 L1; lower better)"}


def write_json(path: Path, obj: dict) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1, sort_keys=False, default=_jsonable) + "\n")


def _jsonable(o):
    import numpy as np

    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


def _metric(q: dict, name: str, how: str):
    v = q[name]
    return v if name == "fid" else v[how]


def _better(a: float, b: float, higher: bool) -> bool:
    return a > b if higher else a < b


def table2(res: dict) -> list[str]:
    lines = []
    digs = sorted(int(d) for d in res["digits"])
    for name, title in METRIC_TITLES.items():
        hib = paper.HIGHER_IS_BETTER[name]
        lines += [f"#### {title}", "",
                  "| digit | paper GANCC | paper RL | paper Ours | ours, pairwise | ours, nearest "
                  "| real MNIST (200 train imgs), pairwise |",
                  "|---|---:|---:|---:|---:|---:|---:|"]
        wins = 0
        for d in digs:
            g, rl, po = paper.TABLE2[name][d]
            q = res["digits"][str(d)]["quality"]
            ours = _metric(q, name, "pairwise")
            near = "—" if name == "fid" else f(_metric(q, name, "nearest"), 4)
            base = res.get("baseline", {}).get(str(d))
            b = f(_metric(base["quality"], name, "pairwise"), 4) if base else "n/a"
            win = ours is not None and _better(ours, po, hib)
            wins += win
            lines.append(f"| {d} | {f(g, 4)} | {f(rl, 4)} | {f(po, 4)} | {'**' if win else ''}{f(ours, 4)}"
                         f"{'**' if win else ''} | {near} | {b} |")
        lines += ["", f"Ours (pairwise) better than the paper's Ours on {wins} of {len(digs)} digits "
                      "(bold). Definitions differ (see caveats).", ""]
    return lines


def table1(res: dict) -> list[str]:
    # "x4": the same variance for images scaled to [-1, 1] (the GAN convention), one reading under which
    # the paper's values (up to 0.3) are possible at all.
    lines = ["| digit | paper var Eq.20 | paper var Eq.14 | ours var | ours std | real var / std | ours var x4 | "
             "real var x4 | paper ent Eq.20 | paper ent Eq.14 | ours ent | real ent |", "|---|" + "---:|" * 11]
    for d in sorted(int(x) for x in res["digits"]):
        v20, v14, e20, e14 = paper.TABLE1[d]
        dv = res["digits"][str(d)]["diversity"]
        base = res.get("baseline", {}).get(str(d), {}).get("diversity")
        rb = f"{f(base['variance'])} / {f(base['std'])}" if base else "n/a"
        re_ = f(base["entropy"]) if base else "n/a"
        r4 = f(4 * base["variance"]) if base else "n/a"
        lines.append(f"| {d} | {v20} | {v14} | {f(dv['variance'])} | {f(dv['std'])} | {rb} | {f(4 * dv['variance'])} | "
                     f"{r4} | {e20} | {e14} | {f(dv['entropy'])} | {re_} |")
    return lines


def summary(res: dict) -> list[str]:
    lines = ["| digit | samples | recognisability | read as | GAN-test | human direction | start error | "
             "strokes (ours) | human mode (share) | stroke agreement | train fitness |",
             "|---|" + "---:|" * 10]
    for d in sorted(int(x) for x in res["digits"]):
        r = res["digits"][str(d)]
        o = r.get("order", {})
        hist = ", ".join(f"{k}:{v}" for k, v in o.get("strokes_hist", {}).items())
        read = ", ".join(f"{k}:{v}" for k, v in sorted(r["read_as"].items(), key=lambda kv: -kv[1])[:3])
        fit = res.get("models", {}).get(str(d), {}).get("fitness")
        lines.append(f"| {d} | {r['samples']} | {pct(r['recognisability'])} | {read} | {pct(r['gan_test'])} | "
                     f"{pct(o.get('human_direction'))} | {f(o.get('start_error'), 2)} | {hist} | "
                     f"{o.get('human_strokes_mode', 'n/a')} ({pct(o.get('human_strokes_mode_share'))}) | "
                     f"{pct(o.get('stroke_agreement'))} | {f(fit, 3) if isinstance(fit, float) else 'n/a'} |")
    return lines


def hil_table(res: dict) -> list[str]:
    lines = ["## Simulated writer vs the HIL loop (emulated arm + camera + vision)", "",
             f"{res['config'].get('hil_samples')} samples per digit through `cal-hil --fast` + `cal-runtime` (a "
             "fresh emulator per sample), against the simulated-writer samples above.", "",
             "| digit | recognisability sim | recognisability HIL | drop (points) | SSIM sim | SSIM HIL | "
             "human direction HIL |", "|---|" + "---:|" * 6]
    for d in sorted(int(x) for x in res["hil"]):
        s, h = res["digits"][str(d)], res["hil"][str(d)]
        drop = 100 * (s["recognisability"] - h["recognisability"])
        lines.append(f"| {d} | {pct(s['recognisability'])} | {pct(h['recognisability'])} | {drop:.1f} | "
                     f"{f(s['quality']['ssim']['pairwise'])} | {f(h['quality']['ssim']['pairwise'])} | "
                     f"{pct(h.get('order', {}).get('human_direction'))} |")
    return lines + [""]


def goals(res: dict) -> list[str]:
    """Where each goal of issue 7 stands, computed from the numbers above."""
    digs = sorted(int(d) for d in res["digits"])
    R = res["digits"]
    counts = {}
    for how in ("pairwise", "nearest"):
        wins = total = 0
        for name in METRIC_TITLES:
            for d in digs:
                ours = _metric(R[str(d)]["quality"], name, how)
                total += 1
                wins += ours is not None and _better(ours, paper.TABLE2[name][d][2], paper.HIGHER_IS_BETTER[name])
        counts[how] = (wins, total)
    low = [d for d in digs if R[str(d)]["recognisability"] < 0.97]
    hd = [d for d in digs if (R[str(d)].get("order", {}).get("human_direction") or 0) < 0.95]
    lines = ["## Goals: where each stands", "",
             f"- Table II vs the paper's Ours: better in {counts['pairwise'][0]} of {counts['pairwise'][1]} digit x "
             f"metric cells with the pairwise aggregation, {counts['nearest'][0]} of {counts['nearest'][1]} with "
             "nearest (FID is the same in both). Not like for like: our FID/PerLoss use LeNet features and the "
             "paper does not say how it paired images; even 200 real MNIST images do not reach the paper's "
             "pairwise-looking values (last column of each table).",
             "- Recognisability >= 97% per digit (simulated writer): "
             + ("met on every digit." if not low else f"not met on digits {low} "
                f"({', '.join(pct(R[str(d)]['recognisability']) for d in low)})."),
             "- Human direction >= 95% per digit: " + ("met on every digit." if not hd else f"not met on digits {hd}.")]
    for d in (4, 5, 7):  # the goal names 4 and 5; 7 is the other digit most people write in two strokes
        if str(d) in R and "order" in R[str(d)]:
            o = R[str(d)]["order"]
            lines.append(f"- Stroke count of {d}: {pct(o['stroke_agreement'])} of samples use the human mode of "
                         f"{o['human_strokes_mode']} strokes ({ {int(n): c for n, c in o['strokes_hist'].items()} }).")
    if res.get("hil"):
        drops = {d: 100 * (R[str(d)]["recognisability"] - res["hil"][str(d)]["recognisability"])
                 for d in digs if str(d) in res["hil"]}
        bad = [d for d, v in drops.items() if v > 3]
        lines.append("- HIL drop <= 3 points: " + ("met on every digit" if not bad else f"not met on digits {bad}")
                     + f" (only {res['config'].get('hil_samples')} HIL samples per digit: one sample is "
                       f"{100 / max(1, res['config'].get('hil_samples') or 1):.0f} points).")
    else:
        lines.append("- HIL drop: not measured in this run (use --through hil).")
    above = [d for d in digs if 4 * R[str(d)]["diversity"]["variance"] > paper.TABLE1[d][1]]
    lines.append("- Table I: the paper does not define its variance/entropy (values up to 0.3 exceed the maximum "
                 "per-pixel variance of 0.25 for 0..1 images), so 'above the paper' cannot be checked as printed; "
                 "ours are shown beside real MNIST's. Read as images in [-1, 1] (x4; real MNIST then scores in the "
                 "range of the paper's columns), ours is above the paper's Eq. 14 column on "
                 + (f"digits {above}." if above else "no digit: our writers are less diverse than real MNIST.")
                 + " The option table 'diversity levers' below measures what raising it costs, lever by lever.")
    return lines + [""]


def render_readme(res: dict, extra_sections: list[str] | None = None) -> str:
    cfg = res["config"]
    clf = cfg.get("classifier", {})
    gt = res.get("gan_train", {})
    out = ["# Writing quality report", "",
           f"Generated by `{cfg['command']}` (docs/evaluation.md). Models: `{cfg['models']}`; written through "
           f"`{cfg['through']}`, {cfg['samples']} samples per digit, seed {cfg['seed']}. Every quality metric "
           f"compares the written digits with that digit's {splits.EVAL_PER_DIGIT} held-out MNIST t10k evaluation "
           "images (never the writer's 200 training images, never the classifier's training images).", ""]
    if cfg.get("training_note"):
        out += [f"**How the models were trained:** {cfg['training_note']}", ""]
    out += goals(res)
    from .report_people import section

    out += section(res)
    if cfg.get("fig8_compare"):
        out += [f"Fig. 8 before (samples of the previous models, `{cfg['fig8_compare']['before']}`), now, and real "
                "MNIST evaluation images: ![compare](fig8_compare.png)", ""]
    out += ["## Summary: recognisability and writing order against real people", "",
            f"Classifier: LeNet trained here on {clf.get('train_images', '?')} t10k images (the evaluation "
            f"images excluded), accuracy on the {clf.get('eval_images', '?')} evaluation images "
            f"**{pct(clf.get('eval_accuracy'))}**. GAN-test uses a second LeNet trained only on the paper's "
            f"200 training images per digit ({pct(clf.get('paper200_eval_accuracy'))} on the evaluation images). "
            "Writing order is measured against the 30 pen-digits training writers (UCI id 81); start error is "
            "in units of the digit's size (longer side of its bounding box = 1).", ""]
    out += summary(res)
    out += ["", f"GAN-train (LeNet trained on the written digits, tested on the real evaluation images): "
                f"**{pct(gt.get('accuracy'))}**"
            + (f" over digits {gt.get('digits')}" if gt.get("digits") else f" ({gt.get('why', '')})"), ""]
    if res.get("hil"):
        out += hil_table(res)
    out += ["## Table II: quality (paper's numbers beside ours)", "",
            "Caveats: the paper's FID uses Inception features and its PerLoss a VGG16; no such weights exist "
            "offline, so ours use the LeNet above (the numbers are not on the same scale). The paper does not "
            "say how written and reference images are paired for MAE/PSNR/SSIM/PerLoss; *pairwise* is the mean "
            "over all (written, reference) pairs, *nearest* the mean over written images of the best reference. "
            f"SSIM: {M.SSIM_PARAMS} (scikit-image's structural_similarity; uniform window). PSNR per pair with "
            f"data range 1, capped at {M.PSNR_CAP_DB:.0f} dB for identical images. The last column is what 200 "
            "real MNIST images of the digit score against the same references.", ""]
    out += table2(res)
    out += ["## Table I: diversity", "",
            "variance = mean over the 784 pixels of the per-pixel variance across the written set (values in "
            "0..1); std = the same with the standard deviation; entropy = mean over pixels of the binary entropy "
            "(bits) of the fraction of images inking that pixel (value >= 0.5). The paper does not define its "
            "variance and entropy; its values cannot be compared one to one (real MNIST scores the 'real' column).", ""]
    out += table1(res)
    out += ["", "## Figures", "",
            "Fig. 8 (9 samples per digit): ![grid](fig8_grid.png)", "",
            "Fig. 9 (writing process; green dot = start, red arrows = inked segments in order, cyan dashed = pen "
            "up): ![process](fig9_process.png)", ""]
    for name in cfg.get("fig10", []):
        out += [f"Fig. 10: ![steps]({name})", ""]
    if cfg.get("fig11"):
        out += ["Fig. 11 (mean particle fitness per generation): ![fitness](fig11_fitness.png)", ""]
    else:
        out += ["Fig. 11: no fitness curves found next to the models (pass --runs DIR).", ""]
    if cfg.get("hil_grid"):
        out += [f"Through the HIL loop: ![hil]({cfg['hil_grid']})", ""]
    for sec in extra_sections or []:
        out += [sec, ""]
    return "\n".join(out) + "\n"
