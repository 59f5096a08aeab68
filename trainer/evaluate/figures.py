"""Figures of the report: Fig. 8 grid, Fig. 9 writing process, Fig. 10 step-by-step, Fig. 11 fitness."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from firmware_proto.atomic import atomic_path

from .sampling import Written  # noqa: E402


def _save(fig, path: Path) -> None:
    with atomic_path(path, ".png") as tmp:
        fig.savefig(tmp, dpi=80, bbox_inches="tight")
    plt.close(fig)


def grid(written: dict[int, Written], path: Path, per_digit: int = 9, title: str = "") -> None:
    """Fig. 8: ``per_digit`` samples of each digit, one row per digit."""
    digits = sorted(written)
    per_digit = max(1, min(per_digit, max(len(w.images) for w in written.values())))
    fig, axes = plt.subplots(len(digits), per_digit, figsize=(per_digit * 0.8, len(digits) * 0.8), squeeze=False)
    for r, d in enumerate(digits):
        for c in range(per_digit):
            ax = axes[r][c]
            ax.axis("off")
            if c < len(written[d].images):
                ax.imshow(written[d].images[c], cmap="gray_r", vmin=0, vmax=1)
    if title:
        fig.suptitle(title, fontsize=9)
    _save(fig, path)


def grid_compare(panels: list[tuple[str, dict[int, np.ndarray]]], path: Path, per_digit: int = 9) -> None:
    """Fig. 8 side by side: one column block per panel (e.g. old models, new models, real MNIST), one row per digit."""
    digits = sorted(set.intersection(*(set(p) for _, p in panels)))
    cols = len(panels) * (per_digit + 1) - 1
    fig, axes = plt.subplots(len(digits), cols, figsize=(cols * 0.55, len(digits) * 0.6), squeeze=False)
    for r, d in enumerate(digits):
        for b, (name, imgs) in enumerate(panels):
            for c in range(per_digit + 1):
                j = b * (per_digit + 1) + c
                if j >= cols:
                    continue
                ax = axes[r][j]
                ax.axis("off")
                if c < per_digit and c < len(imgs[d]):
                    ax.imshow(imgs[d][c], cmap="gray_r", vmin=0, vmax=1)
                if r == 0 and c == per_digit // 2:
                    ax.set_title(name, fontsize=9)
    _save(fig, path)


def _draw_path(ax, traj: np.ndarray, contact_z: float, upto: int) -> None:
    for i in range(1, upto + 1):
        a, b = traj[i - 1], traj[i]
        ink = b[2] < contact_z
        ax.annotate("", xy=(b[0], b[1]), xytext=(a[0], a[1]),
                    arrowprops={"arrowstyle": "->", "color": "red" if ink else "cyan", "lw": 0.8,
                                "linestyle": "-" if ink else "--"})
    ax.plot(traj[0, 0], traj[0, 1], "go", ms=3)


def process(written: dict[int, Written], path: Path) -> None:
    """Fig. 9: one sample per digit, the canvas after each step, with the segment order as arrows."""
    digits = sorted(written)
    k = max(w.traj.shape[1] for w in written.values())
    fig, axes = plt.subplots(len(digits), k, figsize=(k * 0.9, len(digits) * 0.9), squeeze=False)
    for r, d in enumerate(digits):
        w = written[d]
        for c in range(k):
            ax = axes[r][c]
            ax.axis("off")
            if c < w.traj.shape[1]:
                ax.imshow(w.frames[0, c], cmap="gray_r", vmin=0, vmax=1, extent=(0, 28, 28, 0))
                _draw_path(ax, w.traj[0], w.contact_z, c)
                ax.set_xlim(0, 28)
                ax.set_ylim(28, 0)
    _save(fig, path)


def steps_of_one_digit(w: Written, path: Path, runs: int = 3) -> None:
    """Fig. 10: three step-by-step writing processes of one digit (different noise draws)."""
    k = w.traj.shape[1]
    runs = min(runs, len(w.images))
    fig, axes = plt.subplots(runs, k, figsize=(k * 1.1, runs * 1.1), squeeze=False)
    for r in range(runs):
        for c in range(k):
            ax = axes[r][c]
            ax.axis("off")
            ax.imshow(w.frames[r, c], cmap="gray_r", vmin=0, vmax=1, extent=(0, 28, 28, 0))
            _draw_path(ax, w.traj[r], w.contact_z, c)
            ax.set_xlim(0, 28)
            ax.set_ylim(28, 0)
    fig.suptitle(f"digit {w.digit}: three writing processes (green = start, red = ink, cyan dashed = pen up)",
                 fontsize=8)
    _save(fig, path)


def fitness_curves(curves: dict[int, np.ndarray], path: Path) -> None:
    """Fig. 11: mean particle fitness per generation (and best, if recorded) for each digit."""
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for d, c in sorted(curves.items()):
        c = np.asarray(c, float)
        ax.plot(np.arange(len(c)), c, lw=0.9, label=str(d))
    ax.set_xlabel("generation")
    ax.set_ylabel("mean particle fitness (lower is better)")
    ax.legend(fontsize=6, ncol=5)
    _save(fig, path)


def tradeoff(points: list[tuple[str, float, float]], path: Path, title: str = "",
             reference: tuple[str, float] | None = None) -> None:
    """Diversity against quality: one dot per variant (name, mean pixel variance, mean recognisability %);
    ``reference`` (label, variance) is drawn as a dashed vertical line (e.g. real MNIST's variance)."""
    fig, ax = plt.subplots(figsize=(6.5, 4))
    if reference is not None:
        ax.axvline(reference[1], color="0.4", ls="--", lw=1)
        ax.annotate(reference[0], (reference[1], 0.02), xycoords=("data", "axes fraction"), xytext=(-4, 0),
                    textcoords="offset points", rotation=90, ha="right", va="bottom", fontsize=7, color="0.3")
    for i, (_name, var, rec) in enumerate(points):
        ax.scatter([var], [rec], s=22, zorder=3)
        ax.annotate(f"{i + 1}", (var, rec), xytext=(4, 3), textcoords="offset points", fontsize=8)
    ax.set_xlabel("variance (Table I definition, mean over the digits)")
    ax.set_ylabel("recognisability, %")
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=8)
    handles = [plt.Line2D([], [], ls="", marker="o", ms=4, color=f"C{i % 10}") for i in range(len(points))]
    ax.legend(handles, [f"{i + 1}: {n}" for i, (n, _, _) in enumerate(points)], fontsize=6, loc="center left",
              bbox_to_anchor=(1.01, 0.5))
    _save(fig, path)
