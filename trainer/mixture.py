"""Several writers per digit (issue 15, lever 3): one GRU per writing style of the digit, trained one after the other.

``fit(cfg with mixture = true, out)`` finds the digit's styles (trainer/data/styles.py: k chosen by the
silhouette rule, k = 1 when the writers show no distinct styles), trains style C as an ordinary fit with
``cluster = C`` into ``out/digit_D/styles/c<C>/digit_D`` (its own checkpoints: a killed mixture resumes in
the style it was in, finished styles are kept), and writes ``out/digit_D/mixture.json`` (the styles, their
shares and runs) and ``history.json`` (the share-weighted fitness curves). ``cal-train export`` turns it into
one format-3 model (docs/contracts.md) that draws a style per sample with its share.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

MIXTURE = "mixture.json"


def style_dir(out: Path, digit: int, cluster: int) -> Path:
    """Where style ``cluster``'s fit writes (its run directory is this / digit_D)."""
    return Path(out) / f"digit_{digit}" / "styles" / f"c{cluster}"


def has_started(out: Path, digit: int) -> bool:
    return (Path(out) / f"digit_{digit}" / "styles").is_dir()


def fit_mixture(cfg, out: Path, resume: bool, fit_one: Callable[..., dict], error: type[Exception],
                data_dir: str | None = None, plots: bool = True,
                on_generation: Callable[[int, float], None] | None = None) -> dict:
    """Called by trainer.fit.fit for ``cfg.mixture``; ``fit_one`` is that fit (per style), ``error`` its FitError."""
    from firmware_proto.atomic import atomic_write_text
    from runtime.style import measure
    from trainer.data.styles import assign_images, styles

    rd = Path(out) / f"digit_{cfg.digit}"
    if has_started(out, cfg.digit) and not resume:
        raise error(f"{rd} already holds a mixture run; pass --resume to continue it or choose another --out")
    try:
        st = styles(cfg.digit, data_dir, force_k=cfg.styles)
    except (OSError, ValueError) as e:
        raise error(f"digit {cfg.digit}: the writing styles cannot be derived ({e})") from None
    from trainer.data.mnist import training_split

    train = training_split(cfg.digit, n=cfg.n_train, seed=cfg.data_seed, data_dir=data_dir)[0]
    images = assign_images(st, train, data_dir)  # (the counts are recorded; each style's fit selects its own)
    comps, histories = [], []
    for c in range(st.k):
        sub = replace(cfg, mixture=False, cluster=c)
        where = style_dir(out, cfg.digit, c)
        sub_rd = where / f"digit_{cfg.digit}"
        if (sub_rd / "result.pt").is_file() and not (sub_rd / "checkpoint.pt").is_file():
            raise error(f"{sub_rd} has a result but no checkpoint; delete {sub_rd} and resume")
        hist_path = sub_rd / "history.json"
        done = hist_path.is_file() and json.loads(hist_path.read_text())["summary"]["generations_done"] \
            >= cfg.generations
        if done:
            summary = json.loads(hist_path.read_text())["summary"]
        else:
            summary = fit_one(sub, where, resume=(sub_rd / "checkpoint.pt").is_file(), data_dir=data_dir, plots=plots,
                          on_generation=on_generation)
        histories.append(json.loads(hist_path.read_text()))
        comps.append({"cluster": c, "share": st.shares[c], "run": str(sub_rd.relative_to(rd)),
                      "images": int(len(images[c])), "writers": len(st.members[c]),
                      "fitness_validation": summary["fitness_validation"], "elapsed_s": summary["elapsed_s"],
                      "generations_done": summary["generations_done"]})
    shares = np.array([c["share"] for c in comps]) / sum(c["share"] for c in comps)
    summary = {"mixture": True, "styles": st.k, "shares": [c["share"] for c in comps],
               "silhouettes": {str(k): v for k, v in st.silhouettes.items()}, "components": comps,
               "fitness_validation": float(np.dot(shares, [c["fitness_validation"] for c in comps])),
               "generations_done": min(c["generations_done"] for c in comps),
               "elapsed_s": float(sum(c["elapsed_s"] for c in comps)),
               "kernels": histories[0]["summary"].get("kernels"), "config": cfg.as_dict(),
               # one affine style for the digit (runtime/style.py), measured on all its training images
               "style": measure(train, cfg.style_scale).as_metadata() if cfg.style_scale > 0 else None}
    n = min(len(h["mean"]) for h in histories)
    history = {"summary": summary, "generation": histories[0]["generation"][:n],
               **{key: [float(np.dot(shares, [h[key][i] for h in histories])) for i in range(n)]
                  for key in ("best", "mean")}}
    atomic_write_text(rd / "history.json", json.dumps(history))
    atomic_write_text(rd / MIXTURE, json.dumps(summary, indent=1) + "\n")  # written last: the mixture is done
    return summary
