"""The report's "writing like people" section: the goals of varied, round, human-ordered writing per digit.

Every ratio is ours / the reference's, computed from results.json: variance and FID against 200 real
MNIST images of the digit, curvature (trainer/evaluate/human.py) against the pen-digits training
writers, start error and DTW against the same writers scored leave-one-writer-out.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .numbers import f, pct

GOALS = {"recognisability": 0.97, "direction": 0.95, "variance_x": 0.8, "fid_x": 3.0, "turning": 0.25,
         "order_x": 1.25, "gan_train": 0.93, "strokes": 0.90}


def _ratio(a, b):
    return a / b if a is not None and b and np.isfinite(a) and np.isfinite(b) else float("nan")


def rows(res: dict) -> list[dict]:
    out = []
    for d in sorted(int(x) for x in res["digits"]):
        r = res["digits"][str(d)]
        base = res.get("baseline", {}).get(str(d), {})
        o = r.get("order", {})
        w = o.get("writers", {})
        c = r.get("curvature", {})
        out.append({
            "digit": d, "rec": r["recognisability"], "rec_pen": r.get("recognisability_pen"),
            "dir": o.get("human_direction"),
            "var_x": _ratio(r["diversity"]["variance"], base.get("diversity", {}).get("variance")),
            "fid_x": _ratio(r["quality"]["fid"], base.get("quality", {}).get("fid")),
            "turn": c.get("turning_rms_median"), "turn_h": c.get("humans", {}).get("turning_rms_median"),
            "start_x": _ratio(o.get("start_error"), w.get("start_error")),
            "dtw_x": _ratio(o.get("dtw"), w.get("dtw")), "start": o.get("start_error"), "start_w": w.get("start_error"),
            "dtw": o.get("dtw"), "dtw_w": w.get("dtw"), "strokes": o.get("stroke_agreement")})
    return out


def section(res: dict) -> list[str]:
    if not res["digits"] or "curvature" not in next(iter(res["digits"].values())):
        return []
    rs = rows(res)
    g = GOALS
    lines = ["## Writing like people: variety, roundness, human order", "",
             "Goals per digit (simulated writer): recognisability >= 97% by cal-eval's LeNet *and* by a second "
             "LeNet trained with pen-like augmentation (trainer/evaluate/pen_classifier.py); human direction >= 95%; "
             "Table I variance >= 0.8x real MNIST's; FID <= 3x real MNIST's; curvature (RMS turning angle per "
             "1/32 of the digit's size along the pen-down path, median over samples) within 25% of the pen-digits "
             "training writers'; start error and DTW <= 1.25x the writers' own (each writer against the other 29).",
             "", "| digit | recog. LeNet | recog. pen-LeNet | direction | variance / real | FID / real | "
             "turning ours / writers (deg) | start error ours / writers | DTW ours / writers | strokes in human mode |",
             "|---|" + "---:|" * 9]
    for r in rs:
        turn_x = _ratio(r["turn"], r["turn_h"])
        lines.append(
            f"| {r['digit']} | {pct(r['rec'])} | {pct(r['rec_pen'])} | {pct(r['dir'])} | {f(r['var_x'], 2)}x | "
            f"{f(r['fid_x'], 1)}x | {f(r['turn'], 1)} / {f(r['turn_h'], 1)} ({f(turn_x, 2)}x) | "
            f"{f(r['start'], 3)} / {f(r['start_w'], 3)} ({f(r['start_x'], 2)}x) | "
            f"{f(r['dtw'], 4)} / {f(r['dtw_w'], 4)} ({f(r['dtw_x'], 2)}x) | {pct(r['strokes'])} |")

    def miss(ok):
        bad = [r["digit"] for r in rs if not ok(r)]
        return "met on every digit" if not bad else f"not met on digits {bad}"

    def fin(v):
        return v is not None and np.isfinite(v)

    gt, gr = res.get("gan_train", {}).get("accuracy"), res.get("gan_train_real", {}).get("accuracy")
    lines += ["", "- Recognisability >= 97% (both classifiers): "
              + miss(lambda r: r["rec"] >= g["recognisability"] and (r["rec_pen"] or 0) >= g["recognisability"]),
              "- Human direction >= 95%: " + miss(lambda r: (r["dir"] or 0) >= g["direction"]),
              "- Variance >= 0.8x real: " + miss(lambda r: fin(r["var_x"]) and r["var_x"] >= g["variance_x"]),
              "- FID <= 3x real: " + miss(lambda r: fin(r["fid_x"]) and r["fid_x"] <= g["fid_x"]),
              "- Curvature within 25% of the writers': "
              + miss(lambda r: fin(r["turn"]) and abs(r["turn"] / r["turn_h"] - 1) <= g["turning"]),
              "- Start error <= 1.25x the writers': "
              + miss(lambda r: fin(r["start_x"]) and r["start_x"] <= g["order_x"]),
              "- DTW <= 1.25x the writers': " + miss(lambda r: fin(r["dtw_x"]) and r["dtw_x"] <= g["order_x"]),
              f"- GAN-train >= 93%: ours {pct(gt)}, the same training on as many real MNIST images (the writers' "
              f"training images) {pct(gr)}.",
              "", "Turning angles along the pen-down path, ours against the pen-digits training writers: "
              "![curvature](fig_curvature.png)", ""]
    return lines


def curvature_figure(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .human import HIST_BINS

    digs = sorted(int(x) for x in res["digits"])
    fig, axes = plt.subplots(2, 5, figsize=(14, 5.2), sharex=True)
    centres = (HIST_BINS[:-1] + HIST_BINS[1:]) / 2
    for ax, d in zip(axes.ravel(), range(10), strict=True):
        ax.set_title(f"digit {d}")
        if d not in digs:
            ax.axis("off")
            continue
        c = res["digits"][str(d)]["curvature"]
        ax.step(centres, c["humans"]["hist"], where="mid", label="pen-digits writers", color="k")
        ax.step(centres, c["hist"], where="mid", label="ours", color="tab:red")
        ax.set_yscale("log")
        ax.set_ylim(1e-4, 1)
    axes[0, 0].legend(fontsize=7)
    for ax in axes[1]:
        ax.set_xlabel("turning angle (deg per 1/32 size)")
    fig.suptitle("share of resampled path points by turning angle (log scale)")
    fig.tight_layout()
    from .figures import _save

    _save(fig, path)
